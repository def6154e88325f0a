#!/usr/bin/env bash
# Fuzzes every reader of untrusted bytes (the targets in fuzz/fuzz_targets/) for SECONDS each
# (default 30), with libFuzzer and AddressSanitizer on the nightly toolchain, starting from the
# committed seeds (fuzz/seeds/<target>/, copied to a scratch corpus: the committed ones never
# grow) and the dictionaries (fuzz/dicts/). Fails on any finding (crash, panic, hang over 10 s,
# allocation over 2 GiB), naming the target and the input that triggers it.
#
#   bash scripts/fuzz.sh [SECONDS]
#
# Environment: FUZZ_TARGETS (names, space-separated; default every target), FUZZ_RUNS (also stop
# a target after this many executions), FUZZ_WORK (keep corpora, findings and logs there instead
# of a temporary folder). Needs nightly Rust (`rustup toolchain install nightly`); installs
# cargo-fuzz from crates.io where missing. Without nightly it skips with one line, except under
# CI (CI=true), where that is a failure.
set -euo pipefail
cd "$(dirname "$0")/.."

seconds=${1:-30}
cargo_fuzz_version=0.13.2

if ! cargo +nightly --version >/dev/null 2>&1; then
    if [ "${CI:-}" = true ]; then
        echo "fuzz.sh: error: the fuzz step needs the nightly toolchain (rustup toolchain install nightly)" >&2
        exit 1
    fi
    echo "fuzz.sh: skipped: needs the nightly Rust toolchain (rustup toolchain install nightly; then bash scripts/fuzz.sh)"
    exit 0
fi
if ! cargo fuzz --version >/dev/null 2>&1; then
    cargo install cargo-fuzz --version "$cargo_fuzz_version" --locked
fi

# One thread per fuzzing process: libFuzzer runs one input at a time, and the machine's other
# cores belong to whatever runs beside it.
export RAYON_NUM_THREADS=1
# -a: debug assertions, so that an integer overflow is a finding rather than a wrapped value.
fuzz=(cargo +nightly fuzz)
flags=(-a)
"${fuzz[@]}" build "${flags[@]}"

targets=${FUZZ_TARGETS:-$("${fuzz[@]}" list)}
if [ -n "${FUZZ_WORK:-}" ]; then
    work=$FUZZ_WORK
    mkdir -p "$work"
else
    work=$(mktemp -d)
    trap 'rm -rf "$work"' EXIT
fi

dictionary() {
    case "$1" in
        image | kitti_disparity | middlebury_mask) echo fuzz/dicts/png.dict ;;
        *) echo "fuzz/dicts/$1.dict" ;;
    esac
}

failed=()
for target in $targets; do
    corpus=$work/$target/corpus
    artifacts=$work/$target/artifacts
    mkdir -p "$corpus" "$artifacts"
    cp fuzz/seeds/"$target"/* "$corpus"/
    options=(-max_total_time="$seconds" -rss_limit_mb=2048 -malloc_limit_mb=2048 -timeout=10
        -print_final_stats=1 -artifact_prefix="$artifacts/")
    [ -n "${FUZZ_RUNS:-}" ] && options+=(-runs="$FUZZ_RUNS")
    dict=$(dictionary "$target")
    [ -f "$dict" ] && options+=(-dict="$dict")
    log=$work/$target.log
    echo "fuzz.sh: $target: ${seconds}s${FUZZ_RUNS:+ or $FUZZ_RUNS runs}"
    if "${fuzz[@]}" run "${flags[@]}" "$target" "$corpus" -- "${options[@]}" >"$log" 2>&1; then
        grep -E '^#[0-9]+ +DONE|^Done ' "$log" | sed "s/^/fuzz.sh: $target: /" || true
    else
        tail -n 40 "$log" >&2
        for input in "$artifacts"/*; do
            [ -e "$input" ] && echo "fuzz.sh: FINDING in $target: $input (log: $log)" >&2
        done
        failed+=("$target")
    fi
done

if [ ${#failed[@]} -gt 0 ]; then
    echo "fuzz.sh: findings in: ${failed[*]}" >&2
    [ -z "${FUZZ_WORK:-}" ] && trap - EXIT && echo "fuzz.sh: inputs kept in $work" >&2
    exit 1
fi
echo "fuzz.sh: no findings ($(echo $targets | wc -w) targets, ${seconds}s each)"
