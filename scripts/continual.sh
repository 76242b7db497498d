#!/usr/bin/env bash
# The continual experiment: a sequence of new random tasks, each learned with the current prior;
# after each solved task its expert pairs join the data, the prior is retrained from the current
# model and swapped into the fleet, which keeps running (its prior serves every task of a seed).
# Compared on the same tasks and seeds with the first prior throughout (frozen) and with DDPG.
#
#   scripts/continual.sh [--tasks 10] [--seeds 5] [--domain pothole|cross] [--episodes 200]
#                        [--base-tasks 10] [--parallel P] [--out DIR] [--force]
#
# Decisions live in the binaries: `learner continual plan` draws the tasks, `learner
# export-expert` applies the expert criterion (goal reached with safety 0), `prior train --init`
# continues the model, `prior serve` checks and swaps it, `learner continual report` aggregates.
# The continual arm runs one --lockstep --keep-prior fleet per seed (a lockstep run equals
# `learner --solo` bit for bit, so the numbers do not depend on the machine's load); frozen and
# ddpg run `learner --solo`. Run seed of task k of seed s: 100 s + k (the same in every arm).
# Base prior: pothole: the planner expert on --base-tasks random tasks (collect seed 1000);
# cross: the scripted expert, 2000 pairs. K = 4 (pothole), 2 (cross).
# Results: DIR (default results/continual): plan.json, tasks/, priors/, ARM/s{s}-t{k}/, report/.
# An existing DIR is replaced only with --force. Ctrl-C or SIGTERM stops every process and
# fleet of the run and removes their shared memory; the partial output stays in DIR.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
tasks=10 seeds=5 domain=pothole episodes=200 base_tasks=10 parallel="" out=results/continual force=0
mdnp_flags force "tasks seeds domain episodes base-tasks parallel out" "$@"
mdnp_counts tasks seeds episodes base_tasks parallel
case "$domain" in
  pothole | cross) ;;
  *) echo "continual.sh: --domain must be pothole or cross" >&2; exit 1 ;;
esac
parallel=${parallel:-$(nproc)}
if [[ -e "$out" ]] && ((!force)); then
  echo "continual.sh: $out exists; --force to replace it or --out another" >&2
  exit 1
fi
mdnp_binaries
# K, the prior's components: the experiment's per-domain choice (learner/src/experiment.rs).
components=$("$bin/learner" experiment plan --domains "$domain" | awk -F'\t' '$1 == "domain" { print $5 }')
rm -rf "$out"
mkdir -p "$out"
out=$(cd "$out" && pwd)
export MDNP_RUNS="$out/fleets"
fleets=()
work=$(mdnp_workdir continual)
trap mdnp_cleanup EXIT
on_interrupt() {
  mdnp_cleanup
  echo "continual.sh: interrupted (SIG$1): stopped every process and fleet of the run, their shared memory removed; partial output in $out" >&2
}
mdnp_trap_interrupts on_interrupt
t0=$SECONDS

echo "[plan] $tasks tasks x $seeds seeds in $domain"
mdnp_run "$bin/learner" continual plan --domain "$domain" --tasks "$tasks" --seeds "$seeds" --out "$out" >/dev/null

echo "[base prior]"
mkdir -p "$out/priors"
if [[ "$domain" == pothole ]]; then
  mdnp_run --out "$out/priors/base.collect.json" --err /dev/null "$bin/prior" collect --domain pothole \
    --source planner --pairs 100000000 --max-tasks "$base_tasks" --seed 1000 --out "$out/priors/base.csv"
else
  mdnp_run "$bin/prior" collect --domain cross --source scripted --pairs 2000 --seed 1000 \
    --out "$out/priors/base.csv" >"$out/priors/base.collect.json"
fi
mdnp_run --log "$out/priors/v1.train.log" "$bin/prior" train --data "$out/priors/base.csv" --domain "$domain" \
  --components "$components" --seed 0 --out "$out/priors/v1.bin"

# solo ARM SEED K: one run of the frozen or ddpg arm.
solo() {
  local arm=$1 s=$2 k=$3 method=cap dir
  dir="$out/$arm/s$s-t$k"
  [[ "$arm" == ddpg ]] && method=ddpg
  mkdir -p "$dir"
  "$bin/learner" --solo --domain "$out/tasks/s$s-t$k.toml" --method "$method" --episodes "$episodes" \
    --seed $((100 * s + k)) --prior "$out/priors/v1.bin" --arm "$arm" --out "$dir" >"$dir/learner.log" 2>&1
}

# continual SEED: the loop of one seed in its own running fleet.
continual() {
  local s=$1 name k dir model version=1 data
  name="ct$$-s$s"
  model="$out/priors/v1.bin"
  data="$out/priors/base.csv"
  mkdir -p "$out/priors/s$s"
  for ((k = 1; k <= tasks; k++)); do
    dir="$out/continual/s$s-t$k"
    mkdir -p "$dir"
    if ((k == 1)); then
      "$root/scripts/fleet.sh" up "$name" --domain "$out/tasks/s$s-t1.toml" --method cap --prior "$model" \
        --episodes "$episodes" --seed $((100 * s + 1)) --lockstep --keep-prior -- --arm continual >/dev/null
    else
      "$root/scripts/fleet.sh" rerun "$name" --domain "$out/tasks/s$s-t$k.toml" --seed $((100 * s + k)) >/dev/null
    fi
    "$root/scripts/fleet.sh" wait "$name"
    cp "$MDNP_RUNS/$name"/{episodes.csv,summary.json,policy.bin} "$dir/"
    "$bin/learner" export-expert --run "$dir" --out "$dir/pairs.csv" --after "$data" \
      2>"$dir/export.log" | tail -n 1 >"$dir/export.json"
    if grep -q '"kept":true' "$dir/export.json" && ((k < tasks)); then
      data="$data,$dir/pairs.csv"
      version=$((version + 1))
      "$bin/prior" train --init "$model" --data "$data" --domain "$domain" --components "$components" \
        --seed "$s" --out "$out/priors/s$s/v$version.bin" >"$out/priors/s$s/v$version.train.log" 2>&1
      model="$out/priors/s$s/v$version.bin"
      "$root/scripts/fleet.sh" swap-prior "$name" "$model" >"$dir/swap.json" 2>"$dir/swap.log"
    fi
  done
  "$root/scripts/fleet.sh" down "$name" >/dev/null 2>&1
  echo "[continual] seed $s done: prior version $version"
}

# At most $parallel jobs at once: the continual seeds first (the longest), then the solo runs.
throttle() {
  while (($(jobs -rp | wc -l) >= parallel)); do wait -n; done
}
echo "[runs] continual in lockstep fleets; frozen and ddpg solo ($parallel at once)"
for ((s = 0; s < seeds; s++)); do
  fleets+=("ct$$-s$s")
  throttle
  (continual "$s" || echo "continual seed $s" >>"$work/failed") &
done
for arm in frozen ddpg; do
  for ((s = 0; s < seeds; s++)); do
    for ((k = 1; k <= tasks; k++)); do
      throttle
      (solo "$arm" "$s" "$k" || echo "$arm s$s-t$k" >>"$work/failed") &
    done
  done
done
wait
if [[ -s "$work/failed" ]]; then
  echo "continual.sh: runs failed (logs under $out): $(tr '\n' ' ' <"$work/failed")" >&2
  exit 1
fi

echo "[report]"
mdnp_run "$bin/learner" continual report --dir "$out" --out "$out/report" >/dev/null
echo "continual.sh: done in $((SECONDS - t0))s; report in $out/report/continual.md"
