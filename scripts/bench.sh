#!/usr/bin/env bash
# Run every benchmark on a release build and write BENCHMARKS.md, or compare with it.
#
#   scripts/bench.sh [--out BENCHMARKS.md] [--episodes E] [--free-episodes E] [--quick]
#                    [--experiment DIR] [--kinds "KIND..."] [--no-peers]
#   scripts/bench.sh --compare [BENCHMARKS.md]
#   scripts/bench.sh --against REV [--against-bin DIR] [--rounds N] [--kinds "KIND..."] [--quick]
#
# learner bench; prior bench and actor bench on a small cross prior trained here; fleets
# (method cap, pinned) with 1 and 2 actors at one update per step and with training off, the
# 2-actor ones also without acknowledged delivery (--ack-window 0: the cost of keeping every
# message until a checkpoint holds it); the training fleets that are compared (kinds
# fleet:1:train, fleet:2:train, fleet:2:train:unacked: kind fleet:rounds) run alternately for 3
# rounds, the order rotated each round, and BENCHMARKS.md gives per comparison the median ratio
# with the lowest and highest round's; the
# DDPG expert collection's throughput (20 agents of the method's pothole collection on every
# core). --experiment DIR: a finished scripts/experiment.sh run (DIR/lockstep/stages.json and
# DIR/priors/*.collect.json), whose stages go into the file too.
# actor:hogs: the actor with 64 copies exploring with the prior over IPC against in-process
# (`actor bench`), idle and beside 1 and 2 CPU hogs (`yes > /dev/null` processes this script
# starts and stops), alternately for 3 rounds; the load (uptime) before each goes with it.
# Peers (not with --compare or --against; --no-peers skips them): the learner's update beside
# a jit-compiled JAX DDPG update (scripts/peers/jax_ddpg.py: a Python loop, and one lax.scan of
# 1,000 updates) and SB3's DDPG (scripts/peers/sb3_ddpg.py), alternately for 3 rounds, all
# three pinned to one core (taskset; BENCHMARKS.md says how each ran); each in a venv the script makes under
# $MDNP_BENCH_PEERS (default target/bench-peers; kept). MDNP_SB3_VENV=DIR uses that venv for
# SB3 instead (one with stable_baselines3 and torch: torch is a multi-GB download). Also the
# Python package's own figures (`python -m mdn_priors.bench --prior-bin`, docs/python.md), in
# a venv with the package built from this tree (kept, and built again when python/ or common/
# is not what it was built from; MDNP_PY_VENV=DIR gives one, used as it is).
# The binaries compute every figure and ratio (`learner bench --report` renders the file);
# this script only runs them and collects their JSON.
# --compare reruns every benchmark, prints committed, new and ratio per figure (`learner bench
# --compare`), repeats (up to twice) the benchmarks whose figures look worse, and exits 1 when a
# guarded figure is still more than 15% worse; it does not write BENCHMARKS.md. It refuses to
# judge when the committed figures were measured on another CPU model (use --against).
# --against REV: the build of this tree (the candidate) against the build of REV (the
# baseline; one git worktree and target folder under $MDNP_BENCH_CACHE, default
# target/bench-against, kept between runs), on this machine, alternately: per round and
# kind both builds run back to back (A B, then B A the next round), --rounds N (default 3, at
# least 3); --kinds picks the benchmarks (default "learner prior actor"; any kind above, e.g.
# fleet:1:train). `learner bench --baseline --candidate` prints per figure the median
# candidate/baseline ratio with the lowest and highest round's, and exits 1 naming the figures
# worse than 15% in every round. --against-bin DIR: the baseline's binaries, already built.
# The worktree stays registered in this repository (`git worktree list` shows it) and is
# reused by the next --against; `git worktree remove --force target/bench-against/src` (or
# $MDNP_BENCH_CACHE/src) drops it. Deleting target/ by hand, or a `git worktree prune` after
# that, is fine: the next run registers or relinks it again.
# MDNP_BENCH_SLOWDOWN=F reaches the candidate's runs only (the test of the verdict).
# Environment: MDNP_BIN (folder of the binaries; default: CARGO_TARGET_DIR or target/, built
# here), MDNP_RUNS (fleet run folders; default: a temporary folder).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"

# bench_baseline REV [BIN]: the folder of REV's release binaries (BIN when given), built in a
# git worktree of REV with its own target folder, both kept between runs.
bench_baseline() {
  local rev=$1 given=$2 sha cache
  if [[ -n "$given" ]]; then
    [[ -x "$given/learner" ]] || { echo "bench.sh: --against-bin $given holds no learner binary" >&2; exit 1; }
    (cd "$given" && pwd)
    return
  fi
  sha=$(git -C "$root" rev-parse --verify --quiet "$rev^{commit}") ||
    { echo "bench.sh: --against $rev is not a commit of $root (git rev-parse)" >&2; exit 1; }
  # one worktree and one target folder for every baseline: a new REV rebuilds only what changed
  cache=${MDNP_BENCH_CACHE:-$root/target/bench-against}
  bench_worktree "$cache/src" "$sha"
  echo "[build] the baseline $rev ($sha) in $cache/src" >&2
  (cd "$cache/src" && CARGO_TARGET_DIR=$cache/target cargo build --release --workspace --bins --locked) >&2
  echo "$cache/target/release"
}
# bench_worktree DIR SHA: DIR a registered worktree of this repository at SHA, reused. A DIR
# deleted by hand is still registered: its registration goes first, else the new one would be a
# duplicate entry, which `git worktree prune` removes, unlinking the folder; a folder so
# unlinked is relinked (`git worktree repair`), or made again.
bench_worktree() {
  local src=$1 sha=$2
  # (a .git of its own: else git -C would act on this repository's checkout)
  if [[ -e "$src/Cargo.toml" && -e "$src/.git" ]]; then
    git -C "$root" worktree repair "$src" >/dev/null 2>&1 || true
    git -C "$src" checkout --detach --quiet "$sha" >&2 && return
    echo "bench.sh: $src is no longer a worktree of $root: made again" >&2
    rm -rf "$src"
  fi
  git -C "$root" worktree remove --force "$src" >/dev/null 2>&1 || true
  mkdir -p "$(dirname "$src")"
  git -C "$root" worktree add --detach "$src" "$sha" >&2
}
out=$root/BENCHMARKS.md
episodes=150
free_episodes=3000
quick=0
compare=""
experiment=""
against=""
against_bin=""
rounds=3
kinds=""
peers=1
while (($#)); do
  case "$1" in
    --compare)
      compare=$root/BENCHMARKS.md
      if [[ $# -gt 1 && "$2" != --* ]]; then compare=$2; shift; fi
      shift ;;
    --out) out=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --free-episodes) free_episodes=$2; shift 2 ;;
    --quick) quick=1; shift ;;
    --experiment) experiment=$2; shift 2 ;;
    --against) against=$2; shift 2 ;;
    --against-bin) against_bin=$2; shift 2 ;;
    --rounds) rounds=$2; shift 2 ;;
    --kinds) kinds=$2; shift 2 ;;
    --no-peers) peers=0; shift ;;
    -h | --help) mdnp_usage ;;
    *) mdnp_usage "unknown flag '$1'" ;;
  esac
done

[[ -n "$against_bin" && -z "$against" ]] && mdnp_usage "--against-bin needs --against REV"
mdnp_count bench.sh --rounds "$rounds" 3
# The injected slowdown is the candidate's only (--against); the baseline runs without it.
slowdown=${MDNP_BENCH_SLOWDOWN:-}
unset MDNP_BENCH_SLOWDOWN
if [[ -n "$against" ]]; then
  baseline_bin=$(bench_baseline "$against" "$against_bin")
fi
mdnp_start bench
export MDNP_RUNS=${MDNP_RUNS:-$work/runs}

records=$work/records.tsv
: >"$records"
machine() { printf 'machine\t%s\t%s\n' "$1" "$2" >>"$records"; }
# record KIND COMMAND...: run it, keep its last stdout line (JSON) with the command.
record() {
  local kind=$1 json
  shift
  echo "bench.sh: $*" >&2
  json=$("$@" | tail -n 1)
  printf '%s\t%s\t%s\n' "$kind" "${*/#$bin\//}" "$json" >>"$records"
}

machine date "$(date -u '+%Y-%m-%d %H:%M UTC')"
machine commit "$(git -C "$root" rev-parse --short HEAD 2>/dev/null || echo unknown)"
machine nproc "$(nproc)"
machine cpu "$(cpu_identity)"
machine "load before (uptime)" "$(uptime)"
# another CPU model's figures are not judged: say so before running anything
[[ -n "$compare" ]] && "$bin/learner" bench --compare "$compare" --records "$records" --cpu-only

if ((quick)); then
  lb=(--updates 1000 --replay 100000)
  pb=(--samples 2000 --roundtrips 1000 --batches 200)
  ab=(--seconds 0.5)
  cb=(--tasks 2 --seeds 1)
  jb=(--updates 500 --replay 20000 --trials 1)
  sb=(--updates 200 --replay 20000 --trials 1)
  yb=(--rounds 1 --budget 0.1)
else
  lb=()
  pb=()
  ab=()
  cb=(--tasks 4 --seeds 5)
  jb=()
  sb=()
  yb=()
fi

# A small cross prior with the default architecture (the timings depend on its shape, not on
# how well it is trained).
# small_prior DIR: writes DIR/cross.bin with $bin's prior.
small_prior() {
  mkdir -p "$1"
  # its log only when it fails
  { "$bin/prior" collect --domain cross --pairs 4000 --out "$1/cross.csv" &&
    "$bin/prior" train --data "$1/cross.csv" --domain cross --components 2 --epochs 2 \
      --out "$1/cross.bin"; } >/dev/null 2>"$1/prior.log" || { cat "$1/prior.log" >&2; return 1; }
}
small_prior "$work"
model=$work/cross.bin


# fleet KIND ACTORS EPISODES [learner flags...]: one pinned cap fleet; its summary.json. A KIND
# ending in :unacked runs the actors without acknowledged delivery (--ack-window 0).
fleet() {
  local kind=$1 actors=$2 eps=$3 name
  shift 3
  # one run folder per run (a kind runs once per round)
  fleet_runs=$((fleet_runs + 1))
  name=bench$$-$fleet_runs-${kind#fleet:}
  name=${name//:/-}
  fleets+=("$name")
  local up=("$root/scripts/fleet.sh" up "$name" --domain cross --method cap --actors "$actors"
    --prior "$model" --episodes "$eps" --seed 1 --pin)
  [[ "$kind" == *:unacked ]] && up+=(--ack-window 0)
  (($#)) && up+=(-- "$@")
  echo "bench.sh: ${up[*]}" >&2
  MDNP_BIN=$bin "${up[@]}" >/dev/null
  # The learner's on-CPU and runqueue-wait nanoseconds (/proc/PID/schedstat), last read while
  # it runs: on a shared machine they tell how much of wall_s it actually had a core.
  local pid sched="" s
  pid=$(cat "$MDNP_RUNS/$name/learner.pid")
  while s=$(cat "/proc/$pid/schedstat" 2>/dev/null); do
    sched=$s
    sleep 0.1
  done
  "$root/scripts/fleet.sh" wait "$name" --timeout 600
  local run_ns wait_ns
  read -r run_ns wait_ns _ <<<"${sched:-0 0 0}"
  {
    printf '%s\t%s\t%s\n' "$kind" "scripts/fleet.sh up $name ${up[*]:3}" \
      "$(tr -d '\n' <"$MDNP_RUNS/$name/summary.json")"
    printf '%s\t%s\t{"learner_run_ns": %s, "learner_runqueue_wait_ns": %s}\n' "cpu:$kind" \
      "/proc/LEARNER_PID/schedstat while it ran" "$run_ns" "$wait_ns"
    # What its checkpoints cost (the learner's counters).
    printf '%s\t%s\t%s\n' "ckpt:$kind" "its learner.stats.json" \
      "$(tr -d '\n' <"$MDNP_RUNS/$name/learner.stats.json")"
  } >>"$records"
  "$root/scripts/fleet.sh" down "$name" >/dev/null 2>&1 || true
}

fleet_runs=0

# bench_fleet_rounds: the training fleets that BENCHMARKS.md compares, alternately for 3
# rounds, each round starting one later in the list (the first kind of one round is not always
# the same).
bench_fleet_rounds() {
  local compared=(fleet:1:train fleet:2:train fleet:2:train:unacked) round i n=3
  for ((round = 0; round < 3; round++)); do
    machine "load before fleet:rounds round $((round + 1)) (uptime)" "$(uptime)"
    for ((i = 0; i < n; i++)); do
      bench "${compared[(round + i) % n]}"
    done
  done
}

# side a|b: the next benchmarks run the baseline's (a) or the candidate's (b) build, with its
# own prior and records file; only the candidate's see MDNP_BENCH_SLOWDOWN.
candidate_bin=$bin
side() {
  records=$work/$1.tsv
  model=$work/$1/cross.bin
  unset MDNP_BENCH_SLOWDOWN
  if [[ $1 == a ]]; then
    bin=$baseline_bin
  else
    bin=$candidate_bin
    [[ -n "$slowdown" ]] && export MDNP_BENCH_SLOWDOWN=$slowdown
  fi
  return 0
}

# bench_against: --rounds rounds of every --kinds kind on both builds (A B, then B A), then
# the candidate's learner judges the pairs.
bench_against() {
  local s round kind order
  kinds=${kinds:-learner prior actor}
  for s in a b; do
    side "$s"
    : >"$records"
    if [[ $s == a ]]; then
      machine commit "baseline $against ($baseline_bin)"
    else
      machine commit "candidate: this tree at $(git -C "$root" rev-parse --short HEAD) ($bin)"
    fi
    machine cpu "$(cpu_identity)"
    machine "load before (uptime)" "$(uptime)"
    small_prior "$work/$s"
  done
  for ((round = 1; round <= rounds; round++)); do
    for kind in $kinds; do
      order="a b"
      ((round % 2)) || order="b a"
      for s in $order; do
        side "$s"
        bench "$kind"
      done
    done
  done
  for s in a b; do
    side "$s"
    machine "load after (uptime)" "$(uptime)"
  done
  "$candidate_bin/learner" bench --baseline "$work/a.tsv" --candidate "$work/b.tsv"
}

# peer_python NAME MODULE PACKAGES...: the python of a venv for one peer (made once, kept).
peer_python() {
  local name=$1 module=$2 venv
  shift 2
  venv=${MDNP_BENCH_PEERS:-$root/target/bench-peers}/$name
  if ! "$venv/bin/python" -c "import $module" 2>/dev/null; then
    echo "bench.sh: making the $name venv in $venv (pip install $*)" >&2
    python3 -m venv "$venv" >&2
    "$venv/bin/python" -m pip install -q "$@" >&2
  fi
  echo "$venv/bin/python"
}

# package_source: what the Python package is built from (the tree hashes of python/ and
# common/ at HEAD), or "unknown" outside a git checkout or with changes there not committed.
package_source() {
  local changed
  changed=$(git -C "$root" status --porcelain -- python common 2>/dev/null) || { echo unknown; return; }
  [[ -z "$changed" ]] || { echo unknown; return; }
  git -C "$root" rev-parse HEAD:python HEAD:common 2>/dev/null | tr '\n' ' ' || echo unknown
}

# python_package: the python of a venv with this tree's Python package: MDNP_PY_VENV as given,
# else one made under $MDNP_BENCH_PEERS/mdn-priors (as scripts/test.sh makes its own), whose
# package is built again when its sources are not the ones it was built from.
python_package() {
  local venv=${MDNP_PY_VENV:-${MDNP_BENCH_PEERS:-$root/target/bench-peers}/mdn-priors} source
  if [[ -n "${MDNP_PY_VENV:-}" ]]; then
    echo "$venv/bin/python"
    return
  fi
  source=$(package_source)
  if ! "$venv/bin/python" -c "import mdn_priors" 2>/dev/null || [[ "$source" == unknown ]] ||
    [[ "$(cat "$venv/mdnp-source" 2>/dev/null)" != "$source" ]]; then
    echo "bench.sh: building the Python package into $venv (pip install ./python: minutes)" >&2
    [[ -x "$venv/bin/python" ]] || python3 -m venv "$venv" >&2
    # (python/pyproject.toml's dependencies, then the package alone, replacing an older build)
    "$venv/bin/python" -m pip install -q "numpy>=1.21" "gymnasium>=1.0,<2" maturin >&2
    PATH="$venv/bin:$PATH" CARGO_TARGET_DIR="$venv/target" \
      "$venv/bin/python" -m pip install -q --no-build-isolation --force-reinstall --no-deps "$root/python" >&2
    echo "$source" >"$venv/mdnp-source"
  fi
  echo "$venv/bin/python"
}

# bench_peers: the learner's update, the JAX update and SB3's, alternately, on one core.
bench_peers() {
  local jax sb3 round one=()
  jax=$(peer_python jax optax jax optax numpy)
  if [[ -n "${MDNP_SB3_VENV:-}" ]]; then
    sb3=$MDNP_SB3_VENV/bin/python
  else
    sb3=$(peer_python sb3 stable_baselines3 stable-baselines3 gymnasium numpy)
  fi
  # the last core (fleets pin their learner to core 0)
  if command -v taskset >/dev/null; then one=(taskset -c "$(($(nproc) - 1))"); fi
  record python "$(python_package)" -m mdn_priors.bench --prior-bin "$bin/prior" "${yb[@]}"
  for ((round = 1; round <= 3; round++)); do
    record peer:learner "${one[@]}" "$bin/learner" bench "${lb[@]}"
    record peer:jax "${one[@]}" "$jax" "$root/scripts/peers/jax_ddpg.py" "${jb[@]}"
    record peer:sb3 "${one[@]}" "$sb3" "$root/scripts/peers/sb3_ddpg.py" "${sb[@]}"
  done
}

# with_hogs N CMD...: CMD beside N busy loops, stopped after it (and by the EXIT trap).
hogs=()
stop_hogs() {
  ((${#hogs[@]})) || return 0
  kill "${hogs[@]}" 2>/dev/null || true
  wait "${hogs[@]}" 2>/dev/null || true
  hogs=()
}
trap 'stop_hogs; mdnp_cleanup' EXIT
with_hogs() {
  local n=$1 i rc=0
  shift
  for ((i = 0; i < n; i++)); do
    yes >/dev/null &
    hogs+=("$!")
  done
  "$@" || rc=$?
  stop_hogs
  return "$rc"
}

# bench_hogs: actor bench idle, beside 1 and 2 hogs, alternately.
bench_hogs() {
  local round n
  for ((round = 1; round <= 3; round++)); do
    for n in 0 1 2; do
      machine "load before actor:hogs:$n round $round (uptime)" "$(uptime)"
      with_hogs "$n" record "actor:hogs:$n" "$bin/actor" bench --model "$model" "${ab[@]}"
    done
  done
}

# bench KIND: (re)measure one kind of figures.
bench() {
  case "$1" in
    learner) record learner "$bin/learner" bench "${lb[@]}" ;;
    prior) record prior "$bin/prior" bench --model "$model" "${pb[@]}" ;;
    actor) record actor "$bin/actor" bench --model "$model" "${ab[@]}" ;;
    actor:hogs) bench_hogs ;;
    fleet:rounds) bench_fleet_rounds ;;
    collect) record collect "$bin/prior" collect --domain pothole --source ddpg --seed 1 \
      --out "$work/pothole.csv" "${cb[@]}" ;;
    fleet:1:train) fleet fleet:1:train 1 "$episodes" ;;
    fleet:2:train) fleet fleet:2:train 2 "$episodes" ;;
    fleet:1:notrain) fleet fleet:1:notrain 1 "$free_episodes" --updates-per-step 0 ;;
    fleet:2:notrain) fleet fleet:2:notrain 2 "$free_episodes" --updates-per-step 0 ;;
    fleet:2:train:unacked) fleet fleet:2:train:unacked 2 "$episodes" ;;
    fleet:2:notrain:unacked) fleet fleet:2:notrain:unacked 2 "$free_episodes" --updates-per-step 0 ;;
    *) echo "bench.sh: no benchmark of kind '$1'" >&2; return 1 ;;
  esac
}

if [[ -n "$against" ]]; then
  bench_against
  exit 0
fi
for kind in ${kinds:-learner prior actor actor:hogs collect fleet:rounds fleet:1:notrain \
  fleet:2:notrain fleet:2:notrain:unacked}; do
  bench "$kind"
done
[[ -z "$compare" ]] && ((peers)) && bench_peers
if [[ -n "$experiment" ]]; then
  stages=$experiment/lockstep/stages.json
  [[ -f "$stages" ]] || { echo "bench.sh: no $stages: run scripts/experiment.sh --out $experiment first" >&2; exit 1; }
  printf '%s\t%s\t%s\n' experiment "scripts/experiment.sh --out $experiment (its stages.json)" \
    "$(tr -d '\n' <"$stages")" >>"$records"
  for f in "$experiment"/priors/*.collect.json; do
    [[ -e "$f" ]] && printf '%s\t%s\t%s\n' "experts:$(basename "$f" .collect.json)" \
      "prior collect (its $(basename "$f"))" "$(tr -d '\n' <"$f")" >>"$records"
  done
fi

machine "load after (uptime)" "$(uptime)"
if [[ -z "$compare" ]]; then
  # (from the repository's root, so that BENCHMARKS.md names docs/scaling.json as a reader finds it)
  scaling=()
  [[ -f "$root/docs/scaling.json" ]] && scaling=(--scaling docs/scaling.json)
  # the records beside it as JSON (BENCHMARKS.json), which --compare reads back
  (cd "$root" && "$bin/learner" bench --report "$records" --json "${out%.md}.json" "${scaling[@]}") >"$out"
  echo "bench.sh: wrote $out" >&2
  exit 0
fi
# The binaries decide which figures look worse; a busy machine makes a figure look worse now
# and then (back-to-back runs of one commit here differed by up to 1.5x at load 5-7), so those
# benchmarks run again, up to twice, and the best run of each figure counts.
rerun=$work/rerun.txt
for repeat in 1 2; do
  "$bin/learner" bench --compare "$compare" --records "$records" --rerun-file "$rerun" >/dev/null
  [[ -s "$rerun" ]] || break
  echo "bench.sh: looking worse, measured again ($repeat/2): $(tr '\n' ' ' <"$rerun")" >&2
  # fd 3: the benchmarks must not read the list as their stdin
  while read -r kind <&3; do
    bench "$kind"
  done 3<"$rerun"
done
"$bin/learner" bench --compare "$compare" --records "$records"
