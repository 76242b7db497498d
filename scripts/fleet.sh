#!/usr/bin/env bash
# Launch and orchestrate an mdn-priors fleet: one prior (method cap), one learner, N actors.
# Each component's pid, log and exit code live under runs/NAME/; the learner writes
# episodes.csv and summary.json there. Decisions (schedules, budgets, shutdown) live in the
# binaries; this script only starts, signals and waits.
#
#   fleet.sh up NAME --domain D --method cap|ddpg --actors N [--prior prior.bin] [--episodes E]
#                    [--seed S] [--lockstep] [--pin] [--envs M] [--listen|--connect ENDPOINT]
#                    [--ack-window W] [--step-cost C] [--keep-prior] [-- extra learner flags]
#   fleet.sh join NAME@SITE --connect ENDPOINT --domain D --actors N --first-id K
#                    [--prior prior.bin] [--envs M] [--ack-window W] [--listen ENDPOINT]
#                    [--step-cost C]
#   fleet.sh wait NAME[@SITE] [--timeout SECONDS]
#   fleet.sh status NAME[@SITE]
#   fleet.sh kill NAME[@SITE] COMPONENT [--signal KILL|TERM]   (prior, learner, tunnel, actor-3)
#   fleet.sh restart NAME[@SITE] COMPONENT
#   fleet.sh scale NAME[@SITE] N
#   fleet.sh swap-prior NAME[@SITE] new.bin   (the running prior loads, checks and serves it)
#   fleet.sh rerun NAME --domain D [--seed S] [--episodes E]   (--keep-prior fleets: a new run
#                    of learner and actors with the running prior; the last run's files go)
#   fleet.sh down NAME[@SITE]
#   fleet.sh install-tunnel
#
# Several hosts (docs/multihost.md): `up` on the learner's host with --listen tcp/0.0.0.0:7447
# starts a Zenoh tunnel next to the learner; `join NAME@SITE --connect tcp/LEARNER_HOST:7447` on
# each actor host starts that site's prior replica (without --prior a cap learner is refused),
# its actors and its tunnel. SITE: the host's iceoryx2 system (MDNP_SITE; [a-z0-9]{1,8}).
# --step-cost C (none, busy:100us, wait:1ms): what every actor's environment step costs
# (common/core/src/step_cost.rs), also recorded by the learner; for scripts/scaling.sh.
# --pin (with taskset): the learner alone on core 0, the prior and the actors round-robin on
# the other cores (on one core, everything on it).
#
# Environment: MDNP_BIN (folder of the binaries; default: target/release, built here),
# MDNP_RUNS (default: runs/ in the repository), MDNP_TOOLS (where install-tunnel puts the
# tunnel; default: target/tools), MDNP_TUNNEL_POLL_MS (the tunnel's polling period, default
# 100), MDNP_TUNNEL_STALL_S (an actor site restarts its tunnel after this long without acks,
# default 6).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
runs=${MDNP_RUNS:-$root/runs}

die() {
  echo "fleet.sh: $*" >&2
  exit 1
}

tools=${MDNP_TOOLS:-$root/target/tools}
tunnel_bin=$tools/bin/iox2-link-tunnel-zenoh
# The iceoryx2 release the project is built on (Cargo.lock); the tunnel must speak the same.
tunnel_version=0.10.0

install_tunnel() {
  if [[ -x "$tunnel_bin" ]] && "$tunnel_bin" --version 2>/dev/null | grep -q "$tunnel_version"; then
    echo "$tunnel_bin"
    return
  fi
  echo "fleet.sh: building iceoryx2's Zenoh tunnel $tunnel_version into $tools (takes minutes)" >&2
  cargo install --locked --quiet --version "$tunnel_version" \
    iceoryx2-integrations-zenoh-link-tunnel-cli --root "$tools" >&2
  echo "$tunnel_bin"
}

fleet_dir() {
  [[ -n "${1:-}" ]] || mdnp_usage "no fleet NAME"
  echo "$runs/$1"
}

load_conf() {
  local conf="$dir/fleet.conf"
  [[ -f "$conf" ]] || die "no fleet '$name' (missing $conf): start it with 'fleet.sh up $name ...'"
  # shellcheck source=/dev/null
  source "$conf"
  # A restarted or added component rejoins the fleet's instance (written by `up`).
  if [[ -f "$dir/instance" ]]; then
    MDNP_INSTANCE=$(cat "$dir/instance")
    export MDNP_INSTANCE
  fi
}

alive() {
  local pid
  pid=$(cat "$dir/$1.pid" 2>/dev/null) || return 1
  kill -0 "$pid" 2>/dev/null
}

pin_cmd() {
  # The learner gets core 0 to itself; the prior and the actors share the other cores
  # (round-robin over cores 1..n-1). On one core everything shares it.
  local comp=$1 cores core
  if [[ "${pin:-0}" != 1 ]] || ! command -v taskset >/dev/null; then
    return
  fi
  cores=$(nproc)
  if ((cores < 2)); then
    core=0
  else
    case "$comp" in
      learner) core=0 ;;
      prior) core=1 ;;
      actor-*) core=$((1 + ${comp#actor-} % (cores - 1))) ;;
    esac
  fi
  echo "taskset -c $core"
}

# Start one component in the background; its pid, log and exit code go to $dir.
start() {
  local comp=$1 args=()
  case "$comp" in
    prior)
      args=("$bin/prior" serve --model "$prior_model" --fleet "$fleet" --domain "$domain"
        --stats-file "$dir/prior.stats.json")
      [[ "${keep_prior:-0}" == 1 ]] && args+=(--keep-serving)
      ;;
    learner)
      args=("$bin/learner" --fleet "$fleet" --domain "$domain" --method "$method" --episodes "$episodes"
        --seed "$seed" --out "$dir")
      [[ "$lockstep" == 1 ]] && args+=(--lockstep)
      [[ -f "$dir/learner.ckpt" ]] && args+=(--resume)
      [[ -n "${measure_prior:-}" ]] && args+=(--prior "$measure_prior")
      [[ -n "$step_cost" ]] && args+=(--step-cost "$step_cost")
      args+=("${learner_extra[@]}")
      ;;
    actor-*)
      args=("$bin/actor" --fleet "$fleet" --id "${comp#actor-}" --domain "$domain" --envs "$envs")
      [[ -n "$ack_window" ]] && args+=(--ack-window "$ack_window")
      # A joined site without a prior replica refuses a cap learner at once.
      [[ -n "$site" && -z "$prior_model" ]] && args+=(--no-prior)
      [[ -n "$step_cost" ]] && args+=(--step-cost "$step_cost")
      args+=(--stats-file "$dir/$comp.stats.json")
      ;;
    tunnel)
      [[ -x "$tunnel_bin" ]] || die "no tunnel at $tunnel_bin: run 'fleet.sh install-tunnel' first"
      # Writes the tunnel's configs, waits until this site's services exist, then runs the
      # tunnel as its child; on an actor site it restarts the tunnel when acks stall.
      args=("$bin/learner" tunnel-config --fleet "$fleet" --dir "$dir/tunnel" --run "$tunnel_bin")
      local ep
      for ep in "${listen[@]}"; do args+=(--listen "$ep"); done
      for ep in "${connect[@]}"; do args+=(--connect "$ep"); done
      [[ -n "$site" ]] && args+=(--restart-after-s "${MDNP_TUNNEL_STALL_S:-6}")
      args+=(--poll-ms "${MDNP_TUNNEL_POLL_MS:-100}")
      ;;
    *) die "unknown component '$comp' (prior, learner, tunnel, actor-N)" ;;
  esac
  args+=(--ready-file "$dir/$comp.ready")
  # The pid file too: a restart would otherwise see the previous (dead) process's pid before the
  # new one is written, and report the component dead before it could start.
  rm -f "$dir/$comp.ready" "$dir/$comp.exit" "$dir/$comp.pid"
  starting=$comp
  local pin_prefix
  pin_prefix=$(pin_cmd "$comp")
  # shellcheck disable=SC2086 # pin_prefix is empty or "taskset -c N"
  (
    $pin_prefix "${args[@]}" >>"$dir/$comp.log" 2>&1 &
    child=$!
    echo "$child" >"$dir/$comp.pid"
    wait "$child" && code=0 || code=$?
    # Renamed into place: a reader polling for the file never sees it empty.
    echo "$code" >"$dir/$comp.exit.tmp"
    mv "$dir/$comp.exit.tmp" "$dir/$comp.exit"
  ) </dev/null >/dev/null 2>&1 &
  # (The watcher must not hold the caller's stdout/stderr: a caller reading them to EOF would
  # otherwise wait for the whole run.)
  # The pid file appears right after the fork.
  local waited=0
  while [[ ! -s "$dir/$comp.pid" ]] && ((waited < 200)); do
    sleep 0.01
    waited=$((waited + 1))
  done
  starting=""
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
        # The watcher writes the exit code right after the process ends: allow it 5 s.
        local w=0
        while [[ ! -f "$dir/$comp.exit" ]] && ((w < 250)); do
          sleep 0.02
          w=$((w + 1))
        done
        # An actor started after the run ended exits 0 at once (nothing to do): not a failure.
        [[ "$comp" == actor-* && "$(cat "$dir/$comp.exit" 2>/dev/null)" == 0 ]] && continue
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

# Remove a finished fleet's folder (refusing a running one) and create it empty.
fresh_fleet_dir() {
  if [[ -f "$domain" ]]; then
    domain=$(cd "$(dirname "$domain")" && pwd)/$(basename "$domain")
  fi
  if [[ -d "$dir" ]]; then
    local f c
    for f in "$dir"/*.pid; do
      [[ -e "$f" ]] || continue
      c=$(basename "$f" .pid)
      alive "$c" && die "fleet '$name' is running ($c alive): 'fleet.sh down $name' first"
    done
    rm -rf "$dir"
  fi
  mkdir -p "$dir"
}

components() {
  local comps=()
  [[ -n "$prior_model" ]] && comps+=(prior)
  [[ -z "$site" ]] && comps+=(learner)
  local i
  for ((i = first_id; i < first_id + actors; i++)); do
    comps+=("actor-$i")
  done
  ((${#listen[@]} + ${#connect[@]})) && comps+=(tunnel)
  echo "${comps[@]}"
}

# Print `NAME=(values...)` for fleet.conf (`NAME=()` when there are none).
conf_array() {
  local var=$1
  shift
  if (($#)); then
    printf '%s=(%s)\n' "$var" "$(printf '%q ' "$@")"
  else
    printf '%s=()\n' "$var"
  fi
}

write_conf() {
  {
    printf 'domain=%q\nmethod=%q\nactors=%q\nprior_model=%q\nepisodes=%q\n' \
      "$domain" "$method" "$actors" "$prior_model" "$episodes"
    printf 'seed=%q\nlockstep=%q\npin=%q\nenvs=%q\n' "$seed" "$lockstep" "$pin" "$envs"
    printf 'first_id=%q\nack_window=%q\nmeasure_prior=%q\n' "$first_id" "$ack_window" "${measure_prior:-}"
    printf 'step_cost=%q\nkeep_prior=%q\n' "$step_cost" "${keep_prior:-0}"
    conf_array listen "${listen[@]}"
    conf_array connect "${connect[@]}"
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

# Every component ends (SIGTERM, SIGKILL after 10 s) and the fleet's shared memory goes.
down_fleet() {
  local f
  for f in "$dir"/*.pid; do
    [[ -e "$f" ]] || continue
    if alive "$(basename "$f" .pid)"; then kill -s TERM "$(cat "$f")" 2>/dev/null || true; fi
  done
  for f in "$dir"/*.pid; do
    [[ -e "$f" ]] || continue
    stop_component "$(basename "$f" .pid)" TERM
  done
  "$bin/learner" purge --fleet "$fleet"
}

# SIGINT/SIGTERM of `up` or `wait`: the fleet goes down and one line says so (a script that
# started this fleet.sh, MDNP_NESTED, reports its interrupt itself).
starting=""
interrupted() {
  trap '' INT TERM
  if [[ -n "$awaiting" ]]; then kill "$awaiting" 2>/dev/null || true; fi
  # A component being started has its pid file written right after the fork.
  local waited=0
  while [[ -n "$starting" && ! -s "$dir/$starting.pid" ]] && ((waited < 100)); do
    sleep 0.02
    waited=$((waited + 1))
  done
  bin=${bin:-${MDNP_BIN:-${CARGO_TARGET_DIR:-$root/target}/release}}
  down_fleet >/dev/null 2>&1 || true
  if [[ -z "${MDNP_NESTED:-}" ]]; then
    echo "fleet.sh: interrupted (SIG$1): fleet '$name' is down, every component ended and its shared memory removed; its logs and partial output are in $dir" >&2
  fi
  if [[ "$1" == INT ]]; then exit 130; else exit 143; fi
}
# `up` waits for its components in the background, so that an interrupt is handled at once.
awaiting=""
up_ready() {
  await_ready "$@" &
  awaiting=$!
  if ! wait "$awaiting"; then
    down_fleet >/dev/null 2>&1 || true
    die "fleet '$name' did not come up; nothing of it is left running (logs in $dir)"
  fi
  awaiting=""
}
trap_interrupts() {
  trap 'interrupted INT' INT
  trap 'interrupted TERM' TERM
}

cmd=${1:-}
[[ -n "$cmd" ]] || mdnp_usage "no command"
[[ "$cmd" == -h || "$cmd" == --help || "$cmd" == help ]] && mdnp_usage
if [[ "$cmd" == install-tunnel ]]; then
  install_tunnel
  exit 0
fi
name=${2:-}
[[ -n "$name" ]] || mdnp_usage "$cmd needs a fleet NAME"
dir=$(fleet_dir "$name")
shift 2
# NAME@SITE: fleet NAME as seen from site SITE (another host's iceoryx2 system).
fleet=${name%@*}
site=""
if [[ "$name" == *@* ]]; then
  site=${name#*@}
  [[ "$site" =~ ^[a-z0-9]{1,8}$ ]] || die "site '$site' of '$name' must be 1 to 8 characters of [a-z0-9]"
  [[ "$cmd" == up ]] && die "'up' starts a learner: on an actor host use 'fleet.sh join $name ...'"
  export MDNP_SITE=$site
fi
[[ "$cmd" == join && -z "$site" ]] && die "join needs NAME@SITE (the site names this host's iceoryx2 system)"
# The binaries, for the commands that start or purge something (MDNP_BIN, else a release build).
case "$cmd" in
  up | join | restart | scale | rerun | swap-prior | down) mdnp_binaries ;;
esac
# Defaults of fleets whose fleet.conf predates these settings.
first_id=0 ack_window="" listen=() connect=() step_cost="" keep_prior=0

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
        --listen) listen+=("$2"); shift 2 ;;
        --connect) connect+=("$2"); shift 2 ;;
        --ack-window) ack_window=$2; shift 2 ;;
        --step-cost) step_cost=$2; shift 2 ;;
        --keep-prior) keep_prior=1; shift ;;
        --) shift; learner_extra=("$@"); break ;;
        *) mdnp_usage "unknown flag '$1' for up" ;;
      esac
    done
    [[ "$method" == cap || "$method" == ddpg ]] || die "--method must be cap or ddpg"
    # (With a tunnel, every actor may be on other hosts.)
    if ! [[ "$actors" =~ ^[0-9]+$ ]] || ((actors < 1 && ${#listen[@]} + ${#connect[@]} == 0)); then
      die "--actors must be a positive number (0 only with --listen/--connect: all actors on other hosts)"
    fi
    [[ "$method" == ddpg || -n "$prior_model" ]] || die "--method cap needs --prior prior.bin"
    if [[ -n "$prior_model" ]]; then
      [[ -f "$prior_model" ]] || die "no prior model at '$prior_model'"
      prior_model=$(cd "$(dirname "$prior_model")" && pwd)/$(basename "$prior_model")
    fi
    # The learner measures the paired exploration metric with the prior (either method); only
    # method cap runs a prior server for its actors.
    measure_prior=$prior_model
    [[ -z "$ack_window" || "$ack_window" =~ ^[0-9]+$ ]] || die "--ack-window must be a number (0: off; default: the actor's)"
    [[ "$method" == cap ]] || prior_model=""
    # One fleet name, one fleet, machine-wide: the learner decides (one line naming the other
    # fleet's folder and pid, exit 1) before anything here is touched or launched; the claim
    # gives this fleet its instance, which every component gets (common/ipc/src/claim.rs).
    "$bin/learner" claim --fleet "$fleet" --dir "$dir" --check || exit 1
    fresh_fleet_dir
    MDNP_INSTANCE=$("$bin/learner" claim --fleet "$fleet" --dir "$dir" --pid $$) || exit 1
    export MDNP_INSTANCE
    trap_interrupts
    write_conf
    read -r -a comps <<<"$(components)"
    # The prior and the learner first: actors wait for the learner's first policy.
    for comp in "${comps[@]}"; do
      [[ "$comp" == prior || "$comp" == learner ]] && start "$comp"
    done
    pre=()
    [[ "$method" == cap ]] && pre+=(prior)
    # A component that fails to start fails the up (its lines above): the rest is stopped too.
    up_ready "${pre[@]}" learner
    # The tunnel after the learner has created the services it bridges.
    for comp in "${comps[@]}"; do
      [[ "$comp" == actor-* || "$comp" == tunnel ]] && start "$comp"
    done
    up_ready "${comps[@]}"
    echo "fleet '$name' up: ${comps[*]} (logs in $dir)"
    ;;
  join)
    domain=cross actors=1 prior_model="" envs=1 first_id=0 ack_window=8
    method="" episodes=0 seed=0 lockstep=0 pin=0 learner_extra=()
    while (($#)); do
      case "$1" in
        --domain) domain=$2; shift 2 ;;
        --actors) actors=$2; shift 2 ;;
        --first-id) first_id=$2; shift 2 ;;
        --prior) prior_model=$2; shift 2 ;;
        --envs) envs=$2; shift 2 ;;
        --ack-window) ack_window=$2; shift 2 ;;
        --step-cost) step_cost=$2; shift 2 ;;
        --listen) listen+=("$2"); shift 2 ;;
        --connect) connect+=("$2"); shift 2 ;;
        *) mdnp_usage "unknown flag '$1' for join" ;;
      esac
    done
    if ! [[ "$actors" =~ ^[0-9]+$ ]] || ((actors < 1)); then die "--actors must be a positive number"; fi
    [[ "$first_id" =~ ^[0-9]+$ ]] || die "--first-id must be a number (actor ids must be unique across all hosts)"
    if ! [[ "$ack_window" =~ ^[0-9]+$ ]] || ((ack_window < 1)); then die "--ack-window must be a positive number"; fi
    ((${#listen[@]} + ${#connect[@]})) || die "join needs --connect ENDPOINT (the learner host's tunnel, e.g. tcp/learner-host:7447)"
    if [[ -n "$prior_model" ]]; then
      [[ -f "$prior_model" ]] || die "no prior model at '$prior_model'"
      prior_model=$(cd "$(dirname "$prior_model")" && pwd)/$(basename "$prior_model")
    fi
    fresh_fleet_dir
    write_conf
    read -r -a comps <<<"$(components)"
    # This site's prior replica, its actors (they create the bridged services here and wait for
    # the learner's first policy), then the tunnel that brings that policy.
    if [[ -n "$prior_model" ]]; then
      start prior
      await_ready prior
    fi
    for comp in "${comps[@]}"; do
      [[ "$comp" == actor-* ]] && start "$comp"
    done
    start tunnel
    # An actor that refuses the learner (e.g. a cap learner and no --prior here) fails the
    # join: stop what it started.
    if ! (await_ready "${comps[@]}"); then
      for comp in "${comps[@]}"; do stop_component "$comp" TERM; done
      die "joining '$name' failed (see the lines above); nothing of it is left running"
    fi
    echo "fleet '$name' joined: ${comps[*]} (logs in $dir)"
    ;;
  wait)
    load_conf
    trap_interrupts
    timeout=0
    [[ "${1:-}" == --timeout ]] && timeout=$2
    start_s=$SECONDS
    if [[ -n "$site" ]]; then
      # A joined site has no learner: wait for its actors, which exit when the run ends.
      code=0
      for ((i = first_id; i < first_id + actors; i++)); do
        while [[ ! -f "$dir/actor-$i.exit" ]]; do
          if ((timeout > 0 && SECONDS - start_s >= timeout)); then
            die "actors of '$name' still running after ${timeout}s"
          fi
          sleep 0.1
        done
        c=$(cat "$dir/actor-$i.exit")
        if [[ "$c" != 0 ]]; then
          echo "fleet.sh: actor-$i of '$name' exited with $c; its log ends:" >&2
          tail -n 5 "$dir/actor-$i.log" >&2 || true
          code=$c
        fi
      done
      exit "$code"
    fi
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
      prior) [[ -n "$prior_model" ]] || die "fleet '$name' has no prior" ;;
      learner) [[ -z "$site" ]] || die "'$name' is a joined site: its learner runs on the learner's host" ;;
      tunnel) ((${#listen[@]} + ${#connect[@]})) || die "fleet '$name' has no tunnel (start it with --listen or --connect)" ;;
      actor-*) ;;
      *) die "unknown component '$comp' (prior, learner, tunnel, actor-N)" ;;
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
      for ((i = first_id + actors; i < first_id + target; i++)); do
        start "actor-$i"
        new+=("actor-$i")
      done
      await_ready "${new[@]}"
    else
      for ((i = first_id + target; i < first_id + actors; i++)); do
        stop_component "actor-$i" TERM
      done
    fi
    actors=$target
    write_conf
    echo "fleet '$name' has $actors actors"
    ;;
  rerun)
    load_conf
    [[ -z "$site" ]] || die "rerun starts a learner: run it on the learner's host"
    [[ "${keep_prior:-0}" == 1 ]] || die "fleet '$name' was not started with --keep-prior (its prior ends with each run)"
    while (($#)); do
      case "$1" in
        --domain) domain=$2; shift 2 ;;
        --seed) seed=$2; shift 2 ;;
        --episodes) episodes=$2; shift 2 ;;
        *) die "unknown flag '$1' for rerun (see fleet.sh --help)" ;;
      esac
    done
    [[ -f "$domain" ]] && domain=$(cd "$(dirname "$domain")" && pwd)/$(basename "$domain")
    alive learner && die "the learner of '$name' is still running: 'fleet.sh wait $name' first"
    alive prior || die "the prior of '$name' is not running: 'fleet.sh restart $name prior' first"
    for ((i = first_id; i < first_id + actors; i++)); do
      alive "actor-$i" && die "actor-$i of '$name' is still running: 'fleet.sh wait $name' first"
    done
    # The last run's results go (a checkpoint would make the new learner resume it).
    rm -f "$dir/episodes.csv" "$dir/summary.json" "$dir/policy.bin" "$dir/learner.ckpt"
    write_conf
    start learner
    await_ready learner
    new=()
    for ((i = first_id; i < first_id + actors; i++)); do
      start "actor-$i"
      new+=("actor-$i")
    done
    await_ready "${new[@]}"
    echo "fleet '$name': a new run on $domain (seed $seed, $episodes episodes)"
    ;;
  swap-prior)
    load_conf
    model=${1:-}
    [[ -n "$model" ]] || die "swap-prior needs the new model's path"
    [[ -n "$prior_model" ]] || die "fleet '$name' has no prior (method $method)"
    [[ -f "$model" ]] || die "no prior model at '$model'"
    alive prior || die "the prior of '$name' is not running: 'fleet.sh restart $name prior' first"
    model=$(cd "$(dirname "$model")" && pwd)/$(basename "$model")
    # The prior decides (it loads and checks the file; a refusal is one line, exit 1); a
    # restarted prior serves the swapped-in model.
    "$bin/prior" swap --fleet "$fleet" --model "$model"
    prior_model=$model
    write_conf
    ;;
  down)
    [[ -d "$dir" ]] || die "no fleet '$name' under $runs"
    down_fleet
    ;;
  *)
    mdnp_usage "unknown command '$cmd'"
    ;;
esac
