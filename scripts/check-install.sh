#!/usr/bin/env bash
# Does the package install as a library? In a fresh temporary venv, WITHOUT constraints.txt (only
# the ranges in pyproject.toml): pip install ".[dev]" from a copy of this clone (build isolation, so
# the build requirements resolve too; pip's cache is reused), the extra data
# (scripts/fetch-extra-data.sh), then import cokoslam and its native module, run the fast tests
# against the installed copy (not src/), and list the resolved versions that differ from
# constraints.txt. Slow (torch alone is several hundred MB): run it by hand or `make check-install`;
# it is not part of `make test` or CI.
#
# Usage: scripts/check-install.sh [--worktree] [PYTEST ARGS...]
#   --worktree   install the working tree as it is (tracked and untracked, not ignored files)
#                instead of the last commit (what a clone gets)
#   PYTEST ARGS  default: -q -m "not slow"
# Environment: PYTHON (default python3), KEEP_VENV=1 keeps the temporary folder.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PYTHON=${PYTHON:-python3}
SOURCE=head
if [ "${1:-}" = "--worktree" ]; then SOURCE=worktree; shift; fi
PYTEST_ARGS=("$@")
[ ${#PYTEST_ARGS[@]} -gt 0 ] || PYTEST_ARGS=(-q -m "not slow")

WORK=$(mktemp -d "${TMPDIR:-/tmp}/coko-check-install.XXXXXX")
cleanup() { if [ "${KEEP_VENV:-0}" = 1 ]; then echo "check-install: kept $WORK"; else rm -rf "$WORK"; fi; }
trap cleanup EXIT
# No constraints may leak in; gentle on a shared machine (one compile job, passive OpenMP waits).
unset PIP_CONSTRAINT PIP_REQUIRE_VIRTUALENV
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE} CMAKE_BUILD_PARALLEL_LEVEL=${CMAKE_BUILD_PARALLEL_LEVEL:-1}
export PYTHONDONTWRITEBYTECODE=1

# A copy, so that the build (scikit-build-core builds in <source>/build/) never touches this clone's build/.
SRC=$WORK/coko-slam
mkdir -p "$SRC"
if [ "$SOURCE" = head ]; then
  git -C "$ROOT" archive HEAD | tar -x -C "$SRC"
else
  (cd "$ROOT" && git ls-files -z --cached --others --exclude-standard | tar -c --null -T - --ignore-failed-read 2>/dev/null) | tar -x -C "$SRC"
fi
# Tests that read the small real recordings look for ../shared/data beside the clone.
[ -d "$ROOT/../shared" ] && ln -s "$(cd "$ROOT/../shared" && pwd)" "$WORK/shared"

step() { printf '\ncheck-install: %s (%ds)\n' "$1" "$SECONDS"; }
step "venv in $WORK/venv ($("$PYTHON" --version))"
"$PYTHON" -m venv "$WORK/venv"
PY=$WORK/venv/bin/python
step "pip install \".[dev]\" without constraints"
(cd "$SRC" && "$PY" -m pip install -q ".[dev]")
step "extra data (scripts/fetch-extra-data.sh)"
"$SRC/scripts/fetch-extra-data.sh" --python "$PY" --test-data "$SRC/.venv/test-data"

step "import cokoslam and the native module"
(cd "$WORK" && "$PY" -c '
import cokoslam, cokoslam.rasterizer as r
from cokoslam.rasterizer._backend import native_module
native = native_module()  # raises BackendUnavailable with the reason when the extension did not build
print("cokoslam", cokoslam.__version__, "from", cokoslam.__file__, "native", native.__file__, "backends", r.available_backends())
')
"$WORK/venv/bin/coko" --version

step "resolved versions that differ from constraints.txt"
"$PY" -m pip freeze --all --exclude-editable | grep -v -i -E '^(setuptools|wheel|coko-slam)==' > "$WORK/resolved.txt"
"$PY" - "$ROOT/constraints.txt" "$WORK/resolved.txt" <<'EOF'
import re, sys
def read(path):
    out = {}
    for line in open(path):
        line = line.split("#")[0].strip()
        if "==" in line:
            name, version = line.split("==", 1)
            out[re.sub(r"[-_.]+", "-", name).lower()] = version.strip()
    return out
pinned, resolved = read(sys.argv[1]), read(sys.argv[2])
rows = [(n, pinned.get(n, "-"), resolved.get(n, "-")) for n in sorted(set(pinned) | set(resolved)) if pinned.get(n) != resolved.get(n)]
print(f"{len(resolved)} packages resolved, {len(rows)} differ from constraints.txt" + (":" if rows else ""))
for n, p, r in rows:
    print(f"  {n:32s} constraints {p:16s} resolved {r}")
EOF

step "pytest ${PYTEST_ARGS[*]} (against the installed package)"
(cd "$SRC" && "$PY" -m pytest "${PYTEST_ARGS[@]}")
step "passed"
