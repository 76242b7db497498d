#!/usr/bin/env bash
# Soak test (not in CI): runs fleets (method cap, a prior, a learner, 3 actors to start with, under
# the rate limiter) for MINUTES while, every few seconds, either killing a random component
# (prior, learner or an actor; SIGKILL or SIGTERM, at random) and restarting it with
# `fleet.sh restart`, or scaling the fleet to 1 to 4 actors (`fleet.sh scale`). Each fleet runs
# to its end, then the invariants are checked:
#   - the run finished (`fleet.sh wait` exit 0, summary.json written);
#   - episodes.csv has exactly the requested episodes, every (actor, episode) pair once, each
#     actor's episodes in increasing order without a hole (a restarted actor numbers after its
#     predecessor), and no sequence gap (nothing lost with a killed learner or actor);
#   - a component stopped by SIGTERM exits 0;
#   - nothing of the fleet is left in /dev/shm after `fleet.sh down`.
# Then a new fleet starts, until MINUTES have passed. Prints one line per fleet and the totals;
# exits 1 if any check failed.
#
#   scripts/soak.sh NAME MINUTES [EPISODES]     (EPISODES per fleet, default 2000)
#
# Environment: MDNP_BIN, MDNP_RUNS as for fleet.sh; SOAK_SEED seeds the kill schedule.
# Ctrl-C or SIGTERM stops the current fleet and every process of the soak (their shared memory
# removed) and says where the fleets' folders are.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
fleet="$root/scripts/fleet.sh"
runs=${MDNP_RUNS:-$root/runs}
export MDNP_RUNS=$runs

name=${1:-}
minutes=${2:-}
episodes=${3:-2000}
if [[ -z "$name" || ! "$minutes" =~ ^[0-9]+$ || ! "$episodes" =~ ^[0-9]+$ ]]; then
  sed -n '2,20p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
  exit 1
fi
RANDOM=${SOAK_SEED:-$$}

mdnp_binaries
work="$runs/$name-soak"
mkdir -p "$work"
# A small prior for the cap fleet and a short domain, so a fleet lasts tens of seconds.
# (A prior is only served to a fleet of the domain it was trained for.)
printf 'base = "cross"\nmax_steps = 40\n' >"$work/domain.toml"
mdnp_run --err /dev/null "$MDNP_BIN/prior" collect --domain "$work/domain.toml" --out "$work/cross.csv" --pairs 3000 --seed 1
mdnp_run --log /dev/null "$MDNP_BIN/prior" train --data "$work/cross.csv" --domain "$work/domain.toml" \
  --components 2 --epochs 5 --out "$work/prior.bin"

start_actors=3

end=$((SECONDS + 60 * minutes))
round=0 total_kills=0 total_episodes=0 total_gaps=0 total_fallbacks=0 failures=0
current=""
cleanup() {
  if [[ -n "$current" ]]; then "$fleet" down "$current" >/dev/null 2>&1 || true; fi
}
trap cleanup EXIT
on_interrupt() {
  cleanup
  local what="fleet ${current:-none}"
  current=""
  echo "soak.sh: interrupted (SIG$1) after $round fleet(s), $failures failure(s): stopped $what and every process of the soak, their shared memory removed; the fleets' folders are in $runs/$name-*" >&2
}
mdnp_trap_interrupts on_interrupt

# Poll for COMP.exit (bounded): the component's watcher writes it when the process ends.
await_exit() {
  local f="$runs/$1/$2.exit" deadline=$((SECONDS + 30))
  while [[ ! -s "$f" ]]; do
    ((SECONDS < deadline)) || return 1
    sleep 0.05
  done
}

# Every actor's episode indices increase strictly through the file, restarts included (a
# restarted actor numbers its episodes after its predecessor's). Prints the indices missing
# (holes), or fails on a duplicate or out-of-order episode.
check_episodes() {
  awk -F, 'NR > 1 {
      a = $1; e = $2 + 0
      if (a in last) {
        if (e > last[a]) missing += e - last[a] - 1
        else { printf "actor %s: episode %d after %d is a duplicate or out of order\n", a, e, last[a] > "/dev/stderr"; bad = 1 }
      } else missing += e - 1
      last[a] = e
    }
    END { if (bad) exit 1; print missing + 0 }' "$1"
}

while ((SECONDS < end)); do
  round=$((round + 1))
  current="$name-$round"
  actors=$start_actors
  if ! "$fleet" up "$current" --domain "$work/domain.toml" --method cap --prior "$work/prior.bin" \
    --actors "$actors" --episodes "$episodes" --seed "$round" -- --checkpoint-every 1000 >/dev/null; then
    echo "soak: fleet $current did not come up" >&2
    failures=$((failures + 1))
    break
  fi
  dir="$runs/$current"
  kills=0 scales=0
  while [[ ! -f "$dir/summary.json" ]] && ((SECONDS < end + 120)); do
    mdnp_run sleep $((2 + RANDOM % 3))
    [[ -f "$dir/summary.json" ]] && break
    if ((RANDOM % 6 == 0)); then
      # Scale up or down (removed actors get SIGTERM and must exit 0).
      target=$((1 + RANDOM % 4))
      ((target == actors)) && continue
      if ! "$fleet" scale "$current" "$target" >/dev/null 2>&1; then
        [[ -f "$dir/summary.json" ]] && break
        echo "soak: scaling $current from $actors to $target actors failed" >&2
        failures=$((failures + 1))
        break
      fi
      for ((i = target; i < actors; i++)); do
        code=$(cat "$dir/actor-$i.exit" 2>/dev/null || echo none)
        if [[ "$code" != 0 ]]; then
          echo "soak: actor-$i of $current exited $code when scaled down (want 0)" >&2
          failures=$((failures + 1))
        fi
      done
      actors=$target
      scales=$((scales + 1))
      continue
    fi
    comps=(prior learner)
    for ((i = 0; i < actors; i++)); do comps+=("actor-$i"); done
    comp=${comps[RANDOM % ${#comps[@]}]}
    sig=KILL
    ((RANDOM % 2)) && sig=TERM
    "$fleet" kill "$current" "$comp" --signal "$sig" >/dev/null 2>&1 || continue
    if ! await_exit "$current" "$comp"; then
      echo "soak: $comp of $current did not exit after SIG$sig" >&2
      failures=$((failures + 1))
      break
    fi
    kills=$((kills + 1))
    code=$(cat "$dir/$comp.exit")
    if [[ "$sig" == TERM && "$code" != 0 ]]; then
      echo "soak: $comp of $current exited $code after SIGTERM (want 0)" >&2
      failures=$((failures + 1))
    fi
    # Not after the run's end: a component started then would wait for a learner that is gone.
    [[ -f "$dir/summary.json" ]] && break
    if ! "$fleet" restart "$current" "$comp" >/dev/null 2>&1; then
      # The run may have ended meanwhile: a component started after the end waits for a
      # learner that is gone and gives up. Anything else is a failure.
      [[ -f "$dir/summary.json" ]] && break
      echo "soak: restarting $comp of $current failed" >&2
      failures=$((failures + 1))
      break
    fi
  done
  if ! mdnp_run "$fleet" wait "$current" --timeout 300; then
    echo "soak: fleet $current did not finish" >&2
    failures=$((failures + 1))
  fi
  rows=$(($(wc -l <"$dir/episodes.csv") - 1))
  want=$(jq .episodes "$dir/summary.json")
  gaps=$(jq .sequence_gaps "$dir/summary.json")
  fallbacks=$(jq .prior_fallbacks "$dir/summary.json")
  if ! missing=$(check_episodes "$dir/episodes.csv"); then
    failures=$((failures + 1))
    missing=-1
  fi
  pairs=$(tail -n +2 "$dir/episodes.csv" | cut -d, -f1,2 | sort -u | wc -l)
  if ((rows != episodes || want != episodes || pairs != episodes)); then
    echo "soak: $current has $rows episode rows ($pairs distinct (actor, episode) pairs), summary $want, want $episodes" >&2
    failures=$((failures + 1))
  fi
  if ((missing != 0 || gaps != 0)); then
    echo "soak: $current misses $missing episode numbers and reports $gaps sequence gaps (want 0 and 0)" >&2
    failures=$((failures + 1))
  fi
  "$fleet" down "$current" >/dev/null
  current=""
  shm=$(find /dev/shm -maxdepth 1 -name "mdnp_$name-$round.*" | wc -l)
  if ((shm > 0)); then
    echo "soak: $shm /dev/shm files of $name-$round left after down" >&2
    failures=$((failures + 1))
  fi
  echo "fleet $name-$round: kills $kills, scales $scales, episodes $rows, missing $missing, sequence_gaps $gaps, prior_fallbacks $fallbacks"
  total_kills=$((total_kills + kills))
  total_episodes=$((total_episodes + rows))
  total_gaps=$((total_gaps + gaps))
  total_fallbacks=$((total_fallbacks + fallbacks))
done
echo "soak $name: $round fleets, kills survived $total_kills, episodes $total_episodes, sequence_gaps $total_gaps, prior_fallbacks $total_fallbacks, failures $failures"
((failures == 0))
