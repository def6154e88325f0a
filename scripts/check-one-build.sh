#!/usr/bin/env bash
# Checks that the builds made so far (the CLI, the tests and benches, the wheel) share one compiled
# burn: every build of burn-core with other features or flags leaves another libburn_core-*.rlib.
# Run after scripts/test.sh has built everything (it calls this at its end).
# Env: CARGO_TARGET_DIR  the cargo target (default: <repo>/target)
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
target="${CARGO_TARGET_DIR:-$repo/target}"

shopt -s nullglob globstar
builds=("$target"/**/deps/libburn_core-*.rlib)
echo "== compiled copies of burn-core under $target: ${#builds[@]}"
printf '   %s\n' "${builds[@]}"
if [[ ${#builds[@]} -ne 1 ]]; then
    echo "expected exactly one: the CLI, test and wheel builds resolved burn differently" \
        "(compare their unit graphs: cargo +nightly build --unit-graph -Z unstable-options ...)" >&2
    exit 1
fi
