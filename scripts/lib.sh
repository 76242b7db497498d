# shellcheck shell=bash
# What the scripts share (sourced, not run): `source "$root/scripts/lib.sh"` after setting root.
# shellcheck disable=SC2154,SC2034  # root comes from the sourcing script, which uses bin

# The binaries: $MDNP_BIN when set, else the workspace's release build (built now, into
# CARGO_TARGET_DIR or target/). Exports MDNP_BIN and sets bin to it.
mdnp_binaries() {
  if [[ -z "${MDNP_BIN:-}" ]]; then
    # Cargo's own progress (a fresh clone's first build takes minutes).
    echo "[build] cargo build --release --workspace --bins" >&2
    (cd "$root" && cargo build --release --workspace --bins) >&2
    MDNP_BIN="${CARGO_TARGET_DIR:-$root/target}/release"
  fi
  export MDNP_BIN
  bin=$MDNP_BIN
}

# The script's usage text, its header comment (line 2 to the first line that is not a comment).
# `mdnp_usage` (for --help) prints it and exits 0; `mdnp_usage "unknown flag '$1'"` (for bad
# input) prints that message as one line on stderr and exits 1.
mdnp_usage() {
  # (the script run, at the bottom of the call stack: mdnp_flags calls this too)
  local script=${BASH_SOURCE[${#BASH_SOURCE[@]} - 1]}
  local text
  if (($#)); then
    printf '%s: %s (--help lists the commands and flags)\n' "$(basename "$script")" "$1" >&2
    exit 1
  fi
  text=$(awk 'NR > 1 { if (!/^#/) exit; sub(/^# ?/, ""); print }' "$script")
  printf '%s\n' "$text"
  exit 0
}

# The command line of a script: `mdnp_flags "BOOL..." "VALUE..." "$@"` with the flags' names
# without their dashes; `--some-flag` sets the variable some_flag (to 1, or to its value).
# --help prints the usage; a value flag without a value, or an unknown flag, is one line and exit 1.
mdnp_flags() {
  local bools=" $1 " values=" $2 " name
  shift 2
  while (($#)); do
    name=${1#--}
    if [[ "$1" == -h || "$1" == --help ]]; then
      mdnp_usage
    elif [[ "$1" == --* && "$bools" == *" $name "* ]]; then
      printf -v "${name//-/_}" 1
      shift
    elif [[ "$1" == --* && "$values" == *" $name "* ]]; then
      if (($# < 2)) || [[ "$2" == --* ]]; then
        echo "$(basename "${BASH_SOURCE[${#BASH_SOURCE[@]} - 1]}"): $1 needs a value (see --help)" >&2
        exit 1
      fi
      printf -v "${name//-/_}" '%s' "$2"
      shift 2
    else
      mdnp_usage "unknown flag '$1'"
    fi
  done
}

# Each named variable that is set must be a whole number of at least 1 (mdnp_count, its flag
# named from the variable): `mdnp_counts seeds base_tasks`.
mdnp_counts() {
  local var
  for var in "$@"; do
    [[ -z "${!var}" ]] || mdnp_count "$(basename "${BASH_SOURCE[${#BASH_SOURCE[@]} - 1]}")" "--${var//_/-}" "${!var}"
  done
}

# A fresh folder for one run of a script, named after it: `work=$(mdnp_workdir bench)`.
mdnp_workdir() {
  mktemp -d "${TMPDIR:-/tmp}/mdnp-$1.XXXXXX"
}

# What a benchmark script starts with: the binaries, and a work folder (`work`) named after it
# that mdnp_cleanup removes, with the fleets, when the script exits: `mdnp_start bench`.
mdnp_start() {
  mdnp_binaries
  work=$(mdnp_workdir "$1")
  trap mdnp_cleanup EXIT
}

# The fleets a script started (it appends their names to `fleets`) go down and its work
# folder is removed: `trap mdnp_cleanup EXIT`.
fleets=()
mdnp_cleanup() {
  local f
  for f in "${fleets[@]}"; do
    "$root/scripts/fleet.sh" down "$f" >/dev/null 2>&1 || true
  done
  rm -rf "$work"
}

# A whole number of at least MIN (default 1) for FLAG, or one line naming the flag and exit 1:
# `mdnp_count experiment.sh --seeds "$seeds"`.
mdnp_count() {
  local script=$1 flag=$2 value=$3 min=${4:-1}
  if ! [[ "$value" =~ ^[0-9]+$ ]] || ((10#$value < min)); then
    echo "$script: $flag must be a whole number of at least $min, not '$value'" >&2
    exit 1
  fi
}

# Interrupts. A script that starts long commands runs each through `mdnp_run CMD...` (in the
# background, so that a signal is handled at once, not when the command ends) and calls
# `mdnp_trap_interrupts HOOK` once: on SIGINT or SIGTERM every process the script started
# (its whole process tree) gets SIGTERM and is waited for, then `HOOK SIGNAL` takes the fleets
# down and prints the one line saying what was stopped and where the partial output is, and
# the script exits 130 (INT) or 143 (TERM). MDNP_NESTED tells a fleet.sh started inside such a
# script that its parent reports the interrupt (fleet.sh then stops its fleet quietly).
# `mdnp_run [--out FILE] [--err FILE] [--log FILE] CMD...` sends CMD's stdout, stderr or both
# to FILE: redirect stderr there, never on the call itself (`mdnp_run CMD 2>/dev/null`), since
# the trap runs inside the interrupted call, with that call's redirections, and the one line
# saying what was stopped would go to the same place.
mdnp_run() {
  # (prefixed names: the trap runs inside this function and sees its locals)
  local mdnp_run_out="" mdnp_run_err=""
  while :; do
    case "$1" in
      --out) mdnp_run_out=$2; shift 2 ;;
      --err) mdnp_run_err=$2; shift 2 ;;
      --log) mdnp_run_out=$2; mdnp_run_err=$2; shift 2 ;;
      *) break ;;
    esac
  done
  (
    if [[ -n "$mdnp_run_out" ]]; then exec >"$mdnp_run_out"; fi
    if [[ -n "$mdnp_run_err" && "$mdnp_run_err" == "$mdnp_run_out" ]]; then
      exec 2>&1
    elif [[ -n "$mdnp_run_err" ]]; then
      exec 2>"$mdnp_run_err"
    fi
    "$@"
  ) &
  wait "$!"
}

mdnp_trap_interrupts() {
  mdnp_interrupt_hook=$1
  export MDNP_NESTED=1
  trap 'mdnp_interrupted INT' INT
  trap 'mdnp_interrupted TERM' TERM
}

# The live descendants of process PID (from /proc: PID PPID of every process), parents first.
mdnp_descendants() {
  # (A process may end while cat reads: not an error.)
  { cat /proc/[0-9]*/stat 2>/dev/null || true; } | sed -n 's/^\([0-9]*\) .*) [A-Za-z] \([0-9]*\) .*/\1 \2/p' |
    awk -v root="$1" '{ kids[$2] = kids[$2] " " $1 }
      END { q[1] = root; n = 1
        for (i = 1; i <= n; i++) { c = split(kids[q[i]], k, " "); for (j = 1; j <= c; j++) { print k[j]; q[++n] = k[j] } } }'
}

# Whether process PID has ended (gone, or a zombie waiting to be reaped).
mdnp_ended() {
  local stat
  stat=$(cat "/proc/$1/stat" 2>/dev/null) || return 0
  stat=${stat##*) }
  [[ "${stat:0:1}" == Z ]]
}

# SIGTERM to every process the script started, then wait (bounded) until all have ended;
# SIGKILL for any left after 20 s.
mdnp_end_children() {
  local pids p waited=0
  pids=$(mdnp_descendants $$)
  [[ -n "$pids" ]] || return 0
  # shellcheck disable=SC2086 # one pid a word
  kill -s TERM $pids 2>/dev/null || true
  for p in $pids; do
    while ! mdnp_ended "$p" && ((waited < 400)); do
      sleep 0.05
      waited=$((waited + 1))
    done
  done
  # shellcheck disable=SC2086
  kill -s KILL $pids 2>/dev/null || true
  wait 2>/dev/null || true
}

mdnp_interrupted() {
  local sig=$1
  # A second Ctrl-C must not cut the cleanup short.
  trap '' INT TERM
  mdnp_end_children
  "$mdnp_interrupt_hook" "$sig"
  if [[ "$sig" == INT ]]; then exit 130; else exit 143; fi
}

# cpu_identity: the CPU as BENCHMARKS.md records it and `--compare` matches it: the model name
# and, since a VM's model name can be as vague as "AMD EPYC" for different generations, the
# family, the model number and the widest vector unit.
cpu_identity() {
  local name family model unit=portable
  name=$(grep -m 1 '^model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ *//')
  family=$(grep -m 1 '^cpu family' /proc/cpuinfo | cut -d: -f2- | tr -d ' ')
  model=$(grep -m 1 '^model[[:space:]]*:' /proc/cpuinfo | cut -d: -f2- | tr -d ' ')
  if grep -m 1 '^flags' /proc/cpuinfo | grep -qw avx512f; then
    unit=avx512
  elif grep -m 1 '^flags' /proc/cpuinfo | grep -qw avx2; then
    unit=avx2
  fi
  printf '%s (family %s, model %s, %s)\n' "${name:-unknown}" "${family:-?}" "${model:-?}" "$unit"
}
