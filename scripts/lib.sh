# shellcheck shell=bash
# What the scripts share (sourced, not run): `source "$root/scripts/lib.sh"` after setting root.
# shellcheck disable=SC2154,SC2034  # root comes from the sourcing script, which uses bin

# The binaries: $MDNP_BIN when set, else the workspace's release build (built now, into
# CARGO_TARGET_DIR or target/). Exports MDNP_BIN and sets bin to it.
mdnp_binaries() {
  if [[ -z "${MDNP_BIN:-}" ]]; then
    echo "[build] cargo build --release --workspace" >&2
    (cd "$root" && cargo build --release --workspace --bins -q) >&2
    MDNP_BIN="${CARGO_TARGET_DIR:-$root/target}/release"
  fi
  export MDNP_BIN
  bin=$MDNP_BIN
}

# The script's usage text, its header comment (line 2 to the first line that is not a comment).
# `mdnp_usage` (for --help) prints it and exits 0; `mdnp_usage "unknown flag '$1'"` (for bad
# input) prints that message and the text on stderr and exits 1.
mdnp_usage() {
  local script=${BASH_SOURCE[1]}
  local text
  text=$(awk 'NR > 1 { if (!/^#/) exit; sub(/^# ?/, ""); print }' "$script")
  if (($#)); then
    printf '%s: %s\n\n%s\n' "$(basename "$script")" "$1" "$text" >&2
    exit 1
  fi
  printf '%s\n' "$text"
  exit 0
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
