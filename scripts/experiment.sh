#!/usr/bin/env bash
# The main job: the method's chapter-6 experiment, from nothing to figures and statistics.
# For each domain: collect expert data, train the prior (K=2 cross, K=4 pothole), run DDPG and
# DDPG-CAP on the target task over the seeds through scripts/fleet.sh fleets, then aggregate.
#
#   scripts/experiment.sh [--quick] [--seeds N] [--out DIR] [--async [--actors N] | --solo]
#                         [--priors DIR] [--parallel P] [--domains "cross pothole"]
#                         [--episodes E] [--pairs N] [--epochs E] [--tag NAME] [--force]
#                         [--arms "ddpg cap uniform-shield cap-shield cap-cover cap-dagger cap-goal
#                                  cap-portable cap-portable-dagger cap-gated"]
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
# visit in their first 50 episodes, labelled by the cover expert toward random goals),
# cap-goal (a goal-conditioned prior p(a | s, g), asked toward the target task's goal: trained
# on the method's pothole expert data with each pair's task goal, in cross on the goal-labelled
# scripted expert; beyond the method, whose prior is task-agnostic).
# cap-portable / cap-portable-dagger (docs/portable.md): one prior on perception features,
# trained once on the built-in pothole and cross layouts' expert (or DAgger) data and used
# unchanged on every domain, which it never collects or trains on; cap-gated: the method's
# prior with the gate w(s) (an exploratory step takes its sample with probability w(s), a
# uniform action otherwise).
# --domains also takes domain files (docs/environments.md); a file's runs and report are named
# by its file name (results in DIR/MODE/NAME/).
# The protocol's decisions (each arm's method and flags, K, expert sources, seeds, the runs) are
# `learner experiment plan`'s (learner/src/experiment.rs), kept as DIR/MODE/plan.json; this
# script checks the arguments, launches what the plan says and schedules the runs.
# Safety: every argument is checked before any work. An existing DIR/MODE (or DIR/priors, when
# this run would train new ones) is never replaced without --force; the run writes into
# DIR/MODE.partial.XXXXXX and moves it into place only when complete, so a failed or
# interrupted run leaves earlier results as they were. Fleets are named TAG-ID-N, ID unique to
# this invocation (two experiments at once never share a fleet); the run folders are named
# TAG-DOMAIN-ARM-sSEED. Ctrl-C or SIGTERM stops every fleet and process it started, removes
# their shared memory and names the partial output.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
quick=0 seeds="" out=results actors="" parallel="" domains="cross pothole" episodes=200
pairs="" epochs="" tag=exp async=0 solo=0 priors_from="" arms="ddpg cap" force=0
die() {
  echo "experiment.sh: $*" >&2
  exit 1
}
while (($#)); do
  case "$1" in
    --quick) quick=1; shift; continue ;;
    --async) async=1; shift; continue ;;
    --solo) solo=1; shift; continue ;;
    --force) force=1; shift; continue ;;
    -h | --help) mdnp_usage ;;
    --seeds | --out | --actors | --priors | --parallel | --domains | --episodes | --pairs | --epochs | --tag | --arms)
      if (($# < 2)) || [[ "$2" == --* ]]; then die "$1 needs a value (see --help)"; fi ;;
    *) mdnp_usage "unknown flag '$1'" ;;
  esac
  case "$1" in
    --seeds) seeds=$2 ;;
    --out) out=$2 ;;
    --actors) actors=$2 ;;
    --priors) priors_from=$2 ;;
    --parallel) parallel=$2 ;;
    --domains) domains=$2 ;;
    --episodes) episodes=$2 ;;
    --pairs) pairs=$2 ;;
    --epochs) epochs=$2 ;;
    --tag) tag=$2 ;;
    --arms) arms=$2 ;;
  esac
  shift 2
done
for flag in seeds actors parallel pairs epochs; do
  [[ -z "${!flag}" ]] || mdnp_count experiment.sh "--$flag" "${!flag}"
done
mdnp_count experiment.sh --episodes "$episodes"
# The tag starts every fleet name, which iceoryx2's paths limit (docs/design.md).
[[ "$tag" =~ ^[A-Za-z0-9_-]{1,16}$ ]] || die "--tag must be 1 to 16 characters of [A-Za-z0-9_-], not '$tag'"
[[ -n "$out" ]] || die "--out needs a folder"
[[ -n "${domains// /}" ]] || die "--domains needs at least one domain (cross, pothole or a domain file)"
all_arms="ddpg cap uniform-shield cap-shield cap-cover cap-dagger cap-goal cap-portable cap-portable-dagger cap-gated"
[[ -n "${arms// /}" ]] || die "--arms needs at least one arm ($all_arms)"
if ((async && solo)); then
  die "--solo and --async are two different modes: give one"
elif ((solo)); then
  [[ -z "$actors" ]] || die "--actors N needs --async"
  actors=1
  mode=solo
elif ((async)); then
  actors=${actors:-1}
  mode=async-$actors
elif [[ -n "$actors" ]]; then
  die "--actors N needs --async (the default lockstep mode has one actor per fleet)"
else
  actors=1
  mode=lockstep
fi
# Chapter-6 runs measure environments whose steps cost nothing (common/src/step_cost.rs).
for domain in $domains; do
  if [[ -f "$domain" ]] && grep -Eq '^[[:space:]]*step_cost[[:space:]]*=' "$domain"; then
    die "$domain sets step_cost: chapter-6 runs take environments whose steps cost nothing (the cost is for scripts/scaling.sh); remove the key"
  fi
done
# Domains: a name (cross, pothole) or a domain file, named by its file name; the kind of a file
# is its `base`.
declare -A domain_arg
names=() plan_domains=()
for entry in $domains; do
  case "$entry" in
    cross | pothole) name=$entry arg=$entry kind=$entry ;;
    *)
      [[ -f "$entry" ]] || die "--domains: unknown domain '$entry' (cross, pothole or a domain file)"
      name=$(basename "$entry" .toml)
      arg=$(cd "$(dirname "$entry")" && pwd)/$(basename "$entry")
      kind=$(sed -n 's/^base *= *"\([a-z]*\)".*/\1/p' "$entry" | head -n 1)
      [[ "$kind" == cross || "$kind" == pothole ]] || die "--domains: $entry has no base = \"cross\" or \"pothole\""
      ;;
  esac
  [[ -z "${domain_arg[$name]:-}" ]] || die "--domains names '$name' twice (its runs and report would mix): rename the domain file"
  names+=("$name")
  domain_arg[$name]=$arg
  plan_domains+=("$arg")
done
seen=" "
for arm in $arms; do
  case "$arm" in
    ddpg | cap | uniform-shield | cap-shield | cap-cover | cap-dagger | cap-goal) ;;
    cap-portable | cap-portable-dagger | cap-gated) ;;
    *) die "--arms: unknown arm '$arm' ($all_arms)" ;;
  esac
  [[ "$seen" != *" $arm "* ]] || die "--arms names '$arm' twice"
  seen+="$arm "
done
has_arm() { [[ " $arms " == *" $1 "* ]]; }

out=$(realpath -m "$out")
final=$out/$mode
# Priors: trained here (into the partial folder, then DIR/priors), or taken from --priors DIR2
# (read in place when DIR2 is DIR/priors, else copied).
train_here=1 write_priors=1
if [[ -n "$priors_from" ]]; then
  [[ -d "$priors_from" ]] || die "--priors: no folder '$priors_from'"
  priors_from=$(cd "$priors_from" && pwd)
  train_here=0
  [[ "$priors_from" != "$out/priors" ]] || write_priors=0
fi
if [[ -e "$final" ]] && ((!force)); then
  die "$final exists; --force to replace it or --out another"
fi
if ((write_priors)) && [[ -e "$out/priors" ]] && ((!force)); then
  die "$out/priors exists; --priors $out/priors to reuse its priors, --force to replace it, or --out another"
fi

mdnp_binaries
# The protocol's decisions (learner/src/experiment.rs): per domain its kind, K, expert source
# and seeds; per arm its method and flags; the prior stems; the runs, "DOMAIN ARM SEED STEM".
plan_args=(--domains "${plan_domains[*]}" --arms "$arms" --episodes "$episodes")
((quick)) && plan_args+=(--quick)
((solo)) && plan_args+=(--solo)
((async)) && plan_args+=(--async --actors "$actors")
[[ -n "$seeds" ]] && plan_args+=(--seeds "$seeds")
plan_lines=$("$bin/learner" experiment plan "${plan_args[@]}") || exit 1
declare -A domain_kind domain_k domain_source seeds_of arm_method arm_run arm_train
stems=() jobs_list=()
while IFS=$'\t' read -r what a b c d e f; do
  case "$what" in
    domain | source)
      domain_kind[$a]=$c domain_k[$a]=$d domain_source[$a]=$e seeds_of[$a]=$f
      [[ "$what" == domain ]] || domain_arg[$a]=$b
      ;;
    arm)
      [[ "$c" != - ]] || c=""
      [[ "$d" != - ]] || d=""
      arm_method[$a]=$b arm_run[$a]=$c arm_train[$a]=$d
      ;;
    stem) stems+=("$a") ;;
    run) jobs_list+=("$a $b $c $d") ;;
  esac
done <<<"$plan_lines"
if [[ -n "$priors_from" ]]; then
  for stem in "${stems[@]}"; do
    [[ -f "$priors_from/$stem.bin" ]] || die "--priors: no $priors_from/$stem.bin: train the priors first (drop --priors)"
  done
fi
mkdir -p "$out"
partial=$(mktemp -d "$final.partial.XXXXXX")
results=$partial/results
pri=$out/priors figs=$out/figures
if ((write_priors)); then pri=$partial/priors; fi
if ((train_here)); then figs=$partial/figures; fi
mkdir -p "$results/runs" "$pri"
"$bin/learner" experiment plan "${plan_args[@]}" --json >"$results/plan.json"
export MDNP_RUNS="$results/runs"
# Fleet names: the tag, an id unique to this invocation (the pid, unique among running
# processes, and random bits against a dead run's leftovers) and the run's number.
uid=$(printf '%x%03x' $$ $((RANDOM % 4096)))
# Fleets at once. A lockstep fleet's learner and actor take turns (one core); a free-running
# one keeps its learner and actors busy at once.
if [[ -z "$parallel" ]]; then
  if ((async)); then per_fleet=$((actors + 1)); else per_fleet=1; fi
  parallel=$(( $(nproc) / per_fleet > 0 ? $(nproc) / per_fleet : 1 ))
fi
t0=$SECONDS
declare -A stage_s

# A failed or interrupted run: one line saying where its partial output is; the results folder
# of an earlier run is as it was.
reported=0
kept() {
  if [[ -e "$final" ]]; then echo "; $final is as it was"; fi
}
on_exit() {
  local code=$?
  stop_watch
  if ((code != 0 && !reported)); then
    echo "experiment.sh: the run did not complete; partial output in $partial$(kept)" >&2
  fi
}
# SIGINT/SIGTERM: mdnp_trap_interrupts (scripts/lib.sh) has ended every process this script
# started; the fleets whose up or wait had already returned go down here.
on_interrupt() {
  local f n=0
  for f in "$MDNP_RUNS/$tag-$uid"-*; do
    [[ -d "$f" ]] || continue
    "$root/scripts/fleet.sh" down "$(basename "$f")" >/dev/null 2>&1 || true
    n=$((n + 1))
  done
  stop_watch
  reported=1
  echo "experiment.sh: interrupted (SIG$1): stopped every process of the run and its $n unfinished fleet(s), their shared memory removed; partial output in $partial$(kept)" >&2
}
watch_pid_file=$partial/.watch.pid
stop_watch() {
  [[ -f "$watch_pid_file" ]] || return 0
  kill "$(cat "$watch_pid_file")" 2>/dev/null || true
  rm -f "$watch_pid_file"
}
trap on_exit EXIT
mdnp_trap_interrupts on_interrupt

# The plan, and an ETA from the stage times of the full protocol on this project's 2-core
# machine when idle (docs/results-full/stages.json: 40 runs of 200 episodes, 2 at once, in 69 s;
# 171 s for the DDPG experts' collection; a few seconds per prior trained), scaled by the load.
plan_seeds=""
for name in "${names[@]}"; do plan_seeds+=" $name ${seeds_of[$name]},"; done
echo "[plan] $mode: domains ${names[*]}; arms $arms; seeds${plan_seeds%,}; $episodes episodes per run"
eta_s=$(( ${#jobs_list[@]} * episodes * 173 / 10000 / parallel ))
if ((train_here)); then
  eta_s=$((eta_s + 5 * ${#stems[@]}))
  for name in "${names[@]}"; do
    if [[ "${domain_kind[$name]}" == pothole ]] && ((!quick)); then eta_s=$((eta_s + 175)); fi
  done
  echo "[plan] stages: collect and train ${#stems[@]} prior(s) (${stems[*]}), ${#jobs_list[@]} runs ($parallel at once), report; into $final"
else
  echo "[plan] stages: priors from $priors_from, ${#jobs_list[@]} runs ($parallel at once), report; into $final"
fi
# On a busy machine each process gets about nproc / (load + this run's processes) of a core.
read -r load _ </proc/loadavg
human() { if (($1 < 120)); then echo "$(($1 + 1)) s"; else echo "$((($1 + 59) / 60)) min"; fi; }
busy_s=$(awk -v t="$eta_s" -v l="$load" -v p="$parallel" -v n="$(nproc)" \
  'BEGIN { f = (l + p) / n; if (f < 1) f = 1; printf "%d", t * f }')
echo "[plan] ETA about $(human "$busy_s") at the load now ($load on $(nproc) cores; $(human "$eta_s") when idle); the runs stage shows its own time left"

stage() {
  local name=$1 s=$SECONDS
  shift
  echo "[$name] $*"
  mdnp_run "$@"
  stage_s[$name]=$((SECONDS - s))
  echo "[$name] done in ${stage_s[$name]}s"
}

# train_prior NAME STEM [FLAGS]: train $pri/STEM.bin on STEM.csv and plot it.
train_prior() {
  local name=$1 stem=$2
  shift 2
  local train=("$bin/prior" train --data "$pri/$stem.csv" --domain "${domain_arg[$name]}" --components "${domain_k[$name]}"
    --out "$pri/$stem.bin" --seed 1 "$@")
  [[ -n "$epochs" ]] && train+=(--epochs "$epochs")
  stage "train-$stem" "${train[@]}"
  mkdir -p "$figs"
  "$bin/prior" plot --what data --data "$pri/$stem.csv" --domain "${domain_arg[$name]}" \
    --out "$figs/${stem}_expert_data.png" >/dev/null
  "$bin/prior" plot --what samples --model "$pri/$stem.bin" --out "$figs/${stem}_prior_samples.png" >/dev/null
  "$bin/prior" plot --what density --model "$pri/$stem.bin" --out "$figs/${stem}_prior_density.png" >/dev/null
  "$bin/prior" plot --what safety-map --model "$pri/$stem.bin" --out "$figs/${stem}_prior_safety_map.png" >/dev/null
  "$bin/prior" evaluate --model "$pri/$stem.bin" --safety-map --episodes 0 | tail -n 1 >"$pri/$stem.safety.json"
  echo "[plot-$stem] $figs/${stem}_*.png"
}

# The portable priors (docs/portable.md), once for every domain: the built-in layouts' expert
# data (and DAgger data), as src-pothole and src-cross, the perception MDN on both.
portable_sources() {
  local src kind collect
  for kind in pothole cross; do
    src=src-$kind
    collect=("$bin/prior" collect --domain "$kind" --source "${domain_source[$src]}" --out "$pri/$src.csv" --seed 1)
    [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
    stage "collect-$src" "${collect[@]}"
    if has_arm cap-portable-dagger; then
      train_prior "$src" "$src"
      collect=("$bin/prior" collect --domain "$kind" --source dagger --prior "$pri/$src.bin"
        --base "$pri/$src.csv" --out "$pri/$src-dagger.csv" --seed 1)
      [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
      [[ -n "$episodes" ]] && collect+=(--episodes "$((episodes < 50 ? episodes : 50))")
      stage "collect-$src-dagger" "${collect[@]}"
    fi
  done
  local stem suffix train data
  for stem in portable portable-dagger; do
    has_arm "cap-$stem" || continue
    suffix=${stem#portable}
    # one --data list, the files' domains in the same order
    data="$pri/src-pothole$suffix.csv,$pri/src-cross$suffix.csv"
    train=("$bin/prior" train --perception --data "$data" --data-domains "pothole,cross"
      --domain pothole --components 4 --out "$pri/$stem.bin" --seed 1)
    [[ -n "$epochs" ]] && train+=(--epochs "$epochs")
    stage "train-$stem" "${train[@]}"
  done
}

# Each portable prior's safety map on every domain (PRIORS/NAME-STEM.safety.json, the figure
# beside the domain's).
portable_maps() {
  local name stem
  for stem in portable portable-dagger; do
    has_arm "cap-$stem" || continue
    for name in "${names[@]}"; do
      mkdir -p "$figs"
      "$bin/prior" plot --what safety-map --model "$pri/$stem.bin" --domain "${domain_arg[$name]}" \
        --out "$figs/$name-${stem}_prior_safety_map.png" >/dev/null
      "$bin/prior" evaluate --model "$pri/$stem.bin" --domain "${domain_arg[$name]}" --safety-map \
        --episodes 0 | tail -n 1 >"$pri/$name-$stem.safety.json"
      echo "[plot-$name-$stem] $figs/$name-${stem}_prior_safety_map.png"
    done
  done
}

# Priors: collect, train, plot (or take trained ones).
if [[ -z "$priors_from" ]] && { has_arm cap-portable || has_arm cap-portable-dagger; }; then
  portable_sources
fi
for name in "${names[@]}"; do
  if [[ -n "$priors_from" ]]; then
    for stem in "${stems[@]}"; do
      [[ "$stem" == "$name" || "$stem" == "$name"-* || ("$stem" == portable* && "$name" == "${names[0]}") ]] || continue
      if ((write_priors)); then
        cp "$priors_from/$stem.bin" "$pri/"
        # (a portable prior's data are the sources' files, src-*.csv)
        [[ "$stem" == portable* ]] || cp "$priors_from/$stem.csv" "$pri/"
        # where the data came from (prior collect's facts), for the summary
        if [[ -f "$priors_from/$stem.collect.json" ]]; then cp "$priors_from/$stem.collect.json" "$pri/"; fi
      fi
      echo "[priors] $name: $priors_from/$stem.bin"
    done
    continue
  fi
  arg=${domain_arg[$name]}
  collect=("$bin/prior" collect --domain "$arg" --source "${domain_source[$name]}" --out "$pri/$name.csv" --seed 1)
  [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
  stage "collect-$name" "${collect[@]}"
  train_prior "$name" "$name"
  if has_arm cap-cover; then
    collect=("$bin/prior" collect --domain "$arg" --source cover --out "$pri/$name-cover.csv" --seed 1)
    [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
    stage "collect-$name-cover" "${collect[@]}"
    train_prior "$name" "$name-cover"
  fi
  if has_arm cap-dagger; then
    collect=("$bin/prior" collect --domain "$arg" --source dagger --prior "$pri/$name.bin"
      --base "$pri/$name.csv" --out "$pri/$name-dagger.csv" --seed 1)
    [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
    [[ -n "$episodes" ]] && collect+=(--episodes "$((episodes < 50 ? episodes : 50))")
    stage "collect-$name-dagger" "${collect[@]}"
    train_prior "$name" "$name-dagger"
  fi
  if has_arm cap-goal; then
    # pothole: the method's expert data, whose pairs record their task's goal; cross: the
    # goal-labelled scripted expert.
    if [[ "${domain_kind[$name]}" == cross ]]; then
      collect=("$bin/prior" collect --domain "$arg" --source scripted-goal --out "$pri/$name-goal.csv" --seed 1)
      [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
      stage "collect-$name-goal" "${collect[@]}"
    else
      cp "$pri/$name.csv" "$pri/$name-goal.csv"
      cp "$pri/$name.collect.json" "$pri/$name-goal.collect.json"
    fi
    read -ra flags <<<"${arm_train[cap-goal]}"
    train_prior "$name" "$name-goal" "${flags[@]}"
  fi
  if has_arm cap-gated; then
    # the method's data and training (so the method's network), with the gate's data
    cp "$pri/$name.csv" "$pri/$name-gated.csv"
    cp "$pri/$name.collect.json" "$pri/$name-gated.collect.json"
    read -ra flags <<<"${arm_train[cap-gated]}"
    train_prior "$name" "$name-gated" "${flags[@]}"
  fi
done
if ((train_here)); then portable_maps; fi

# Runs: every (domain, arm, seed) as its own fleet, $parallel at once.
# run_one NAME ARM SEED STEM N: run number N, with the prior STEM. A fleet's folder is named by
# the fleet and renamed to the run's name once the fleet is down.
run_one() {
  local name=$1 arm=$2 seed=$3 stem=$4 run="$tag-$1-$2-s$3" fleet="$tag-$uid-$5" s=$SECONDS flags
  read -ra flags <<<"${arm_run[$arm]}"
  if ((solo)); then
    mkdir -p "$MDNP_RUNS/$run"
    local cmd=("$bin/learner" --solo --domain "${domain_arg[$name]}" --method "${arm_method[$arm]}" --episodes "$episodes"
      --seed "$seed" --prior "$pri/$stem.bin" --arm "$arm" --out "$MDNP_RUNS/$run" "${flags[@]}")
    if "${cmd[@]}" >"$MDNP_RUNS/$run/learner.log" 2>&1; then
      echo "[run] $run finished in $((SECONDS - s))s: $(grep -o '"asymptotic": [^,]*' "$MDNP_RUNS/$run/summary.json")"
      return 0
    fi
    echo "[run] $run FAILED (log in $MDNP_RUNS/$run/learner.log)" >&2
    return 1
  fi
  local up=("$root/scripts/fleet.sh" up "$fleet" --domain "${domain_arg[$name]}" --method "${arm_method[$arm]}"
    --actors "$actors" --episodes "$episodes" --seed "$seed")
  ((async)) || up+=(--lockstep)
  # DDPG runs get the prior too: their learner measures the paired exploration metric with it.
  up+=(--prior "$pri/$stem.bin" -- --arm "$arm" "${flags[@]}")
  # fleet.sh's own lines go to a file, shown when the run fails (not when it was interrupted).
  local err=$MDNP_RUNS/$fleet.err
  if "${up[@]}" >/dev/null 2>"$err" && "$root/scripts/fleet.sh" wait "$fleet" 2>>"$err"; then
    "$root/scripts/fleet.sh" down "$fleet" >/dev/null 2>>"$err"
    mv "$MDNP_RUNS/$fleet" "$MDNP_RUNS/$run"
    rm -f "$err"
    echo "[run] $run finished in $((SECONDS - s))s: $(grep -o '"asymptotic": [^,]*' "$MDNP_RUNS/$run/summary.json")"
  else
    "$root/scripts/fleet.sh" down "$fleet" >/dev/null 2>&1 || true
    [[ -d "$MDNP_RUNS/$fleet" ]] && mv "$MDNP_RUNS/$fleet" "$MDNP_RUNS/$run"
    cat "$err" >&2 || true
    rm -f "$err"
    echo "[run] $run FAILED (logs in $MDNP_RUNS/$run)" >&2
    return 1
  fi
}

runs_start=$SECONDS
echo "[runs] ${#jobs_list[@]} runs ($mode), $parallel at once, $episodes episodes each"
# The runs' progress and time left (a bar on a terminal), from the files they write; started
# outside this shell's jobs so that `wait -n` below sees the runs only.
("$bin/learner" watch --runs "$MDNP_RUNS" --total "${#jobs_list[@]}" --episodes "$episodes" &
  echo $! >"$watch_pid_file")
failed=0
running=0
j=0
for job in "${jobs_list[@]}"; do
  read -r d m s st <<<"$job"
  j=$((j + 1))
  run_one "$d" "$m" "$s" "$st" "$j" &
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
((failed == 0)) || die "$failed run(s) failed"

# One report over the named domains; each domain file gets its own (its runs carry its kind's
# name, so they would mix with the named domain's).
builtin_runs=() files=()
runs_of() {
  local job d m s
  for job in "${jobs_list[@]}"; do
    read -r d m s _ <<<"$job"
    [[ "$d" == "$1" ]] && echo "$MDNP_RUNS/$tag-$d-$m-s$s"
  done
}
for name in "${names[@]}"; do
  if [[ "$name" == "${domain_kind[$name]}" ]]; then
    mapfile -t -O "${#builtin_runs[@]}" builtin_runs < <(runs_of "$name")
  else
    files+=("$name")
  fi
done
if ((${#builtin_runs[@]})); then
  stage report "$bin/learner" report --runs "${builtin_runs[@]}" --out "$results" --experts "$pri"
  for f in "$figs"/*.png; do
    [[ -e "$f" ]] && cp "$f" "$results/"
  done
fi
for name in "${files[@]}"; do
  mapfile -t file_runs < <(runs_of "$name")
  stage "report-$name" "$bin/learner" report --runs "${file_runs[@]}" --out "$results/$name" --experts "$pri"
  for f in "$figs"/"$name"*.png; do
    [[ -e "$f" ]] && cp "$f" "$results/$name/"
  done
done
echo "[done] total ${SECONDS}s (from start $((SECONDS - t0))s); stages:"
for k in "${!stage_s[@]}"; do
  printf '  %-18s %6ss\n' "$k" "${stage_s[$k]}"
done | sort
# The stages' wall times for BENCHMARKS.md (scripts/bench.sh --experiment DIR).
stage_list=()
for k in "${!stage_s[@]}"; do stage_list+=("$k=${stage_s[$k]}"); done
"$bin/learner" experiment stages --total "$((SECONDS - t0))" --runs "${#jobs_list[@]}" --parallel "$parallel" \
  --uptime "$(uptime)" --out "$results/stages.json" -- "${stage_list[@]}"

# Complete: into place (an earlier folder, --force, goes only now).
replace() {
  if [[ -e "$2" ]]; then
    mv "$2" "$partial/replaced"
    rm -rf "$partial/replaced"
  fi
  mv "$1" "$2"
}
if ((write_priors)); then replace "$pri" "$out/priors"; fi
if ((train_here)); then replace "$figs" "$out/figures"; fi
replace "$results" "$final"
rmdir "$partial"
reported=1

# The headline: `learner report --headline` (cap against ddpg), per report.
if has_arm ddpg && has_arm cap; then
  for summary in "$final/summary.json" "$final"/*/summary.json; do
    [[ -f "$summary" ]] || continue
    echo "[headline] ${summary#"$out/"}"
    "$bin/learner" report --headline "$summary" || true
  done
fi
echo "results: $final/summary.md"
