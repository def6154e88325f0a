#!/usr/bin/env bash
# aarch64 in every test run: cross-builds the native engine once (kernels, core, CLI; without the
# burn engine, whose cross-build alone takes ~15 min on 2 cores) and runs it under QEMU, on its
# `max` CPU model (which has Arm FEAT_BF16, so the NEON-BF16 kernels run too):
#   1. the kernel tests, every kernel against its naive twin at every aarch64 level
#      (portable, neon: the tests iterate `Isa::available()`), the NEON-BF16 kernels included;
#   2. the native golden sets (the committed fixture and the others in ../shared/golden, the 1e-5
#      bars) at `neon`, and the committed fixture at `portable` (the portable kernels are the
#      same source the x86 run checks on every set; under QEMU each set costs minutes); the
#      golden test's bf16 bounds on NEON-BF16, on the committed fixture (the other sets' bf16
#      bounds under QEMU cost about 5 minutes of the test command's 45; x86's AVX512-BF16 runs
#      them all);
#   3. `cstr-cli predict` on the committed fixture writing disparity PFM, occlusion PNG and
#      colour PNG; `cstr-cli info` shows the neon level and the neon-bf16 dot product; `--isa
#      avx2` exits 2 naming x86-64; the CLI's `--isa` tests (caps, `info`, refusals);
#   4. on `-cpu cortex-a72` (Armv8.0, no FEAT_BF16): `info` shows no bf16 dot product and
#      `predict --precision bf16` exits 2 naming FEAT_BF16 (no emulation);
#   5. clippy -D warnings for aarch64 over the crates built.
# The toolchain (`aarch64_decide` in scripts/aarch64-common.sh, one line saying which):
#   - rustup's aarch64-unknown-linux-gnu target, where it is installed and a cross linker
#     (aarch64-linux-gnu-gcc with its aarch64 C library) and qemu-aarch64 are on PATH;
#   - else Debian 12's packages (Debian's newer rustc with the arm64 std, the cross linker,
#     qemu-user), where all are installed;
#   - else, under CI (CI=true: the step is required there) or with CSTR_AARCH64=install, it
#     installs Debian's (multiarch arm64, the packages missing, as root or through sudo), saying
#     what it installs;
#   - else it skips the step with one line saying what it needs and how to run it (exit 0): it
#     never installs packages or adds an architecture unasked.
# Any failure stops it with a non-zero exit. Run from anywhere; QEMU time says nothing about ARM
# speed.
#
# Usage: scripts/test-aarch64.sh [--dry-run]   (--dry-run: print the decision line and stop; exit
#                                              1 where the step must run and cannot)
# Env: CSTR_AARCH64             auto (default) | install | skip, as above
#      CSTR_AARCH64_TOOLCHAIN   rustup | debian: consider that toolchain only
#      CSTR_AARCH64_TARGET_DIR  its cargo target dir (default: <repo>/target/aarch64)
set -Eeuo pipefail
dry_run=0
case "${1:-}" in
    --dry-run) dry_run=1 ;;
    "") ;;
    *) echo "usage: scripts/test-aarch64.sh [--dry-run]" >&2; exit 2 ;;
esac
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"

triple=aarch64-unknown-linux-gnu
target_dir="${CSTR_AARCH64_TARGET_DIR:-$repo/target/aarch64}"
fixture="$repo/crates/cstr-core/tests/fixtures/syn-136x212-L2"
# The crates this script builds and checks, without burn (`--no-default-features`).
crates=(-p cstr-kernels -p cstr-core -p cstr-cli)
cargo_args=(--release --locked --no-default-features --target "$triple" --target-dir "$target_dir")

label=aarch64
# shellcheck source=scripts/aarch64-common.sh
source "$repo/scripts/aarch64-common.sh"

# --- 1. what it needs ---------------------------------------------------------------------------
aarch64_decide "${aarch64_debian_packages[@]}" || exit 1
if ((dry_run)); then
    trap - ERR
    exit 0
fi
case $aarch64_plan in
    skip) trap - ERR; exit 0 ;;
    install) install_packages "${aarch64_debian_packages[@]}" ;;
esac

# The chosen toolchain for the whole script (Debian's: cargo-clippy included, /usr/bin first);
# the plain qemu-aarch64 runs the test binaries (`qemu-aarch64 -L <sysroot>` hangs as soon as a
# program starts a thread).
export "${aarch64_toolchain[@]}"
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER=qemu-aarch64
# QEMU's CPU model, named rather than left to QEMU's default: `max` has FEAT_BF16 (Armv8.6).
export QEMU_CPU=max
# Neither CSTR_ISA nor a thread count from the caller: every level runs, on both cores.
unset CSTR_ISA
cargo --version
rustc --version

# --- 2. one build -------------------------------------------------------------------------------
# One cargo invocation for everything: a `cargo test -p <one crate>` later would resolve the
# shared dependencies' features for that crate alone and compile gemm and its kin again. The
# test binaries run straight from the list this build prints.
begin "cross-build (kernels, core, CLI; tests included; no burn)"
binaries="$target_dir/test-binaries.tsv"
mkdir -p "$target_dir"
cargo test "${cargo_args[@]}" "${crates[@]}" --no-run --message-format=json-render-diagnostics |
    python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["profile"]["test"]:
        package = m["package_id"].split("#")[0].rsplit("/", 1)[-1]
        print(package, m["target"]["name"], m["executable"], sep="\t")
' >"$binaries"
cat "$binaries"
cli="$target_dir/$triple/release/cstr-cli"
# ELF e_machine 0xb7 is aarch64.
[[ $(od -An -j18 -N2 -tx2 "$cli" | tr -d ' ') == 00b7 ]] || { echo "$cli is not an aarch64 executable" >&2; false; }

# --- 3. under QEMU ------------------------------------------------------------------------------
# `run_tests <package dir> <test target> [args]`: that test binary under QEMU, from its package's
# folder (as cargo runs it).
run_tests() {
    local package="$1" name="$2"
    shift 2
    local binary
    binary="$(awk -F'\t' -v p="$package" -v n="$name" '$1 ~ "^"p"([@#]|$)" && $2 == n {print $3}' "$binaries")"
    [[ -n $binary && $(wc -l <<<"$binary") == 1 ]] || { echo "no single test binary $package/$name" >&2; false; }
    echo "-- $package $name: qemu-aarch64 ${binary#"$repo"/} $*"
    (cd "$repo/crates/$package" && qemu-aarch64 "$binary" "$@")
}

begin "kernel tests under QEMU (every aarch64 level)"
run_tests cstr-kernels cstr_kernels

begin "core tests under QEMU (unit tests, golden sets at neon, the fixture at portable and in bf16, weights, converter)"
if [[ ! -d "$repo/../shared/golden" ]]; then
    echo "note: $repo/../shared/golden not found: the golden sets there are skipped, the committed fixture runs"
fi
for test in cstr_core golden weights convert; do
    CSTR_GOLDEN_FIXTURE_ONLY_AT=portable,neon-bf16 run_tests cstr-core "$test"
done

begin "cstr-cli under QEMU (predict writes its three files, info, --isa)"
out="$target_dir/cli-out"
rm -rf "$out" && mkdir -p "$out"
qemu-aarch64 "$cli" predict --weights "$fixture/weights.safetensors" "$fixture/left.png" "$fixture/right.png" \
    --disparity "$out/disp.pfm" --occlusion "$out/occ.png" --color "$out/color.png"
for file in disp.pfm occ.png color.png; do
    [[ -s "$out/$file" ]] || { echo "cstr-cli predict did not write $out/$file" >&2; false; }
    echo "written: $out/$file ($(stat -c %s "$out/$file") bytes)"
done
# The disparity against the float64 reference, at the CLI tests' bar (max |Δ| ≤ 1e-5 × max |ref|).
python3 - "$out/disp.pfm" "$fixture/io.safetensors" <<'PY'
import array, json, struct, sys
def pfm(path):  # grey PFM: header lines, then float32 rows bottom-up (little-endian if scale < 0)
    _, size, scale, data = open(path, "rb").read().split(b"\n", 3)
    w, h = map(int, size.split())
    a = array.array("f", data[: 4 * w * h])
    if float(scale) > 0:
        a.byteswap()
    return [v for r in reversed(range(h)) for v in a[r * w : (r + 1) * w]]
def tensor(path, key):  # safetensors: u64 header length, JSON header, raw little-endian data
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    start, end = json.loads(b[8 : 8 + n])[key]["data_offsets"]
    return array.array("f", b[8 + n + start : 8 + n + end])
got, want = pfm(sys.argv[1]), tensor(sys.argv[2], "disp_pred_f64")
assert len(got) == len(want), f"disparity has {len(got)} values, the reference {len(want)}"
diff, scale = max(abs(g - w) for g, w in zip(got, want)), max(abs(w) for w in want)
print(f"disparity against the reference: max|Δ| {diff:.3e}, max|ref| {scale:.3e}, ratio {diff / scale:.2e}")
sys.exit(0 if diff <= 1e-5 * scale else "disparity is over the 1e-5 bar")
PY
info="$(qemu-aarch64 "$cli" info "$fixture/weights.safetensors")"
echo "$info"
grep -qx 'isa detected:     neon' <<<"$info" || { echo "info does not show the neon level" >&2; false; }
grep -qx 'isa in use:       neon' <<<"$info" || { echo "info does not run at the neon level" >&2; false; }
# The NEON-BF16 kernels' tests above ran rather than skipped: QEMU's CPU has FEAT_BF16.
grep -q '^bf16 dot product: neon-bf16' <<<"$info" || { echo "info does not show the neon-bf16 dot product" >&2; false; }
status=0
refusal="$(qemu-aarch64 "$cli" info "$fixture/weights.safetensors" --isa avx2 2>&1)" || status=$?
echo "--isa avx2: exit $status: $refusal"
[[ $status == 2 && $refusal == *"avx2 needs an x86-64 CPU"* ]] || { echo "--isa avx2 must exit 2 naming x86-64" >&2; false; }
# The CLI's own tests of the levels (CSTR_ISA caps, `info`, refusals); the test binary starts
# cstr-cli through QEMU. Its test of every level against the float64 reference is left out
# here: the golden sets above run every aarch64 level, the predict above checks the CLI's
# output, and under QEMU each of its forward passes costs a minute or more.
CSTR_CLI_RUNNER=qemu-aarch64 run_tests cstr-cli isa --skip every_level_this_cpu_has_reproduces_the_reference

# --- 4. without FEAT_BF16 -------------------------------------------------------------------------
begin "cstr-cli under QEMU -cpu cortex-a72 (no FEAT_BF16: bf16 refused, no emulation)"
info="$(QEMU_CPU=cortex-a72 qemu-aarch64 "$cli" info "$fixture/weights.safetensors")"
grep '^bf16 dot product:' <<<"$info"
grep -q '^bf16 dot product: none' <<<"$info" || { echo "info on cortex-a72 must show no bf16 dot product" >&2; false; }
status=0
refusal="$(QEMU_CPU=cortex-a72 qemu-aarch64 "$cli" predict --precision bf16 --weights "$fixture/weights.safetensors" \
    "$fixture/left.png" "$fixture/right.png" --disparity "$out/a72-bf16.pfm" 2>&1)" || status=$?
echo "--precision bf16 on cortex-a72: exit $status: $refusal"
[[ $status == 2 && $refusal == *FEAT_BF16* ]] || { echo "--precision bf16 without FEAT_BF16 must exit 2 naming FEAT_BF16" >&2; false; }
[[ ! -e $out/a72-bf16.pfm ]] || { echo "the refused predict wrote $out/a72-bf16.pfm" >&2; false; }

# --- 5. clippy ----------------------------------------------------------------------------------
begin "clippy -D warnings for aarch64"
cargo clippy "${cargo_args[@]}" "${crates[@]}" --all-targets -- -D warnings

finish
