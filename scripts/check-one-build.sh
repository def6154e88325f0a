#!/usr/bin/env bash
# Checks that the builds made so far share one compiled burn per build folder: every build of
# burn-core with other features or flags leaves another libburn_core-*.rlib in its folder.
# - <target>/release: the CLI, the tests and benches, the wheel, the sdist's install
#   (scripts/test.sh).
# - <target>/<triple>/release: the manylinux wheel (CSTR_WHEEL=manylinux_2_28 scripts/python-test.sh:
#   `maturin build --zig` passes an explicit --target, so cargo keeps that build in a folder of
#   its own; it is built there once).
# Run after scripts/test.sh has built everything (it calls this at its end).
# Env: CARGO_TARGET_DIR  the cargo target (default: <repo>/target)
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
target="${CARGO_TARGET_DIR:-$repo/target}"

shopt -s nullglob
status=0
for dir in "$target"/release "$target"/*-*-*/release; do
    [[ -d "$dir/deps" ]] || continue
    builds=("$dir"/deps/libburn_core-*.rlib)
    echo "== compiled copies of burn-core under $dir: ${#builds[@]}"
    if [[ ${#builds[@]} -gt 0 ]]; then printf '   %s\n' "${builds[@]}"; fi
    if [[ ${#builds[@]} -gt 1 ]]; then
        echo "expected at most one: builds in $dir resolved burn differently" \
            "(compare their unit graphs: cargo +nightly build --unit-graph -Z unstable-options ...)" >&2
        status=1
    fi
done
if [[ ! -d "$target/release/deps" ]] || ! compgen -G "$target/release/deps/libburn_core-*.rlib" >/dev/null; then
    echo "no burn-core build under $target/release: run scripts/test.sh first" >&2
    status=1
fi
exit $status
