#!/usr/bin/env bash
# Memory safety of the kernels, checked with AddressSanitizer: the kernel crate's tests (every
# kernel against its naive twin, at every instruction-set level this CPU has) and the native
# engine's predict over random image sizes (tests/sizes.rs: 1 px up to 300, odd and prime
# widths, every level), built with `-Zsanitizer=address` on the nightly toolchain.
# ASan aborts on the first bad access, so any report fails this script; so does a missing
# toolchain. Instrumented are the crates with this project's unsafe code and its callers
# (cstr-kernels, cstr-core, their test binaries, which link the ASan runtime); the
# dependencies are built plain (`-Cunsafe-allow-abi-mismatch=sanitizer` lets the two mix).
# Instrumenting every dependency too, burn included, did not finish compiling in 95 minutes on
# the 2-core machine; this way the whole script took about 50 minutes there from scratch (a
# second, nightly build of every dependency), which is why it is not part of CI.
# CSTR_ASAN_TARGET overrides the build folder (default target/asan).
set -euo pipefail
cd "$(dirname "$0")/.."

fail() {
    echo "sanitize.sh: $*" >&2
    exit 1
}

rustc +nightly --version >/dev/null 2>&1 || fail "needs the nightly toolchain (rustup toolchain install nightly)"
host=$(rustc +nightly -vV | sed -n 's/^host: //p')
case "$host" in
    x86_64-unknown-linux-gnu | aarch64-unknown-linux-gnu | x86_64-apple-darwin | aarch64-apple-darwin) ;;
    *) fail "AddressSanitizer is not supported on $host" ;;
esac

# Per-package flags (nightly's profile rustflags) instrument the project's crates only;
# --target keeps build scripts and proc macros uninstrumented; a separate folder keeps the
# normal build untouched.
asan='["-Zsanitizer=address", "-Cunsafe-allow-abi-mismatch=sanitizer"]'
export CARGO_TARGET_DIR="${CSTR_ASAN_TARGET:-target/asan}"
# Abort (non-zero exit) on the first error, leaks included.
export ASAN_OPTIONS="abort_on_error=1:detect_leaks=1:halt_on_error=1"
args=(+nightly -Zprofile-rustflags
    --config "profile.release.package.cstr-kernels.rustflags=$asan"
    --config "profile.release.package.cstr-core.rustflags=$asan"
    test --release --locked --target "$host")

echo "== kernel tests under AddressSanitizer ($host)"
cargo "${args[@]}" -p cstr-kernels --lib
echo "== predict over random sizes at every level under AddressSanitizer"
cargo "${args[@]}" --test sizes -- --nocapture

# The instrumented binaries must exist and carry the ASan runtime, or the runs above proved
# nothing (a flag dropped on the way would still pass).
binary=$(find "$CARGO_TARGET_DIR/$host/release/deps" -maxdepth 1 -type f -executable -name 'sizes-*' | head -1)
[ -n "$binary" ] || fail "no instrumented sizes test binary under $CARGO_TARGET_DIR"
grep -q __asan_init "$binary" || fail "$binary is not instrumented (no __asan_init)"
# The runtime alone is not enough: the kernels' own code must carry the checks.
if command -v objdump >/dev/null; then
    sites=$(objdump -d --no-show-raw-insn "$binary" |
        awk '/^[0-9a-f]+ <.*>:$/ { fn = $2 } /call.*__asan_report/ && fn ~ /cstr_kernels/ { n++ } END { print n + 0 }')
    [ "$sites" -gt 0 ] || fail "$binary: no ASan checks inside cstr_kernels functions"
    echo "sanitize.sh: $sites ASan checks inside cstr_kernels functions of $(basename "$binary")"
fi
echo "sanitize.sh: clean (kernel tests and predict over random sizes, every level, under ASan)"
