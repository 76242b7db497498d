#!/usr/bin/env bash
# Measures whether solo DDPG (method ddpg, 200 episodes) learns both default target tasks:
# prints goal_frac_last20 and asymptotic return per seed. Usage: scripts/ddpg_learns.sh [SEEDS] [OUT]
# SIGINT/SIGTERM stops the run at once (scripts/lib.sh's mdnp_trap_interrupts); the finished
# seeds' folders stay in OUT. MDNP_BIN: the folder of the binaries (default: built here).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
cd "$root"
seeds=${1:-5}
out=${2:-runs/ddpg_learns}
mdnp_count ddpg_learns.sh SEEDS "$seeds"
on_interrupt() {
  echo "ddpg_learns.sh: interrupted (SIG$1): the run in progress was stopped; finished seeds are in $out" >&2
}
mdnp_trap_interrupts on_interrupt
mdnp_binaries
for domain in cross pothole; do
  for seed in $(seq 1 "$seeds"); do
    mdnp_run --log /dev/null "$bin"/learner --solo --domain "$domain" --method ddpg --episodes 200 \
      --seed "$seed" --out "$out/$domain-ddpg-s$seed"
  done
done
mdnp_run "$bin"/learner report --runs "$out" --out "$out/report" >/dev/null
grep -E "^## |goal_frac_last20|asymptotic" "$out/report/summary.md"
