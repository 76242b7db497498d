#!/usr/bin/env bash
# Throughput and latency of a fleet whose actors are beyond a Zenoh tunnel, against the same
# fleet on one site, all on this machine (loopback). Needs `scripts/fleet.sh install-tunnel`.
#
#   scripts/bench-tunnel.sh [--episodes E] [--train-episodes E] [--window W]
#
# Fleets of 2 ddpg actors on cross: local (one site), local with acknowledged delivery, and
# tunnel (learner in the default site, actors in site b), each with training off
# (--updates-per-step 0: the pipeline's own limit) and at one update per step. Prints one JSON
# line per fleet: the learner's summary figures and every actor's stats file (steps/s, ack
# round trips, policy latencies; all computed by the binaries). ONLY_TUNNEL=1 skips the two
# one-site fleets with training off. Environment as for fleet.sh (MDNP_BIN, MDNP_TUNNEL_POLL_MS).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
episodes=2000
train_episodes=300
window=8
while (($#)); do
  case "$1" in
    --episodes) episodes=$2; shift 2 ;;
    --train-episodes) train_episodes=$2; shift 2 ;;
    --window) window=$2; shift 2 ;;
    -h | --help) mdnp_usage ;;
    *) mdnp_usage "unknown flag '$1'" ;;
  esac
done

mdnp_start bench-tunnel
"$root/scripts/fleet.sh" install-tunnel >/dev/null
export MDNP_RUNS=$work/runs
fleet_sh() { "$root/scripts/fleet.sh" "$@" >/dev/null; }

# bench KIND EPISODES local|acked|tunnel [learner flags...]
bench() {
  local kind=$1 eps=$2 where=$3 name port
  shift 3
  name=bt$$-$kind
  port=$((20000 + RANDOM % 20000))
  local up=(up "$name" --domain cross --method ddpg --episodes "$eps" --seed 1)
  case "$where" in
    local) up+=(--actors 2 --ack-window 0) ;;
    acked) up+=(--actors 2 --ack-window "$window") ;;
    tunnel) up+=(--actors 0 --listen "tcp/127.0.0.1:$port") ;;
  esac
  (($#)) && up+=(-- "$@")
  fleets+=("$name")
  echo "bench-tunnel.sh: fleet.sh ${up[*]}" >&2
  fleet_sh "${up[@]}"
  local actor_dir=$MDNP_RUNS/$name
  if [[ "$where" == tunnel ]]; then
    fleets+=("$name@b")
    fleet_sh join "$name@b" --connect "tcp/127.0.0.1:$port" --domain cross --actors 2 \
      --ack-window "$window"
    actor_dir=$MDNP_RUNS/$name@b
  fi
  fleet_sh wait "$name" --timeout 900
  [[ "$where" == tunnel ]] && fleet_sh wait "$name@b" --timeout 60
  printf '{"fleet": "%s", "ack_window": %s, "summary": %s, "actors": [%s]}\n' "$kind" \
    "$([[ "$where" == local ]] && echo 0 || echo "$window")" \
    "$(tr -d '\n' <"$MDNP_RUNS/$name/summary.json")" \
    "$(cat "$actor_dir"/actor-*.stats.json | tr -d '\n' | sed 's/}{/},{/g')"
  [[ "$where" == tunnel ]] && fleet_sh down "$name@b"
  fleet_sh down "$name"
}

[[ -n "${ONLY_TUNNEL:-}" ]] || bench local-notrain "$episodes" local --updates-per-step 0
[[ -n "${ONLY_TUNNEL:-}" ]] || bench acked-notrain "$episodes" acked --updates-per-step 0
bench tunnel-notrain "$episodes" tunnel --updates-per-step 0
bench local-train "$train_episodes" local
bench tunnel-train "$train_episodes" tunnel
