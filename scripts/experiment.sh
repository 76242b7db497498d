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
# The protocol's decisions (each arm's method and flags, K, expert sources, seeds, the steps
# that make each prior, the runs) and its argument checks are `learner experiment plan`'s
# (learner/src/experiment.rs), kept as DIR/MODE/plan.json; this script checks its flags'
# values and folders, executes the plan's steps, launches its runs and schedules them.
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
pairs="" epochs="" tag=exp async=0 solo=0 priors="" arms="ddpg cap" force=0
die() {
  echo "experiment.sh: $*" >&2
  exit 1
}
mdnp_flags "quick async solo force" "seeds out actors priors parallel domains episodes pairs epochs tag arms" "$@"
priors_from=$priors
mdnp_counts seeds actors parallel pairs epochs
mdnp_count experiment.sh --episodes "$episodes"
[[ -n "$out" ]] || die "--out needs a folder"
has_arm() { [[ " $arms " == *" $1 "* ]]; }

out=$(realpath -m "$out")
# Priors: trained here (into the partial folder, then DIR/priors), or taken from --priors DIR2
# (read in place when DIR2 is DIR/priors, else copied).
train_here=1 write_priors=1
if [[ -n "$priors_from" ]]; then
  [[ -d "$priors_from" ]] || die "--priors: no folder '$priors_from'"
  priors_from=$(cd "$priors_from" && pwd)
  train_here=0
  [[ "$priors_from" != "$out/priors" ]] || write_priors=0
fi
# Domain files by their absolute paths (the runs read them from other folders).
plan_domains=()
for entry in $domains; do
  [[ ! -f "$entry" ]] || entry=$(cd "$(dirname "$entry")" && pwd)/$(basename "$entry")
  plan_domains+=("$entry")
done

mdnp_binaries
# The protocol's decisions (learner/src/experiment.rs), which also checks the arguments that
# are decisions (arms, domains, modes, the tag): per domain its kind, K, expert source and
# seeds; per arm its method and flags; the prior stems; the steps that make each prior; the
# runs, "DOMAIN ARM SEED STEM".
plan_args=(--domains "${plan_domains[*]}" --arms "$arms" --episodes "$episodes" --tag "$tag")
((quick)) && plan_args+=(--quick)
((solo)) && plan_args+=(--solo)
((async)) && plan_args+=(--async)
[[ -n "$actors" ]] && plan_args+=(--actors "$actors")
[[ -n "$seeds" ]] && plan_args+=(--seeds "$seeds")
[[ -n "$pairs" ]] && plan_args+=(--pairs "$pairs")
[[ -n "$epochs" ]] && plan_args+=(--epochs "$epochs")
[[ -n "$priors_from" ]] && plan_args+=(--priors "$priors_from")
((write_priors)) || plan_args+=(--priors-in-place)
# (its one error line, without the binary's "error: ", as this script's; its stderr is kept
# apart, so that a line it logs can never be read as part of the plan)
plan_err=$(mktemp)
if ! plan_lines=$("$bin/learner" experiment plan "${plan_args[@]}" 2>"$plan_err"); then
  plan_msg=$(<"$plan_err")
  rm -f "$plan_err"
  die "${plan_msg#error: }"
fi
cat "$plan_err" >&2
rm -f "$plan_err"
actors=${actors:-1}
declare -A domain_arg domain_kind seeds_of arm_method arm_run
names=() stems=() steps=() jobs_list=()
while IFS= read -r line; do
  IFS=$'\t' read -r what a b c d _ f <<<"$line"
  case "$what" in
    mode) mode=$a ;;
    domain | source)
      domain_arg[$a]=$b domain_kind[$a]=$c seeds_of[$a]=$f
      [[ "$what" == source ]] || names+=("$a")
      ;;
    arm)
      [[ "$c" != - ]] || c=""
      arm_method[$a]=$b arm_run[$a]=$c
      ;;
    stem) stems+=("$a") ;;
    stage | quiet | last-line | copy | say) steps+=("$line") ;;
    run) jobs_list+=("$a $b $c $d") ;;
  esac
done <<<"$plan_lines"
final=$out/$mode
if [[ -e "$final" ]] && ((!force)); then
  die "$final exists; --force to replace it or --out another"
fi
if ((write_priors)) && [[ -e "$out/priors" ]] && ((!force)); then
  die "$out/priors exists; --priors $out/priors to reuse its priors, --force to replace it, or --out another"
fi
mkdir -p "$out"
partial=$(mktemp -d "$final.partial.XXXXXX")
results=$partial/results
pri=$out/priors figs=$out/figures
if ((write_priors)); then pri=$partial/priors; fi
if ((train_here)); then figs=$partial/figures; fi
mkdir -p "$results/runs" "$pri"
if ((train_here)); then mkdir -p "$figs"; fi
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

# Priors: the plan's steps that collect, train and plot them (or copy trained ones), in its
# order; their paths name the priors and figures folders {priors} and {figures}.
for step in "${steps[@]}"; do
  IFS=$'\t' read -ra f <<<"$step"
  f=("${f[@]//"{priors}"/$pri}")
  f=("${f[@]//"{figures}"/$figs}")
  case "${f[0]}" in
    stage) stage "${f[1]}" "$bin/${f[2]}" "${f[@]:3}" ;;
    quiet) "$bin/${f[1]}" "${f[@]:2}" >/dev/null ;;
    last-line) "$bin/${f[2]}" "${f[@]:3}" | tail -n 1 >"${f[1]}" ;;
    copy) cp "${f[1]}" "${f[2]}" ;;
    say) echo "${f[1]}" ;;
  esac
done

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
