#!/usr/bin/env bash
# DDPG-CAP in Stable-Baselines3 beside `learner --solo` (docs/python.md, "Stable-Baselines3"):
# SB3 CapDDPG against EpsUniformDDPG (python/mdn_priors/sb3.py) on pothole's target task with
# the quick protocol's prior, and `learner --solo` on the same seeds and arms, both reported by
# `learner report` with the chapter-6 metrics.
#
#   scripts/sb3_cap.sh [--seeds N] [--episodes E] [--out DIR] [--parallel P] [--venv DIR]
#                      [--pairs N] [--epochs E]
#
# 1. scripts/experiment.sh --quick --solo --domains pothole --seeds N: the quick protocol's
#    pothole prior (planner experts, K=4, seed 1) and its learner --solo runs (DIR/learner/).
# 2. SB3 runs with that prior, one process per (arm, seed), P at once, each single-threaded:
#    DIR/sb3/runs/sb3-pothole-ARM-sS/episodes.csv, then `learner report` into DIR/sb3/.
# 3. `learner report --compare DIR/learner/solo DIR/sb3 --out DIR/compare`: both side by side.
# Defaults: 5 seeds, 200 episodes, DIR=results-sb3, P = nproc. The virtual environment
# (default target/sb3-venv, kept between runs) gets stable-baselines3, torch and gymnasium from
# PyPI and the mdn_priors package built here. --pairs/--epochs shrink the prior for tests.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
seeds=5 episodes=200 out=results-sb3 parallel=$(nproc) venv="" pairs="" epochs=""
mdnp_flags "" "seeds episodes out parallel venv pairs epochs" "$@"
mdnp_counts seeds episodes parallel
mdnp_binaries
bin=$MDNP_BIN
mkdir -p "$out"
out=$(cd "$out" && pwd)
venv=${venv:-$root/target/sb3-venv}

# The virtual environment: SB3's stack once, the package (built from this checkout) each run.
if [[ ! -x "$venv/bin/python" ]]; then
  echo "[venv] $venv: stable-baselines3, torch, gymnasium, maturin (PyPI)"
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q "stable-baselines3==2.9.2" "torch==2.16.0" "gymnasium>=1.0,<2" "numpy>=1.21" "maturin>=1.9,<2"
fi
echo "[venv] building the mdn_priors package (python/)"
rm -rf "$root/target/sb3-wheels"
(cd "$root/python" && "$venv/bin/maturin" build --release -q -i "$venv/bin/python" -o "$root/target/sb3-wheels") >&2
"$venv/bin/pip" install -q --force-reinstall --no-deps "$root"/target/sb3-wheels/mdn_priors-*.whl

# 1. The prior and learner --solo's runs.
exp=("$root/scripts/experiment.sh" --quick --solo --domains pothole --seeds "$seeds" --episodes "$episodes"
  --out "$out/learner" --tag solo --parallel "$parallel")
[[ -n "$pairs" ]] && exp+=(--pairs "$pairs")
[[ -n "$epochs" ]] && exp+=(--epochs "$epochs")
echo "[learner] ${exp[*]}"
"${exp[@]}" >"$out/learner.log" 2>&1 || { echo "sb3_cap.sh: experiment.sh failed (log in $out/learner.log)" >&2; exit 1; }
prior=$out/learner/priors/pothole.bin

# 2. SB3's runs.
rm -rf "$out/sb3"
mkdir -p "$out/sb3/runs"
run_sb3() {
  local arm=$1 seed=$2 run="$out/sb3/runs/sb3-pothole-$1-s$2" s=$SECONDS
  mkdir -p "$run"
  # one thread per run: the runs share the machine's cores
  if OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 "$venv/bin/python" -m mdn_priors.sb3 --method "$arm" --seed "$seed" \
    --episodes "$episodes" --prior "$prior" --out "$run" >"$run/sb3.log" 2>&1; then
    echo "[sb3] $(basename "$run") finished in $((SECONDS - s))s: $(tail -n 1 "$run/sb3.log")"
  else
    echo "[sb3] $(basename "$run") FAILED (log in $run/sb3.log)" >&2
    return 1
  fi
}
failed=0 running=0
for arm in cap ddpg; do
  for ((seed = 1; seed <= seeds; seed++)); do
    run_sb3 "$arm" "$seed" &
    running=$((running + 1))
    if ((running >= parallel)); then
      wait -n || failed=$((failed + 1))
      running=$((running - 1))
    fi
  done
done
while ((running > 0)); do
  wait -n || failed=$((failed + 1))
  running=$((running - 1))
done
((failed == 0)) || { echo "sb3_cap.sh: $failed SB3 run(s) failed" >&2; exit 1; }
"$bin/learner" report --runs "$out/sb3/runs" --out "$out/sb3" --experts "$out/learner/priors" >/dev/null

# 3. Side by side.
"$bin/learner" report --compare "$out/learner/solo" "$out/sb3" --out "$out/compare" >/dev/null
echo "results: $out/learner/solo/summary.md (learner --solo), $out/sb3/summary.md (SB3), $out/compare/compare.md"
