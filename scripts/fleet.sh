#!/usr/bin/env bash
# Launch and orchestrate an mdn-priors fleet: one prior (method cap), one learner, N actors.
# Each component's pid, log and exit code live under runs/NAME/; the learner writes
# episodes.csv and summary.json there. Decisions (schedules, budgets, shutdown) live in the
# binaries; this script only starts, signals and waits.
#
#   fleet.sh up NAME --domain D --method cap|ddpg --actors N [--prior prior.bin] [--episodes E]
#                    [--seed S] [--lockstep] [--pin] [--envs M] [-- extra learner flags]
#   fleet.sh wait NAME [--timeout SECONDS]
#   fleet.sh status NAME
#   fleet.sh kill NAME COMPONENT [--signal KILL|TERM]     (prior, learner, actor-3, ...)
#   fleet.sh restart NAME COMPONENT
#   fleet.sh scale NAME N
#   fleet.sh down NAME
#
# Environment: MDNP_BIN (folder of the binaries; default: target/release, built if missing),
# MDNP_RUNS (default: runs/ in the repository).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
runs=${MDNP_RUNS:-$root/runs}

die() {
  echo "fleet.sh: $*" >&2
  exit 1
}

usage() {
  sed -n '2,17p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
  exit "${1:-1}"
}

bin_dir() {
  if [[ -n "${MDNP_BIN:-}" ]]; then
    echo "$MDNP_BIN"
    return
  fi
  local dir="${CARGO_TARGET_DIR:-$root/target}/release"
  if [[ ! -x "$dir/learner" || ! -x "$dir/actor" || ! -x "$dir/prior" ]]; then
    (cd "$root" && cargo build --release --workspace --bins -q) >&2
  fi
  echo "$dir"
}

fleet_dir() {
  [[ -n "${1:-}" ]] || usage
  echo "$runs/$1"
}

load_conf() {
  local conf="$dir/fleet.conf"
  [[ -f "$conf" ]] || die "no fleet '$name' (missing $conf): start it with 'fleet.sh up $name ...'"
  # shellcheck source=/dev/null
  source "$conf"
}

alive() {
  local pid
  pid=$(cat "$dir/$1.pid" 2>/dev/null) || return 1
  kill -0 "$pid" 2>/dev/null
}

pin_cmd() {
  # Spread components over cores: the learner on core 0, everything else round-robin.
  local comp=$1 cores core
  if [[ "${pin:-0}" != 1 ]] || ! command -v taskset >/dev/null; then
    return
  fi
  cores=$(nproc)
  case "$comp" in
    learner) core=0 ;;
    prior) core=$((1 % cores)) ;;
    actor-*) core=$(((${comp#actor-} + 1) % cores)) ;;
  esac
  echo "taskset -c $core"
}

# Start one component in the background; its pid, log and exit code go to $dir.
start() {
  local comp=$1 bin args=()
  bin=$(bin_dir)
  case "$comp" in
    prior)
      args=("$bin/prior" serve --model "$prior_model" --fleet "$name")
      ;;
    learner)
      args=("$bin/learner" --fleet "$name" --domain "$domain" --method "$method" --episodes "$episodes"
        --seed "$seed" --out "$dir")
      [[ "$lockstep" == 1 ]] && args+=(--lockstep)
      [[ -f "$dir/learner.ckpt" ]] && args+=(--resume)
      args+=("${learner_extra[@]}")
      ;;
    actor-*)
      args=("$bin/actor" --fleet "$name" --id "${comp#actor-}" --domain "$domain" --envs "$envs")
      ;;
    *) die "unknown component '$comp' (prior, learner, actor-N)" ;;
  esac
  args+=(--ready-file "$dir/$comp.ready")
  # The pid file too: a restart would otherwise see the previous (dead) process's pid before the
  # new one is written, and report the component dead before it could start.
  rm -f "$dir/$comp.ready" "$dir/$comp.exit" "$dir/$comp.pid"
  local pin_prefix
  pin_prefix=$(pin_cmd "$comp")
  # shellcheck disable=SC2086 # pin_prefix is empty or "taskset -c N"
  (
    $pin_prefix "${args[@]}" >>"$dir/$comp.log" 2>&1 &
    child=$!
    echo "$child" >"$dir/$comp.pid"
    wait "$child" && code=0 || code=$?
    echo "$code" >"$dir/$comp.exit"
  ) </dev/null >/dev/null 2>&1 &
  # (The watcher must not hold the caller's stdout/stderr: a caller reading them to EOF would
  # otherwise wait for the whole run.)
  # The pid file appears right after the fork.
  local waited=0
  while [[ ! -s "$dir/$comp.pid" ]] && ((waited < 200)); do
    sleep 0.01
    waited=$((waited + 1))
  done
}

# Block until every named component has written its ready file; fail if one dies first.
await_ready() {
  local deadline=$((SECONDS + ${MDNP_READY_TIMEOUT:-120})) comp pending
  while :; do
    pending=0
    for comp in "$@"; do
      [[ -f "$dir/$comp.ready" ]] && continue
      # (No pid file yet: the watcher has not forked it yet on a loaded machine; keep waiting.)
      if [[ -f "$dir/$comp.exit" ]] || { [[ -s "$dir/$comp.pid" ]] && ! alive "$comp"; }; then
        # A short run may write its ready file and finish between the two checks.
        [[ -f "$dir/$comp.ready" ]] && continue
        echo "fleet.sh: $comp of fleet '$name' exited before it was ready; its log ends:" >&2
        tail -n 5 "$dir/$comp.log" >&2 || true
        exit 1
      fi
      pending=1
    done
    ((pending == 0)) && return
    ((SECONDS < deadline)) || die "components of '$name' not ready after ${MDNP_READY_TIMEOUT:-120}s: $*"
    sleep 0.05
  done
}

components() {
  local comps=()
  [[ "$method" == cap ]] && comps+=(prior)
  comps+=(learner)
  local i
  for ((i = 0; i < actors; i++)); do
    comps+=("actor-$i")
  done
  echo "${comps[@]}"
}

write_conf() {
  {
    printf 'domain=%q\nmethod=%q\nactors=%q\nprior_model=%q\nepisodes=%q\n' \
      "$domain" "$method" "$actors" "$prior_model" "$episodes"
    printf 'seed=%q\nlockstep=%q\npin=%q\nenvs=%q\n' "$seed" "$lockstep" "$pin" "$envs"
    if ((${#learner_extra[@]})); then
      printf 'learner_extra=(%s)\n' "$(printf '%q ' "${learner_extra[@]}")"
    else
      echo 'learner_extra=()'
    fi
  } >"$dir/fleet.conf"
}

stop_component() {
  local comp=$1 sig=${2:-TERM} pid waited=0
  alive "$comp" || return 0
  pid=$(cat "$dir/$comp.pid")
  kill -s "$sig" "$pid" 2>/dev/null || true
  while kill -0 "$pid" 2>/dev/null && ((waited < 200)); do
    sleep 0.05
    waited=$((waited + 1))
  done
  if kill -0 "$pid" 2>/dev/null; then
    kill -s KILL "$pid" 2>/dev/null || true
  fi
}

cmd=${1:-}
[[ -n "$cmd" ]] || usage
[[ "$cmd" == -h || "$cmd" == --help || "$cmd" == help ]] && usage 0
name=${2:-}
[[ -n "$name" ]] || usage
dir=$(fleet_dir "$name")
shift 2

case "$cmd" in
  up)
    domain=cross method="" actors=1 prior_model="" episodes=200 seed=0 lockstep=0 pin=0 envs=1
    learner_extra=()
    while (($#)); do
      case "$1" in
        --domain) domain=$2; shift 2 ;;
        --method) method=$2; shift 2 ;;
        --actors) actors=$2; shift 2 ;;
        --prior) prior_model=$2; shift 2 ;;
        --episodes) episodes=$2; shift 2 ;;
        --seed) seed=$2; shift 2 ;;
        --envs) envs=$2; shift 2 ;;
        --lockstep) lockstep=1; shift ;;
        --pin) pin=1; shift ;;
        --) shift; learner_extra=("$@"); break ;;
        *) die "unknown flag '$1' for up (see fleet.sh --help)" ;;
      esac
    done
    [[ "$method" == cap || "$method" == ddpg ]] || die "--method must be cap or ddpg"
    if ! [[ "$actors" =~ ^[0-9]+$ ]] || ((actors < 1)); then die "--actors must be a positive number"; fi
    if [[ "$method" == cap ]]; then
      [[ -n "$prior_model" ]] || die "--method cap needs --prior prior.bin"
      [[ -f "$prior_model" ]] || die "no prior model at '$prior_model'"
      prior_model=$(cd "$(dirname "$prior_model")" && pwd)/$(basename "$prior_model")
    fi
    if [[ -f "$domain" ]]; then
      domain=$(cd "$(dirname "$domain")" && pwd)/$(basename "$domain")
    fi
    if [[ -d "$dir" ]]; then
      for f in "$dir"/*.pid; do
        [[ -e "$f" ]] || continue
        c=$(basename "$f" .pid)
        alive "$c" && die "fleet '$name' is running ($c alive): 'fleet.sh down $name' first"
      done
      rm -rf "$dir"
    fi
    mkdir -p "$dir"
    write_conf
    read -r -a comps <<<"$(components)"
    # The prior and the learner first: actors wait for the learner's first policy.
    for comp in "${comps[@]}"; do
      [[ "$comp" == prior || "$comp" == learner ]] && start "$comp"
    done
    pre=()
    [[ "$method" == cap ]] && pre+=(prior)
    await_ready "${pre[@]}" learner
    for comp in "${comps[@]}"; do
      [[ "$comp" == actor-* ]] && start "$comp"
    done
    await_ready "${comps[@]}"
    echo "fleet '$name' up: ${comps[*]} (logs in $dir)"
    ;;
  wait)
    load_conf
    timeout=0
    [[ "${1:-}" == --timeout ]] && timeout=$2
    start_s=$SECONDS
    gone_s=$SECONDS
    while [[ ! -f "$dir/learner.exit" ]]; do
      # The watcher writes the exit code right after the learner ends; allow it a moment.
      if alive learner; then
        gone_s=$SECONDS
      elif ((SECONDS - gone_s > 10)); then
        die "the learner of '$name' is gone without an exit code"
      fi
      if ((timeout > 0 && SECONDS - start_s >= timeout)); then
        die "fleet '$name' still running after ${timeout}s"
      fi
      sleep 0.1
    done
    code=$(cat "$dir/learner.exit")
    if [[ "$code" == 0 && ! -f "$dir/summary.json" ]]; then
      # A SIGTERM/SIGINT stops the learner cleanly (exit 0) after it saved a checkpoint.
      die "the learner of '$name' was stopped before the run finished (checkpoint $dir/learner.ckpt): 'fleet.sh restart $name learner' continues it"
    fi
    if [[ "$code" != 0 ]]; then
      echo "fleet.sh: the learner of '$name' exited with $code; its log ends:" >&2
      tail -n 5 "$dir/learner.log" >&2 || true
    fi
    exit "$code"
    ;;
  status)
    load_conf
    for f in "$dir"/*.pid; do
      [[ -e "$f" ]] || continue
      comp=$(basename "$f" .pid)
      pid=$(cat "$f")
      state=dead
      alive "$comp" && state=alive
      if [[ "$comp" == learner && -f "$dir/episodes.csv" ]]; then
        progress="episodes $(($(wc -l <"$dir/episodes.csv") - 1))"
      else
        progress=$(tail -n 1 "$dir/$comp.log" 2>/dev/null | cut -c1-100)
      fi
      [[ "$state" == dead && -f "$dir/$comp.exit" ]] && state="dead(exit $(cat "$dir/$comp.exit"))"
      printf '%-10s %-8s %-14s %s\n' "$comp" "$pid" "$state" "$progress"
    done
    ;;
  kill)
    load_conf
    comp=${1:-}
    [[ -n "$comp" ]] || die "kill needs a component (prior, learner, actor-N)"
    sig=TERM
    [[ "${2:-}" == --signal ]] && sig=${3:-TERM}
    [[ "$sig" == KILL || "$sig" == TERM || "$sig" == INT ]] || die "--signal must be KILL, TERM or INT"
    [[ -f "$dir/$comp.pid" ]] || die "fleet '$name' has no component '$comp'"
    alive "$comp" || die "$comp of '$name' is not running"
    kill -s "$sig" "$(cat "$dir/$comp.pid")"
    ;;
  restart)
    load_conf
    comp=${1:-}
    [[ -n "$comp" ]] || die "restart needs a component (prior, learner, actor-N)"
    case "$comp" in
      prior) [[ "$method" == cap ]] || die "fleet '$name' (method $method) has no prior" ;;
      learner | actor-*) ;;
      *) die "unknown component '$comp' (prior, learner, actor-N)" ;;
    esac
    stop_component "$comp" TERM
    start "$comp"
    await_ready "$comp"
    echo "$comp of '$name' restarted"
    ;;
  scale)
    load_conf
    target=${1:-}
    if ! [[ "$target" =~ ^[0-9]+$ ]] || ((target < 1)); then die "scale needs a positive actor count"; fi
    if ((target > actors)); then
      new=()
      for ((i = actors; i < target; i++)); do
        start "actor-$i"
        new+=("actor-$i")
      done
      await_ready "${new[@]}"
    else
      for ((i = target; i < actors; i++)); do
        stop_component "actor-$i" TERM
      done
    fi
    actors=$target
    write_conf
    echo "fleet '$name' has $actors actors"
    ;;
  down)
    [[ -d "$dir" ]] || die "no fleet '$name' under $runs"
    for f in "$dir"/*.pid; do
      [[ -e "$f" ]] || continue
      comp=$(basename "$f" .pid)
      if alive "$comp"; then kill -s TERM "$(cat "$f")" 2>/dev/null || true; fi
    done
    for f in "$dir"/*.pid; do
      [[ -e "$f" ]] || continue
      stop_component "$(basename "$f" .pid)" TERM
    done
    "$(bin_dir)/learner" purge --fleet "$name"
    ;;
  *)
    usage
    ;;
esac
