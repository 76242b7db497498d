#!/usr/bin/env bash
# The main job: the method's chapter-6 experiment, from nothing to figures and statistics.
# For each domain: collect expert data, train the prior (K=2 cross, K=4 pothole), run DDPG and
# DDPG-CAP on the target task over the seeds through scripts/fleet.sh fleets, then aggregate.
#
#   scripts/experiment.sh [--quick] [--seeds N] [--out DIR] [--async [--actors N]]
#                         [--priors DIR] [--parallel P] [--domains "cross pothole"]
#                         [--episodes E] [--pairs N] [--epochs E] [--tag NAME]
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
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
quick=0 seeds="" out=results actors="" parallel="" domains="cross pothole" episodes=200
pairs="" epochs="" tag=exp async=0 priors_from=""
while (($#)); do
  case "$1" in
    --quick) quick=1; shift ;;
    --seeds) seeds=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --actors) actors=$2; shift 2 ;;
    --async) async=1; shift ;;
    --priors) priors_from=$2; shift 2 ;;
    --parallel) parallel=$2; shift 2 ;;
    --domains) domains=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --pairs) pairs=$2; shift 2 ;;
    --epochs) epochs=$2; shift 2 ;;
    --tag) tag=$2; shift 2 ;;
    -h | --help) sed -n '2,18p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "experiment.sh: unknown flag '$1' (see --help)" >&2; exit 1 ;;
  esac
done

if ((async)); then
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
if [[ -z "${MDNP_BIN:-}" ]]; then
  echo "[build] cargo build --release"
  (cd "$root" && cargo build --release --workspace --bins -q)
  export MDNP_BIN="${CARGO_TARGET_DIR:-$root/target}/release"
fi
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

# Priors: collect, train, plot (or take trained ones).
mkdir -p "$out/priors"
for domain in $domains; do
  if [[ -n "$priors_from" ]]; then
    [[ -f "$priors_from/$domain.bin" ]] || { echo "experiment.sh: no $priors_from/$domain.bin: train the priors first (drop --priors)" >&2; exit 1; }
    [[ "$(cd "$priors_from" && pwd)" == "$out/priors" ]] || cp "$priors_from/$domain.bin" "$priors_from/$domain.csv" "$out/priors/"
    echo "[priors] $domain: $priors_from/$domain.bin"
    continue
  fi
  case "$domain" in
    cross) source=scripted k=2 ;;
    pothole) k=4; if ((quick)); then source=planner; else source=ddpg; fi ;;
    *) echo "experiment.sh: unknown domain '$domain'" >&2; exit 1 ;;
  esac
  collect=("$bin/prior" collect --domain "$domain" --source "$source" --out "$out/priors/$domain.csv" --seed 1)
  [[ -n "$pairs" ]] && collect+=(--pairs "$pairs")
  stage "collect-$domain" "${collect[@]}"
  train=("$bin/prior" train --data "$out/priors/$domain.csv" --domain "$domain" --components "$k"
    --out "$out/priors/$domain.bin" --seed 1)
  [[ -n "$epochs" ]] && train+=(--epochs "$epochs")
  stage "train-$domain" "${train[@]}"
  mkdir -p "$out/figures"
  "$bin/prior" plot --what data --data "$out/priors/$domain.csv" --domain "$domain" \
    --out "$out/figures/${domain}_expert_data.png" >/dev/null
  "$bin/prior" plot --what samples --model "$out/priors/$domain.bin" --out "$out/figures/${domain}_prior_samples.png" >/dev/null
  "$bin/prior" plot --what density --model "$out/priors/$domain.bin" --out "$out/figures/${domain}_prior_density.png" >/dev/null
  echo "[plot-$domain] $out/figures/${domain}_*.png"
done

# Runs: every (domain, method, seed) as its own fleet, $parallel at once.
run_one() {
  local domain=$1 method=$2 seed=$3 name="$tag-$1-$2-s$3" s=$SECONDS
  local up=("$root/scripts/fleet.sh" up "$name" --domain "$domain" --method "$method" --actors "$actors"
    --episodes "$episodes" --seed "$seed")
  ((async)) || up+=(--lockstep)
  # DDPG runs get the prior too: their learner measures the paired exploration metric with it.
  up+=(--prior "$out/priors/$domain.bin")
  if "${up[@]}" >/dev/null && "$root/scripts/fleet.sh" wait "$name"; then
    "$root/scripts/fleet.sh" down "$name" >/dev/null
    echo "[run] $name finished in $((SECONDS - s))s: $(grep -o '"asymptotic": [^,]*' "$MDNP_RUNS/$name/summary.json")"
  else
    "$root/scripts/fleet.sh" down "$name" >/dev/null 2>&1 || true
    echo "[run] $name FAILED (logs in $MDNP_RUNS/$name)" >&2
    return 1
  fi
}

runs_start=$SECONDS
jobs_list=()
for domain in $domains; do
  n=$seeds
  if [[ -z "$n" ]]; then
    if ((quick)); then n=3; elif [[ "$domain" == cross ]]; then n=5; else n=2; fi
  fi
  for method in ddpg cap; do
    for ((seed = 1; seed <= n; seed++)); do
      jobs_list+=("$domain $method $seed")
    done
  done
done
echo "[runs] ${#jobs_list[@]} runs ($mode), $parallel at once, $episodes episodes each"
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
((failed == 0)) || { echo "experiment.sh: $failed run(s) failed" >&2; exit 1; }

stage report "$bin/learner" report --runs "$MDNP_RUNS" --out "$results"
for f in "$out"/figures/*.png; do
  [[ -e "$f" ]] && cp "$f" "$results/"
done
echo "[done] total ${SECONDS}s (from start $((SECONDS - t0))s); stages:"
for k in "${!stage_s[@]}"; do
  printf '  %-18s %6ss\n' "$k" "${stage_s[$k]}"
done | sort
echo "results: $results/summary.md"
