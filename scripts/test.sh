#!/usr/bin/env bash
# The whole test suite: formatting, the Rust crates (golden parity on every engine and at the
# instruction-set levels this CPU has, formats, CLI, the README's Rust examples), the benchmarks'
# build, the manylinux wheel (auditwheel) with its ray extra in a fresh venv (Ray tests on a
# local cluster), every command block of the README, the sdist installed from source, one
# compiled burn per build folder, clippy.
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
if [ -f scripts/python-test.sh ]; then
    bash scripts/python-test.sh
fi
# The CLI, the tests, the benches and the sdist must have shared one compiled burn (the
# manylinux wheel has its own build folder, with one of its own).
bash scripts/check-one-build.sh
# Other architectures compile the portable level only (every x86 kernel is cfg-gated): the kernel
# crate is checked for aarch64 where rustup has its standard library.
if rustup target list --installed 2>/dev/null | grep -qx aarch64-unknown-linux-gnu; then
    cargo clippy --locked --target aarch64-unknown-linux-gnu -p cstr-kernels --all-targets -- -D warnings
else
    echo "test.sh: no aarch64 standard library (rustup target add aarch64-unknown-linux-gnu): cross-check skipped"
fi
# Clippy with warnings as errors, in the release profile so that it reuses the build scripts and
# proc-macros the tests compiled.
cargo clippy --release --locked --workspace --all-targets -- -D warnings
