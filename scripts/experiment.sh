#!/usr/bin/env bash
# The main job: the method's chapter-6 experiment, from nothing to figures and statistics.
# For each domain: collect expert data, train the prior (K=2 cross, K=4 pothole), run DDPG and
# DDPG-CAP on the target task over the seeds through scripts/fleet.sh fleets, then aggregate.
#
#   scripts/experiment.sh [--quick] [--seeds N] [--out DIR] [--async [--actors N] | --solo]
#                         [--priors DIR] [--parallel P] [--domains "cross pothole"]
#                         [--episodes E] [--pairs N] [--epochs E] [--tag NAME]
#                         [--arms "ddpg cap uniform-shield cap-shield cap-cover cap-dagger"]
#
# --quick: planner experts for pothole, 3 seeds (the newcomer's first run, < 10 minutes).
# Default: the method's DDPG experts for pothole, 5 cross seeds and 2 pothole seeds.
# Mode: one-actor --lockstep fleets by default, which equal `learner --solo` bit for bit, so
# the same command gives the same numbers however loaded the machine is; results in
# DIR/lockstep. --async: free-running fleets of N actors (default 1) under the rate limiter;
# results in DIR/async-N (compare two modes: learner report --compare DIR/lockstep DIR/async-1
# --out DIR/compare). Priors and their figures: DIR/priors, DIR/figures; --priors DIR2 takes
# DIR2's trained priors instead of collecting and training again.
# --seeds N sets both domains' seed count. --episodes/--pairs/--epochs shrink a run for tests.
# --arms (default "ddpg cap"): the method's two arms and the variants beyond it:
# uniform-shield / cap-shield (the exploration shielded against the domain's one-step
# look-ahead: the reference, it knows the dynamics), cap-cover (expert starts over the whole
# free region: planner escapes in pothole, the goal-directed corridor expert in cross),
# cap-dagger (the method's expert data plus states that DDPG and CAP runs on 5 source tasks
# visit in their first 50 episodes, labelled by the cover expert toward random goals).
# --domains also takes domain files (docs/environments.md); a file's runs and report are named
# by its file name (results in DIR/MODE/NAME/).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
quick=0 seeds="" out=results actors="" parallel="" domains="cross pothole" episodes=200
pairs="" epochs="" tag=exp async=0 solo=0 priors_from="" arms="ddpg cap"
while (($#)); do
  case "$1" in
    --quick) quick=1; shift ;;
    --seeds) seeds=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --actors) actors=$2; shift 2 ;;
    --async) async=1; shift ;;
    --solo) solo=1; shift ;;
    --priors) priors_from=$2; shift 2 ;;
    --parallel) parallel=$2; shift 2 ;;
    --domains) domains=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --pairs) pairs=$2; shift 2 ;;
    --epochs) epochs=$2; shift 2 ;;
    --tag) tag=$2; shift 2 ;;
    --arms) arms=$2; shift 2 ;;
    -h | --help) mdnp_usage ;;
    *) mdnp_usage "unknown flag '$1'" ;;
  esac
done

if ((async && solo)); then
  echo "experiment.sh: --solo and --async are two different modes: give one" >&2
  exit 1
elif ((solo)); then
  [[ -z "$actors" ]] || { echo "experiment.sh: --actors N needs --async" >&2; exit 1; }
  actors=1
  mode=solo
elif ((async)); then
  actors=${actors:-1}
  mode=async-$actors
elif [[ -n "$actors" ]]; then
  echo "experiment.sh: --actors N needs --async (the default lockstep mode has one actor per fleet)" >&2
  exit 1
else
  actors=1
  mode=lockstep
fi
# Chapter-6 runs measure environments whose steps cost nothing (common/src/step_cost.rs).
for domain in $domains; do
  if [[ -f "$domain" ]] && grep -Eq '^[[:space:]]*step_cost[[:space:]]*=' "$domain"; then
    echo "experiment.sh: $domain sets step_cost: chapter-6 runs take environments whose steps cost nothing (the cost is for scripts/scaling.sh); remove the key" >&2
    exit 1
  fi
done
mkdir -p "$out"
out=$(cd "$out" && pwd)
results=$out/$mode
mdnp_binaries
rm -rf "$results"
mkdir -p "$results"
export MDNP_RUNS="$results/runs"
bin=$MDNP_BIN
# Fleets at once. A lockstep fleet's learner and actor take turns (one core); a free-running
# one keeps its learner and actors busy at once.
if [[ -z "$parallel" ]]; then
  if ((async)); then per_fleet=$((actors + 1)); else per_fleet=1; fi
  parallel=$(( $(nproc) / per_fleet > 0 ? $(nproc) / per_fleet : 1 ))
fi
t0=$SECONDS
declare -A stage_s

stage() {
  local name=$1 s=$SECONDS
  shift
  echo "[$name] $*"
  "$@"
  stage_s[$name]=$((SECONDS - s))
  echo "[$name] done in ${stage_s[$name]}s"
}

# Domains: a name (cross, pothole) or a domain file, named by its file name; the kind of a file
# is its `base`.
declare -A domain_arg domain_kind
names=()
for entry in $domains; do
  case "$entry" in
    cross | pothole) name=$entry arg=$entry kind=$entry ;;
    *)
      [[ -f "$entry" ]] || { echo "experiment.sh: unknown domain '$entry' (cross, pothole or a domain file)" >&2; exit 1; }
      name=$(basename "$entry" .toml)
      arg=$(cd "$(dirname "$entry")" && pwd)/$(basename "$entry")
      kind=$(sed -n 's/^base *= *"\([a-z]*\)".*/\1/p' "$entry" | head -n 1)
      [[ "$kind" == cross || "$kind" == pothole ]] || { echo "experiment.sh: $entry has no base = \"cross\" or \"pothole\"" >&2; exit 1; }
      ;;
  esac
  names+=("$name")
  domain_arg[$name]=$arg
  domain_kind[$name]=$kind
done
for arm in $arms; do
  case "$arm" in
    ddpg | cap | uniform-shield | cap-shield | cap-cover | cap-dagger) ;;
    *) echo "experiment.sh: unknown arm '$arm' (ddpg cap uniform-shield cap-shield cap-cover cap-dagger)" >&2; exit 1 ;;
  esac
done
has_arm() { [[ " $arms " == *" $1 "* ]]; }

# The prior file stem of an arm (in $out/priors); ddpg arms measure the paired metric with the
# method's prior.
prior_stem() {
  case "$2" in
    cap-cover) echo "$1-cover" ;;
    cap-dagger) echo "$1-dagger" ;;
    *) echo "$1" ;;
  esac
}

# train_prior NAME STEM: train $out/priors/STEM.bin on STEM.csv and plot it.
train_prior() {
  local name=$1 stem=$2 k=4
  [[ "${domain_kind[$name]}" == cross ]] && k=2
  local train=("$bin/prior" train --data "$out/priors/$stem.csv" --domain "${domain_arg[$name]}" --components "$k"
    --out "$out/priors/$stem.bin" --seed 1)
  [[ -n "$epochs" ]] && train+=(--epochs "$epochs")
  stage "train-$stem" "${train[@]}"
  mkdir -p "$out/figures"
  "$bin/prior" plot --what data --data "$out/priors/$stem.csv" --domain "${domain_arg[$name]}" \
    --out "$out/figures/${stem}_expert_data.png" >/dev/null
  "$bin/prior" plot --what samples --model "$out/priors/$stem.bin" --out "$out/figures/${stem}_prior_samples.png" >/dev/null
  "$bin/prior" plot --what density --model "$out/priors/$stem.bin" --out "$out/figures/${stem}_prior_density.png" >/dev/null
  "$bin/prior" plot --what safety-map --model "$out/priors/$stem.bin" --out "$out/figures/${stem}_prior_safety_map.png" >/dev/null
  "$bin/prior" evaluate --model "$out/priors/$stem.bin" --safety-map --episodes 0 | tail -n 1 >"$out/priors/$stem.safety.json"
  echo "[plot-$stem] $out/figures/${stem}_*.png"
}

# Priors: collect, train, plot (or take trained ones).
mkdir -p "$out/priors"
stems=()
for name in "${names[@]}"; do
  for arm in $arms; do
    stem=$(prior_stem "$name" "$arm")
    [[ " ${stems[*]} " == *" $stem "* ]] || stems+=("$stem")
  done
done
for name in "${names[@]}"; do
  if [[ -n "$priors_from" ]]; then
    for stem in "${stems[@]}"; do
      [[ "$stem" == "$name" || "$stem" == "$name"-* ]] || continue
      [[ -f "$priors_from/$stem.bin" ]] || { echo "experiment.sh: no $priors_from/$stem.bin: train the priors first (drop --priors)" >&2; exit 1; }
      if [[ "$(cd "$priors_from" && pwd)" != "$out/priors" ]]; then
        cp "$priors_from/$stem.bin" "$priors_from/$stem.csv" "$out/priors/"
        # where the data came from (prior collect's facts), for the summary
        if [[ -f "$priors_from/$stem.collect.json" ]]; then cp "$priors_from/$stem.collect.json" "$out/priors/"; fi
      fi
      echo "[priors] $name: $priors_from/$stem.bin"
    done
    continue
  fi
  arg=${domain_arg[$name]}
  case "${domain_kind[$name]}" in
    cross) source=scripted ;;
    pothole) if ((quick)); then source=planner; else source=ddpg; fi ;;
  esac
  collect=("$bin/prior" collect --domain "$arg" --source "$source" --out "$out/priors/$name.csv" --seed 1)
  [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
  stage "collect-$name" "${collect[@]}"
  train_prior "$name" "$name"
  if has_arm cap-cover; then
    collect=("$bin/prior" collect --domain "$arg" --source cover --out "$out/priors/$name-cover.csv" --seed 1)
    [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
    stage "collect-$name-cover" "${collect[@]}"
    train_prior "$name" "$name-cover"
  fi
  if has_arm cap-dagger; then
    collect=("$bin/prior" collect --domain "$arg" --source dagger --prior "$out/priors/$name.bin"
      --base "$out/priors/$name.csv" --out "$out/priors/$name-dagger.csv" --seed 1)
    [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
    [[ -n "$episodes" ]] && collect+=(--episodes "$((episodes < 50 ? episodes : 50))")
    stage "collect-$name-dagger" "${collect[@]}"
    train_prior "$name" "$name-dagger"
  fi
done

# Runs: every (domain, arm, seed) as its own fleet, $parallel at once.
run_one() {
  local name=$1 arm=$2 seed=$3 run="$tag-$1-$2-s$3" s=$SECONDS method=cap
  [[ "$arm" == ddpg || "$arm" == uniform-shield ]] && method=ddpg
  if ((solo)); then
    mkdir -p "$MDNP_RUNS/$run"
    local cmd=("$bin/learner" --solo --domain "${domain_arg[$name]}" --method "$method" --episodes "$episodes"
      --seed "$seed" --prior "$out/priors/$(prior_stem "$name" "$arm").bin" --arm "$arm" --out "$MDNP_RUNS/$run")
    [[ "$arm" == *-shield ]] && cmd+=(--shield)
    if "${cmd[@]}" >"$MDNP_RUNS/$run/learner.log" 2>&1; then
      echo "[run] $run finished in $((SECONDS - s))s: $(grep -o '"asymptotic": [^,]*' "$MDNP_RUNS/$run/summary.json")"
      return 0
    fi
    echo "[run] $run FAILED (log in $MDNP_RUNS/$run/learner.log)" >&2
    return 1
  fi
  local up=("$root/scripts/fleet.sh" up "$run" --domain "${domain_arg[$name]}" --method "$method" --actors "$actors"
    --episodes "$episodes" --seed "$seed")
  ((async)) || up+=(--lockstep)
  # DDPG runs get the prior too: their learner measures the paired exploration metric with it.
  up+=(--prior "$out/priors/$(prior_stem "$name" "$arm").bin" -- --arm "$arm")
  [[ "$arm" == *-shield ]] && up+=(--shield)
  if "${up[@]}" >/dev/null && "$root/scripts/fleet.sh" wait "$run"; then
    "$root/scripts/fleet.sh" down "$run" >/dev/null
    echo "[run] $run finished in $((SECONDS - s))s: $(grep -o '"asymptotic": [^,]*' "$MDNP_RUNS/$run/summary.json")"
  else
    "$root/scripts/fleet.sh" down "$run" >/dev/null 2>&1 || true
    echo "[run] $run FAILED (logs in $MDNP_RUNS/$run)" >&2
    return 1
  fi
}

runs_start=$SECONDS
jobs_list=()
for name in "${names[@]}"; do
  n=$seeds
  if [[ -z "$n" ]]; then
    if ((quick)); then n=3; elif [[ "${domain_kind[$name]}" == cross ]]; then n=5; else n=2; fi
  fi
  for arm in $arms; do
    for ((seed = 1; seed <= n; seed++)); do
      jobs_list+=("$name $arm $seed")
    done
  done
done
echo "[runs] ${#jobs_list[@]} runs ($mode), $parallel at once, $episodes episodes each"
# The runs' progress and time left (a bar on a terminal), from the files they write; started
# outside this shell's jobs so that `wait -n` below sees the runs only.
watch_pid_file=$results/.watch.pid
("$bin/learner" watch --runs "$MDNP_RUNS" --total "${#jobs_list[@]}" --episodes "$episodes" &
  echo $! >"$watch_pid_file")
stop_watch() {
  [[ -f "$watch_pid_file" ]] || return 0
  kill "$(cat "$watch_pid_file")" 2>/dev/null || true
  rm -f "$watch_pid_file"
}
trap stop_watch EXIT
failed=0
running=0
for job in "${jobs_list[@]}"; do
  read -r d m s <<<"$job"
  run_one "$d" "$m" "$s" &
  running=$((running + 1))
  if ((running >= parallel)); then
    wait -n || failed=$((failed + 1))
    running=$((running - 1))
  fi
done
while ((running > 0)); do
  wait -n || failed=$((failed + 1))
  running=$((running - 1))
done
stage_s[runs]=$((SECONDS - runs_start))
stop_watch
((failed == 0)) || { echo "experiment.sh: $failed run(s) failed" >&2; exit 1; }

# One report over the named domains; each domain file gets its own (its runs carry its kind's
# name, so they would mix with the named domain's).
builtin_runs=() files=()
for name in "${names[@]}"; do
  if [[ "$name" == "${domain_kind[$name]}" ]]; then
    builtin_runs+=("$MDNP_RUNS"/"$tag-$name"-*)
  else
    files+=("$name")
  fi
done
if ((${#builtin_runs[@]})); then
  stage report "$bin/learner" report --runs "${builtin_runs[@]}" --out "$results" --experts "$out/priors"
  for f in "$out"/figures/*.png; do
    [[ -e "$f" ]] && cp "$f" "$results/"
  done
fi
for name in "${files[@]}"; do
  stage "report-$name" "$bin/learner" report --runs "$MDNP_RUNS"/"$tag-$name"-* --out "$results/$name" --experts "$out/priors"
  for f in "$out"/figures/"$name"*.png; do
    [[ -e "$f" ]] && cp "$f" "$results/$name/"
  done
done
echo "[done] total ${SECONDS}s (from start $((SECONDS - t0))s); stages:"
for k in "${!stage_s[@]}"; do
  printf '  %-18s %6ss\n' "$k" "${stage_s[$k]}"
done | sort
# The stages' wall times for BENCHMARKS.md (scripts/bench.sh --experiment DIR).
{
  printf '{"total_s": %s' "$((SECONDS - t0))"
  for k in "${!stage_s[@]}"; do printf ', "%s_s": %s' "$k" "${stage_s[$k]}"; done
  printf ', "runs": %s, "parallel": %s, "uptime_after": "%s"}\n' "${#jobs_list[@]}" "$parallel" "$(uptime)"
} >"$results/stages.json"
echo "results: $results/summary.md"
