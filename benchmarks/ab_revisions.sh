#!/usr/bin/env bash
# Runs one benchmark command at two git revisions of coko-slam, alternately, ROUNDS times each, so
# that a change in machine load hits both alike (the way to compare a native-kernel change on a
# machine whose speed drifts: compare the two revisions' numbers from the same rounds).
#
#   benchmarks/ab_revisions.sh BEFORE_REV AFTER_REV OUT_DIR -- COMMAND ARGS...
#   ROUNDS=3 benchmarks/ab_revisions.sh c037ca4 HEAD /tmp/ab -- python benchmarks/bm_mapping_step.py --json
#
# Each revision is checked out into OUT_DIR/<rev>/src (git worktree) and installed, not editable,
# into its own virtual environment OUT_DIR/<rev>/venv, which sees the repository's .venv for the
# dependencies. COMMAND runs from the repository root with that environment's python first on PATH
# ("python" in COMMAND is that interpreter); its stdout goes to OUT_DIR/<label>-<round>.out with
# label "before" or "after". `python benchmarks/ab_summary.py OUT_DIR` tabulates a benchmark's
# --json outputs (best and median over the rounds, and the ratio).
set -euo pipefail

if [[ $# -lt 5 || "$4" != "--" ]]; then
  echo "usage: $0 BEFORE_REV AFTER_REV OUT_DIR -- COMMAND ARGS..." >&2
  exit 2
fi
before=$1 after=$2 out=$3
shift 4
root=$(git rev-parse --show-toplevel)
main_site=$("$root/.venv/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
mkdir -p "$out"

setup_rev() {  # rev -> OUT_DIR/<sha>/venv with that revision installed
  local sha dir
  sha=$(git -C "$root" rev-parse --short "$1")
  dir="$out/$sha"
  if [[ ! -x "$dir/venv/bin/python" ]]; then
    echo "building $1 ($sha) in $dir" >&2
    rm -rf "$dir/src"
    git -C "$root" worktree add --force --detach "$dir/src" "$sha" > /dev/null
    "$root/.venv/bin/python" -m venv "$dir/venv"
    local site
    site=$("$dir/venv/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
    echo "$main_site" > "$site/coko-ab-deps.pth"  # torch, numpy, ... from the repository's .venv
    "$dir/venv/bin/python" -m pip install -q --no-deps --no-build-isolation "$dir/src" >&2
  fi
  echo "$dir/venv"
}

venv_before=$(setup_rev "$before")
venv_after=$(setup_rev "$after")
for round in $(seq 1 "${ROUNDS:-3}"); do
  for label in before after; do
    venv=$venv_before
    [[ $label == after ]] && venv=$venv_after
    echo "round $round: $label ($venv)" >&2
    (cd "$root" && PATH="$venv/bin:$PATH" "$@" > "$out/$label-$round.out")
  done
done
echo "outputs in $out" >&2
