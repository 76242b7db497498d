#!/usr/bin/env bash
# Measures whether solo DDPG (method ddpg, 200 episodes) learns both default target tasks:
# prints goal_frac_last20 and asymptotic return per seed. Usage: scripts/ddpg_learns.sh [SEEDS] [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
seeds=${1:-5}
out=${2:-runs/ddpg_learns}
cargo build --release -q -p learner
bin=${CARGO_TARGET_DIR:-target}/release
for domain in cross pothole; do
  for seed in $(seq 1 "$seeds"); do
    "$bin"/learner --solo --domain "$domain" --method ddpg --episodes 200 --seed "$seed" \
      --out "$out/$domain-ddpg-s$seed" 2>/dev/null >/dev/null
  done
done
"$bin"/learner report --runs "$out" --out "$out/report" >/dev/null
grep -E "^## |goal_frac_last20|asymptotic" "$out/report/summary.md"
