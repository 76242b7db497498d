#!/usr/bin/env bash
# What more actors buy: env steps/s and learner updates/s of cap fleets on cross for 1, 2, 4
# and 8 actors (1 and 16 environment copies each) at step costs none, busy/wait 100us and 1ms
# (common/core/src/step_cost.rs), with training on (1 update per step, rate limiter; the learner
# pinned to a core of its own, `fleet.sh --pin`) and off; beside
# `learner bench` and `prior bench` run here, which the model of docs/scaling.md takes.
#
#   scripts/scaling.sh [--quick] [--seconds S] [--out DIR]
#
# --quick: only the cells docs/scaling.md's criteria need (about 2 minutes). --seconds: how long
# each cell should run (default 6). --out: where scaling.json, scaling.md and scaling.png go,
# with every cell's files in cells/ (`learner scaling report --runs DIR/cells` redoes the
# report); default runs/scaling in the repository. The last stdout line is the JSON
# `{"cells": [{"actors", "envs", "kind", "cost_us", "training", "steps_per_s", "updates_per_s",
# ...}], "checks": [...]}`. `learner scaling plan` chooses the cells and their budgets and
# `learner scaling report` computes every figure; this script only runs the fleets and records
# each one's CPU (/proc/PID/schedstat) and the load (uptime) when it starts.
# Environment: MDNP_BIN (folder of the binaries; default: CARGO_TARGET_DIR or target/, built
# here). Ctrl-C or SIGTERM stops every fleet and process of the run (their shared memory
# removed); the cells measured so far stay in DIR/cells.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
quick=0 seconds=6 out=""
while (($#)); do
  case "$1" in
    --quick) quick=1; shift ;;
    --seconds) seconds=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    -h | --help) mdnp_usage ;;
    *) mdnp_usage "unknown flag '$1'" ;;
  esac
done

mdnp_count scaling.sh --seconds "$seconds"
mdnp_start scaling
export MDNP_RUNS=$work/runs
[[ -n "$out" ]] || out=$root/runs/scaling
on_interrupt() {
  mdnp_cleanup
  echo "scaling.sh: interrupted (SIG$1): stopped every fleet and process of the run, their shared memory removed; the cells measured so far are in $out/cells" >&2
}
mdnp_trap_interrupts on_interrupt
mkdir -p "$out" "$MDNP_RUNS"

machine=$work/machine.tsv
{
  printf 'date\t%s\n' "$(date -u '+%Y-%m-%d %H:%M UTC')"
  printf 'commit\t%s\n' "$(git -C "$root" rev-parse --short HEAD 2>/dev/null || echo unknown)"
  printf 'nproc\t%s\n' "$(nproc)"
  printf 'cpu\t%s\n' "$(cpu_identity)"
  printf 'command\tscripts/scaling.sh%s --seconds %s\n' "$( ((quick)) && echo ' --quick')" "$seconds"
  printf 'load before (uptime)\t%s\n' "$(uptime)"
} >"$machine"

# The benchmarks the model takes, measured here on the same machine.
if ((quick)); then lb=(--updates 2000 --replay 200000) pb=(--samples 2000 --roundtrips 1000 --batches 200); else lb=() pb=(); fi
# `learner bench` runs right before the first training cell, whose flat part it is compared
# with: on a shared machine, the nearer in time, the more alike the load.
learner_bench() {
  [[ -s "$work/learner-bench.json" ]] && return
  printf 'load before learner bench (uptime)\t%s\n' "$(uptime)" >>"$machine"
  echo "scaling.sh: learner bench ${lb[*]}" >&2
  mdnp_run "$bin/learner" bench "${lb[@]}" >"$work/learner-bench.out"
  tail -n 1 "$work/learner-bench.out" >"$work/learner-bench.json"
}
# A small cross prior with the default architecture (timings depend on its shape only).
mdnp_run "$bin/prior" collect --domain cross --pairs 4000 --out "$work/cross.csv" >/dev/null
mdnp_run "$bin/prior" train --data "$work/cross.csv" --domain cross --components 2 --epochs 2 \
  --out "$work/cross.bin" >/dev/null
echo "scaling.sh: prior bench ${pb[*]}" >&2
mdnp_run "$bin/prior" bench --model "$work/cross.bin" "${pb[@]}" >"$work/prior-bench.out"
tail -n 1 "$work/prior-bench.out" >"$work/prior-bench.json"

# On-CPU nanoseconds (the first field of /proc/PID/schedstat) of a component, as last read.
cpu_ns() {
  local pid=$1 ns _
  { read -r ns _ <"/proc/$pid/schedstat"; } 2>/dev/null && echo "$ns"
}

plan_args=(--seconds "$seconds")
((quick)) && plan_args+=(--quick)
plan=()
mapfile -t plan < <("$bin/learner" scaling plan "${plan_args[@]}")
cells=$out/cells
rm -rf "$cells"
mkdir -p "$cells"
for line in "${plan[@]}"; do
  IFS=$'\t' read -r name actors envs cost training episodes <<<"$line"
  ((training)) && learner_bench
  fleet=sc$$-$name
  fleets+=("$fleet")
  up=("$root/scripts/fleet.sh" up "$fleet" --domain cross --method cap --prior "$work/cross.bin"
    --actors "$actors" --envs "$envs" --episodes "$episodes" --seed 1)
  [[ "$cost" != none ]] && up+=(--step-cost "$cost")
  # Training: the learner gets a core to itself (fleet.sh --pin), as `learner bench` has, and
  # the prior and actors share the rest (the model of docs/scaling.md counts them so).
  if ((training)); then up+=(--pin); else up+=(-- --updates-per-step 0); fi
  load=$(uptime)
  echo "scaling.sh: $name: ${up[*]:2} (load:${load##*load average:})" >&2
  "${up[@]}" >/dev/null
  dir=$MDNP_RUNS/$fleet
  pids=()
  for comp in learner prior $(seq -f 'actor-%g' 0 $((actors - 1))); do
    pids+=("$(cat "$dir/$comp.pid")")
  done
  # Poll every component's CPU until the learner exits (the last reading stands).
  declare -A last=()
  while [[ -e "/proc/${pids[0]}" ]]; do
    for pid in "${pids[@]}"; do
      ns=$(cpu_ns "$pid") && last[$pid]=$ns
    done
    sleep 0.1
  done
  mdnp_run "$root/scripts/fleet.sh" wait "$fleet" --timeout 600
  "$root/scripts/fleet.sh" down "$fleet" >/dev/null 2>&1 || true
  actors_ns=0
  for pid in "${pids[@]:2}"; do actors_ns=$((actors_ns + ${last[$pid]:-0})); done
  mkdir -p "$cells/$name"
  printf '%s\n' "$line" >"$cells/$name/cell.tsv"
  printf '%s\t%s\t%s\t%s\n' "${last[${pids[0]}]:-0}" "${last[${pids[1]}]:-0}" "$actors_ns" "$load" \
    >"$cells/$name/measure.tsv"
  # summary.json's time is when the learner finished: the end of the cell's window.
  cp -p "$dir/summary.json" "$dir"/actor-*.stats.json "$cells/$name/"
  stat -c %.9Y "$dir/summary.json" >"$cells/$name/learner_end.txt"
  unset last
done
learner_bench
printf 'load after (uptime)\t%s\n' "$(uptime)" >>"$machine"

cp "$work/learner-bench.json" "$work/prior-bench.json" "$machine" "$cells/"
mdnp_run "$bin/learner" scaling report --runs "$cells" --learner-bench "$cells/learner-bench.json" \
  --prior-bench "$cells/prior-bench.json" --machine "$cells/machine.tsv" --out "$out"
