#!/usr/bin/env bash
# Side-by-side timing, runs alternated within each round so that the machine's drift hits every
# configuration alike: `cstr-cli predict` (the whole process: load, decode, forward, write) on
# the native engine at every instruction-set level this CPU has and on the burn engine (flex),
# and, where OFFICIAL names a checkout of the official code and PYTHON a Python with torch, the
# official PyTorch forward pass alone (scripts/time_official.py, random weights, same threads).
#
#   scripts/compare-speed.sh WEIGHTS LEFT RIGHT [ROUNDS]
#   OFFICIAL=/path/to/Context-Enhanced-Stereo-Transformer PYTHON=/path/to/venv/bin/python \
#       scripts/compare-speed.sh ../shared/golden/syn-128x256-L6/weights.safetensors \
#       ../shared/data/KITTI_2015/training/image_2/000046_10.png \
#       ../shared/data/KITTI_2015/training/image_3/000046_10.png 2
#
# Prints one line per run (seconds, peak RSS) and, at the end, each configuration's range and
# its ratio to the official code's time in the same round. THREADS (default 2) sets every engine's threads;
# ENGINES (default "native flex") picks the engines (a burn engine as ENGINE:LEVEL, e.g. flex:avx2,
# runs its host kernels at that level); MAX_RATIO (e.g. "flex=0.9 ndarray=1.2", or
# "native-amx-bf16/native-amx=0.55" against another configuration) makes it exit 1 where a
# configuration's time in some round is over that multiple of the official time (or the other's);
# MAX_RSS (e.g. "native-avx2=280 flex=1536") makes it exit 1 where a configuration's peak RSS in
# some round is over that many MB; LEVELS (default: every level the CPU has) the native engine's
# levels, amx-bf16 for amx with --precision bf16; CLI names the cstr-cli binary (default
# target/release/cstr-cli, built if missing).
set -euo pipefail
cd "$(dirname "$0")/.."

[ $# -ge 3 ] || { sed -n '2,23p' "$0"; exit 2; }
weights=$1 left=$2 right=$3 rounds=${4:-2}
threads=${THREADS:-2}
engines=${ENGINES:-native flex}
cli=${CLI:-target/release/cstr-cli}
[ -x "$cli" ] || cargo build --release --locked -p cstr-cli
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

levels=$("$cli" info "$weights" | sed -n 's/^isa detected: *//p')
[ -n "$levels" ] || { echo "compare-speed.sh: $cli info prints no detected level (an old build?)" >&2; exit 1; }
all_levels="portable avx2 avx512 amx"
available=""
for level in $all_levels; do
    available="$available $level"
    [ "$level" = "$levels" ] && break
done
available=${LEVELS:-$available}
read -r height width < <(python3 -c "
import struct, sys
with open(sys.argv[1], 'rb') as f:
    head = f.read(24)
assert head[:8] == b'\x89PNG\r\n\x1a\n', 'LEFT must be a PNG'
w, h = struct.unpack('>II', head[16:24])
print(h, w)" "$left")

results="$out/results"
# One timed run: NAME then the command; appends "NAME SECONDS RSS_MB" to the results.
timed() {
    local name=$1
    shift
    /usr/bin/time -f "%e %M" -o "$out/time" "$@" >"$out/log" 2>&1 || { cat "$out/log" >&2; exit 1; }
    local seconds rss
    read -r seconds rss <"$out/time"
    if [ "$name" = official ]; then
        # The forward pass alone, as the script prints it.
        seconds=$(sed -n 's/.*run 0: \([0-9.]*\) s/\1/p' "$out/log")
    fi
    printf '%-18s %8.2f s %7d MB   (load %s)\n' "$name" "$seconds" $((rss / 1024)) "$(cut -d' ' -f1 /proc/loadavg)"
    echo "$name $seconds $rss" >>"$results"
}

echo "== ${height}x${width}, $threads threads, $rounds rounds; levels:$available; engines: $engines"
for round in $(seq 1 "$rounds"); do
    echo "-- round $round"
    if [ -n "${OFFICIAL:-}" ]; then
        timed official "${PYTHON:-python3}" scripts/time_official.py "$OFFICIAL" \
            --height "$height" --width "$width" --threads "$threads" --runs 1
    fi
    for engine in $engines; do
        if [ "$engine" = native ]; then
            for level in $available; do
                # LEVEL, or amx-bf16: the amx level with --precision bf16.
                precision=()
                [ "$level" = amx-bf16 ] && precision=(--precision bf16)
                timed "native-$level" "$cli" predict --threads "$threads" --isa "${level%-bf16}" "${precision[@]}" \
                    --weights "$weights" "$left" "$right" --disparity "$out/d.pfm"
            done
        else
            # ENGINE or ENGINE:LEVEL (the level of the burn engine's host kernels on a CPU device).
            backend=${engine%%:*} isa=()
            [ "$backend" = "$engine" ] || isa=(--isa "${engine#*:}")
            timed "$engine" "$cli" predict --threads "$threads" --backend "$backend" "${isa[@]}" \
                --weights "$weights" "$left" "$right" --disparity "$out/d.pfm"
        fi
    done
done

echo "== summary (min–max over rounds; ratios of runs in the same round, min–max)"
MAX_RATIO=${MAX_RATIO:-} MAX_RSS=${MAX_RSS:-} python3 - "$results" <<'EOF'
import collections, os, sys
runs = collections.defaultdict(list)
rss = collections.defaultdict(list)
for line in open(sys.argv[1]):
    name, seconds, kb = line.split()
    runs[name].append(float(seconds))
    rss[name].append(int(kb) / 1024)
base = runs.get("official")
for name, times in runs.items():
    ratio = ""
    if base and name != "official":
        ratios = [t / o for t, o in zip(times, base)]
        ratio = f"  {min(ratios):.2f}–{max(ratios):.2f}× the official time"
    print(f"{name:<18} {min(times):8.2f}–{max(times):.2f} s  peak RSS {max(rss[name]):.0f} MB{ratio}")
over = []
def check(target, worst, limit, shown):
    """Prints the verdict of one target; notes it when the worst round is over the limit."""
    verdict = "ok" if worst <= float(limit) else "OVER"
    print(f"target {target}: worst round {shown}, {verdict}")
    if verdict == "OVER":
        over.append(target)
# MAX_RATIO="flex=0.9 native-amx-bf16/native-amx=0.55": every round's time of that configuration
# over the official one's (or over the one after the slash) must be at most the limit.
for target in os.environ["MAX_RATIO"].split():
    names, limit = target.split("=")
    name, _, over_name = names.partition("/")
    over_name = over_name or "official"
    if name not in runs or over_name not in runs:
        sys.exit(f"MAX_RATIO names {names}, but this run has no {name if name not in runs else over_name} time")
    worst = max(t / o for t, o in zip(runs[name], runs[over_name]))
    check(f"{name} <= {limit}x the {over_name} time", worst, limit, f"{worst:.2f}x")
# MAX_RSS="native-avx2=280": every round's peak RSS of that configuration at most that many MB.
for target in os.environ["MAX_RSS"].split():
    name, limit = target.split("=")
    if name not in rss:
        sys.exit(f"MAX_RSS names {name}, but this run has no {name} run")
    worst = max(rss[name])
    check(f"{name} peak RSS <= {limit} MB", worst, limit, f"{worst:.0f} MB")
if over:
    sys.exit("over target: " + "; ".join(over))
EOF
