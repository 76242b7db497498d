#!/usr/bin/env bash
# Does scripts/experiment.sh run the same commands in the same order as at another revision?
# Runs both scripts (with that revision's scripts/lib.sh) under fake binaries and a fake
# scripts/fleet.sh that log every command line (the binaries', fleet.sh's and cp's) and fake
# their outputs; only `learner experiment plan` is real, each script's own: OLD_BIN's learner
# for the revision's script, NEW_BIN's for this tree's. Then compares the logs, with the
# temporary folders and the fleets' invocation ids normalised. `learner experiment plan`'s own
# command lines are not compared (the interface between the script and its plan).
#
#   scripts/experiment-compare.sh REV OLD_BIN NEW_BIN [ARGS...]
#
# ARGS: one experiment.sh command line per argument (its arguments separated by |; each also gets --out,
# --parallel 1 and, for --priors cases, a priors folder the first case made); default: the
# default protocol, --quick, --solo, --async --actors 3, every arm, docs/portable.md's command
# and --priors. Exit 0 when every case's logs are identical, 1 with a diff otherwise.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# shellcheck source=scripts/lib.sh
source "$root/scripts/lib.sh"
(($# >= 3)) || mdnp_usage "needs REV OLD_BIN NEW_BIN"
rev=$1 old_bin=$(cd "$2" && pwd) new_bin=$(cd "$3" && pwd)
shift 3
work=$(mdnp_workdir experiment-compare)
trap 'rm -rf "$work"' EXIT
every="ddpg cap uniform-shield cap-shield cap-cover cap-dagger cap-goal cap-portable cap-portable-dagger cap-gated"
if (($#)); then
  cases=("$@")
else
  d=$root/domains
  files="$d/heldout/ho-p1.toml $d/heldout/ho-p2.toml $d/heldout/ho-p3.toml $d/heldout/ho-c1.toml"
  files+=" $d/heldout/ho-c2.toml $d/portable/pt-c1.toml $d/portable/pt-p1.toml"
  cases=(
    ""
    "--quick"
    "--solo"
    "--async|--actors|3"
    "--quick|--arms|$every"
    "--arms|$every|--domains|cross pothole $d/heldout/ho-p1.toml|--pairs|600|--epochs|2|--episodes|40"
    "--quick|--solo|--seeds|10|--domains|$files|--arms|ddpg cap cap-portable cap-portable-dagger cap-gated uniform-shield"
    "--solo|--priors|PRIORS|--arms|$every"
    "--async|--priors|PRIORS|--arms|$every|--tag|other"
  )
fi

# The fakes: each logs its command line to $CMP_LOG and makes the files its callers read.
mkdir -p "$work/bin" "$work/path"
cat >"$work/bin/fake" <<'EOF'
#!/usr/bin/env bash
set -euo pipefail
name=$(basename "$0")
if [[ "$name" == learner && "${1:-} ${2:-}" == "experiment plan" ]]; then
  exec "$CMP_REAL/learner" "$@"
fi
echo "$name $*" >>"$CMP_LOG"
out="" prev=""
for a in "$@"; do
  [[ "$prev" != --out ]] || out=$a
  prev=$a
done
case "$name ${1:-}" in
  "prior collect")
    echo "x" >"$out"
    echo '{"source": "fake"}' >"${out%.csv}.collect.json"
    ;;
  "prior train" | "prior plot") echo "x" >"$out" ;;
  "prior evaluate") echo '{"fake": 1}' ;;
  "learner report")
    if [[ -n "$out" ]]; then mkdir -p "$out" && echo '{}' >"$out/summary.json"; fi
    ;;
  "learner watch") ;;
  "learner experiment") [[ -z "$out" ]] || echo '{}' >"$out" ;;
  "learner --solo") echo '{"asymptotic": 1.0}' >"$out/summary.json" ;;
esac
EOF
chmod +x "$work/bin/fake"
for b in learner prior actor; do ln -s fake "$work/bin/$b"; done
cat >"$work/path/cp" <<'EOF'
#!/usr/bin/env bash
echo "cp $*" >>"$CMP_LOG"
exec /bin/cp "$@"
EOF
chmod +x "$work/path/cp"
fleet=$(cat <<'EOF'
#!/usr/bin/env bash
echo "fleet.sh $*" >>"$CMP_LOG"
if [[ "$1" == up ]]; then
  mkdir -p "$MDNP_RUNS/$2"
  echo '{"asymptotic": 1.0}' >"$MDNP_RUNS/$2/summary.json"
fi
EOF
)

# tree NAME REV|"": a copy of the scripts the experiment needs, from REV or this tree.
tree() {
  mkdir -p "$work/$1/scripts"
  for f in experiment.sh lib.sh; do
    if [[ -n "$2" ]]; then git -C "$root" show "$2:scripts/$f" >"$work/$1/scripts/$f"; else cp "$root/scripts/$f" "$work/$1/scripts/$f"; fi
  done
  echo "$fleet" >"$work/$1/scripts/fleet.sh"
  chmod +x "$work/$1/scripts/"*.sh
  ln -s "$root/domains" "$work/$1/domains"
}
tree old "$rev"
tree new ""

# run SIDE REAL CASE N: SIDE's experiment.sh with CASE into its log, normalised.
run() {
  local side=$1 real=$2 n=$4 out=$work/out-$4 log=$work/$1-$4.log
  local args
  IFS='|' read -ra args <<<"${3//PRIORS/$work/priors}"
  rm -rf "$out"
  : >"$log.raw"
  CMP_LOG=$log.raw CMP_REAL=$real MDNP_BIN=$work/bin PATH="$work/path:$PATH" \
    "$work/$side/scripts/experiment.sh" "${args[@]}" --parallel 1 --out "$out" >"$log.stdout" 2>&1 ||
    echo "exit $?" >>"$log.raw"
  # the partial folder's random name, the fleets' invocation id, the stages' wall times
  sed -E -e "s#$work#WORK#g" -e 's#\.partial\.[A-Za-z0-9]{6}#.partial.X#g' \
    -e 's#-[0-9a-f]{4,}-([0-9]+)( |/|$)#-ID-\1\2#g' -e 's#=[0-9]+( |$)#=S\1#g' \
    -e 's#--total [0-9]+#--total T#' -e 's#--uptime .* --out#--uptime U --out#' "$log.raw" >"$log.sed"
  # `learner watch` starts in the background beside the first run: its line last
  { grep -v '^learner watch' "$log.sed" || true; grep '^learner watch' "$log.sed" || true; } >"$log"
  # the script's own lines too, without wall times and the load
  sed -E -e "s#$work#WORK#g" -e 's#\.partial\.[A-Za-z0-9]{6}#.partial.X#g' -e 's#[0-9]+ ?(s|min)\b#N\1#g' \
    -e 's#\[plan\] ETA.*#[plan] ETA#' -e 's#^  [a-z0-9-]+ +Ns#  STAGE Ns#' "$log.stdout" >>"$log"
  if [[ -n "${CMP_KEEP:-}" && "$side" == new && "$n" == 0 ]]; then
    rm -rf "$work/priors"
    /bin/cp -r "$out/priors" "$work/priors"
  fi
}

failed=0
n=0
for c in "${cases[@]}"; do
  if [[ "$c" == *PRIORS* && ! -d "$work/priors" ]]; then
    # a priors folder with every stem any case takes: the every-arm case's
    CMP_KEEP=1 run new "$new_bin" "--arms|$every|--domains|cross pothole $root/domains/heldout/ho-p1.toml" 0
  fi
  n=$((n + 1))
  run old "$old_bin" "$c" "$n"
  run new "$new_bin" "$c" "$n"
  lines=$(wc -l <"$work/new-$n.log")
  if diff -u "$work/old-$n.log" "$work/new-$n.log" >"$work/diff-$n"; then
    echo "same: experiment.sh ${c//|/ } ($lines lines: commands, then its output)"
  else
    echo "DIFFERENT: experiment.sh ${c//|/ }" >&2
    head -n 40 "$work/diff-$n" >&2
    failed=1
  fi
  cmds=$(grep -vc '^exit ' "$work/new-$n.log.sed" || true)
  ((cmds > 1)) || { echo "experiment-compare.sh: case '$c' ran $cmds command(s): $(tail -n 3 "$work/new-$n.log.stdout")" >&2; failed=1; }
done
exit "$failed"
