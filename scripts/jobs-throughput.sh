#!/usr/bin/env bash
# Throughput of `cstr-cli predict` over one folder of pairs at several splits of the machine into
# jobs × threads (`--jobs J --threads J*T`), the splits alternated round by round, median of the
# rounds. The time is the run's own (the summary line's "N pair(s) in S s": loading the weights
# is left out), so it is pairs per second once running.
#
# Usage: scripts/jobs-throughput.sh CSTR_CLI WEIGHTS LEFT RIGHT [PAIRS] [ROUNDS] [SPLIT...]
#   PAIRS   copies of the LEFT RIGHT pair in the folder (default 8)
#   ROUNDS  rounds; each runs every split once (default 3)
#   SPLIT   JOBSxTHREADS_PER_JOB (default: 1x2 2x1)
# Example (from a fresh clone, after `cargo build --release -p cstr-cli`):
#   scripts/jobs-throughput.sh target/release/cstr-cli \
#       crates/cstr-core/tests/fixtures/syn-136x212-L2/weights.safetensors \
#       crates/cstr-core/tests/fixtures/syn-136x212-L2/{left,right}.png 16 3 1x2 2x1
set -euo pipefail

if [[ $# -lt 4 ]]; then
    sed -n '7,11p' "$0" >&2
    exit 2
fi
cli="$1" weights="$2" left="$3" right="$4"
pairs="${5:-8}" rounds="${6:-3}"
splits=("${@:7}")
[[ ${#splits[@]} -gt 0 ]] || splits=(1x2 2x1)

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/L" "$work/R"
for i in $(seq -w 1 "$pairs"); do
    cp "$left" "$work/L/p$i.png"
    cp "$right" "$work/R/p$i.png"
done

declare -A times
for round in $(seq 1 "$rounds"); do
    for split in "${splits[@]}"; do
        jobs="${split%x*}" per_job="${split#*x}"
        rm -rf "$work/out"
        summary="$("$cli" predict --weights "$weights" "$work/L" "$work/R" --output-dir "$work/out" \
            --jobs "$jobs" --threads $((jobs * per_job)) 2>&1 | grep 'pair(s) in')"
        seconds="$(sed -E 's/.*pair\(s\) in ([0-9.]+) s.*/\1/' <<<"$summary")"
        times[$split]+="$seconds "
        echo "round $round, $split: $seconds s ($summary)"
    done
done

echo "== $pairs pairs of $(basename "$left"), median of $rounds rounds (CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))"
for split in "${splits[@]}"; do
    median="$(tr ' ' '\n' <<<"${times[$split]}" | grep . | sort -g | awk '{v[NR]=$1} END {print v[int((NR+1)/2)]}')"
    awk -v s="$split" -v m="$median" -v n="$pairs" -v all="${times[$split]}" \
        'BEGIN {printf "%-6s %7.2f s  %6.2f pairs/s  (rounds: %s)\n", s, m, n / m, all}'
done
