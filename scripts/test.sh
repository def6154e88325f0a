#!/usr/bin/env bash
# The whole test suite: formatting, the Rust crates (golden parity on every engine and at the
# instruction-set levels this CPU has, formats, CLI, the README's Rust examples), the benchmarks'
# build, the wheel (on the tests' build; auditwheel) with its ray extra in a fresh venv (Ray
# tests on a local cluster), every command block of the README, the sdist installed from
# source, one compiled burn per build folder, aarch64 under QEMU (scripts/test-aarch64.sh), clippy.
# Run from anywhere.
set -euo pipefail
cd "$(dirname "$0")/.."

# Formatting first: it costs nothing.
cargo fmt --all --check
# Release mode: the model's forward pass is far too slow unoptimised. The golden tests run the
# native engine at every instruction-set level this CPU has, and each burn engine, in one binary;
# the kernel tests run every kernel at every level against its naive twin.
cargo test --release --locked
cargo bench --locked --no-run
# Fuzzing (scripts/fuzz.sh, docs/reliability.md): every reader of untrusted bytes under libFuzzer
# and AddressSanitizer from the committed seeds, 10 s per target (9 targets): 110 s once built,
# after the cargo-fuzz install (89 CPU-s) and the ASan build (590 CPU-s): about 7.5 min on 2 busy
# cores (AMD EPYC Zen 5 class, shared: CPU time / 2, not a quiet wall time). Without nightly it
# skips with one line, except under CI.
bash scripts/fuzz.sh 10
if [ -f scripts/python-test.sh ]; then
    bash scripts/python-test.sh
fi
# The CLI, the tests, the benches, the wheel and the sdist must have shared one compiled burn
# (a manylinux wheel, CSTR_WHEEL=manylinux_2_28, has its own build folder, with one of its own).
bash scripts/check-one-build.sh
# aarch64: the native engine (kernels, core, CLI; without burn) cross-built once and run under
# QEMU at every aarch64 level (portable, neon): kernel tests, golden sets (every set at neon,
# the committed fixture at portable), `cstr-cli predict`,
# then clippy for aarch64. With rustup's aarch64 target (and a cross gcc and qemu-aarch64) or
# Debian's cross packages where installed; else skipped with one line, nothing installed unasked;
# under CI=true (or CSTR_AARCH64=install) it installs Debian's where missing. Its decision is
# tested first, for every case, without installing or building anything.
bash scripts/test-aarch64-decision.sh
bash scripts/test-aarch64.sh
# Clippy with warnings as errors, in the release profile so that it reuses the build scripts and
# proc-macros the tests compiled.
cargo clippy --release --locked --workspace --all-targets -- -D warnings
