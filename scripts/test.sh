#!/usr/bin/env bash
# The whole test suite: Rust crates (golden parity on both backends, formats, CLI), the
# benchmarks' build, and the Python wheel in a fresh venv. Run from anywhere.
set -euo pipefail
cd "$(dirname "$0")/.."

# Release mode: the model's forward pass is far too slow unoptimised.
cargo test --release --locked
cargo bench --locked --no-run
if [ -f scripts/python-test.sh ]; then
    bash scripts/python-test.sh
fi
# The CLI, the tests, the benches and the wheel must have shared one compiled burn.
bash scripts/check-one-build.sh
