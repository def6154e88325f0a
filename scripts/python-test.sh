#!/usr/bin/env bash
# Builds the cstr_rs wheel and runs its pytest suite in a fresh virtual environment.
#
# Usage: scripts/python-test.sh [pytest args...]
# The wheel is installed with its `ray` extra (`pip install "<wheel>[ray]"`), so the tests of
# cstr_rs.ray run on a local Ray cluster.
# Env:   CARGO_TARGET_DIR  shared cargo target (default: <repo>/target); the release build of
#                          the workspace there is reused, so only the binding crate compiles.
#        PYTHON            interpreter for the venv (default: python3)
#        KEEP_VENV=1       keep the venv afterwards instead of deleting it
#        CSTR_CLI          the cstr-cli binary the Ray tests compare files with (default:
#                          $CARGO_TARGET_DIR/release/cstr-cli when built; else that test skips)
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"

target="${CARGO_TARGET_DIR:-$repo/target}"
# Recreated on every run, but always at one path: pyo3's build script keys its cache on the
# interpreter path, so a new path each run would recompile pyo3 and the bindings.
venv="$target/cstr-py-venv"
cleanup() { if [[ "${KEEP_VENV:-0}" == 1 ]]; then echo "venv kept at $venv"; else rm -rf "$venv"; fi; }
trap cleanup EXIT

echo "== fresh venv: $venv"
rm -rf "$venv"
mkdir -p "$target"
"${PYTHON:-python3}" -m venv "$venv"
py="$venv/bin/python"
"$py" -m pip install --quiet --disable-pip-version-check "maturin>=1.9,<2" numpy pytest

echo "== building the wheel (release)"
wheels="$repo/target/wheels"
mkdir -p "$wheels"
rm -f "$wheels"/cstr_rs-*.whl # exactly one wheel to install below
"$venv/bin/maturin" build --release -m crates/cstr-py/Cargo.toml -o "$wheels" -i "$py"
shopt -s nullglob
built=("$wheels"/cstr_rs-*.whl)
if [[ ${#built[@]} -ne 1 ]]; then
    echo "expected one cstr_rs wheel in $wheels, found ${#built[@]}" >&2
    exit 1
fi
# With the `ray` extra, as a user installs it: the Ray tests run on a real local cluster.
"$py" -m pip install --quiet --disable-pip-version-check "${built[0]}[ray]"

# The Ray tests compare their files with the CLI's, when it is built (scripts/test.sh builds it).
if [[ -z "${CSTR_CLI:-}" && -x "$target/release/cstr-cli" ]]; then
    export CSTR_CLI="$target/release/cstr-cli"
fi
# Ray: no usage statistics, nothing sent over the network.
export RAY_USAGE_STATS_ENABLED=0

echo "== pytest"
# Run from outside the source tree so that `import cstr_rs` is the installed wheel.
cd "$venv"
"$py" -m pytest -q -p no:cacheprovider "$repo/crates/cstr-py/tests" "$@"
