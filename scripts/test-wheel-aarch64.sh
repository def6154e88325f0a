#!/usr/bin/env bash
# The cstr_rs wheel for aarch64 Linux, cross-built on an x86-64 Debian 12 machine and tested
# under QEMU: what a user of an ARM board (Graviton, Ampere, Jetson, Raspberry Pi 5) installs.
#   1. installs what it needs (Debian 12: multiarch arm64, Debian's newer rustc with the arm64
#      std, the cross linker, qemu-user, and Debian's arm64 libpython3.11), saying what it installs;
#   2. builds an aarch64 `python3.11` for QEMU: Debian's arm64 libpython behind a small main
#      that reports a wrapper (`qemu-aarch64 <it>`) as sys.executable, so that the tests'
#      subprocesses go through QEMU too (no binfmt_misc needed);
#   3. cross-builds the wheel with maturin (release, the burn engine included, as on x86-64; 22
#      minutes on 2 cores the first time, in a cargo target folder of its own that also holds
#      this script's other files) and checks that it is an abi3 manylinux aarch64 wheel whose
#      extension is an aarch64 ELF;
#   4. installs it with numpy and pytest for aarch64 CPython 3.11 into a folder (`pip install
#      --target --platform`), and runs the Python test suite under QEMU, except the Ray tests
#      (Ray is not run under QEMU).
# Not part of scripts/test.sh (CI): the burn cross-build alone is a quarter of an hour. Any
# failure stops it with a non-zero exit. QEMU time says nothing about ARM speed.
#
# Usage: scripts/test-wheel-aarch64.sh [pytest args...]
# Env:   CSTR_AARCH64_WHEEL_DIR  its build folder (default: <repo>/target/aarch64-wheel)
set -Eeuo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"

triple=aarch64-unknown-linux-gnu
work="${CSTR_AARCH64_WHEEL_DIR:-$repo/target/aarch64-wheel}"
# Debian 12's Python: its arm64 libpython is what runs under QEMU.
py_version=3.11

label="aarch64 wheel"
# shellcheck source=scripts/aarch64-common.sh
source "$repo/scripts/aarch64-common.sh"

# --- 1. what it needs ---------------------------------------------------------------------------
packages=(rustc-web cargo-web libstd-rust-web-dev:arm64 gcc-aarch64-linux-gnu libc6-dev-arm64-cross
    qemu-user "libpython$py_version:arm64" "libpython$py_version-dev:arm64")
install_packages "${packages[@]}"
pyconfig="/usr/include/aarch64-linux-gnu/python$py_version/pyconfig.h"
[[ -f $pyconfig ]] || { echo "no $pyconfig: is this Debian 12 (Python $py_version)?" >&2; false; }

# --- 2. an aarch64 python for QEMU --------------------------------------------------------------
begin "aarch64 python$py_version for QEMU"
qemu_python="$work/qemu-python"
mkdir -p "$qemu_python"
cat >"$qemu_python/main.c" <<'EOF'
/* python3 for QEMU user mode: libpython's main, with sys.executable taken from
 * $CSTR_QEMU_PYTHON (a wrapper that starts this binary under qemu-aarch64), so that the
 * subprocesses a program starts with sys.executable run under QEMU too. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdlib.h>

int main(int argc, char **argv) {
    PyConfig config;
    PyConfig_InitPythonConfig(&config);
    PyStatus status = PyConfig_SetBytesArgv(&config, argc, argv);
    const char *executable = getenv("CSTR_QEMU_PYTHON");
    if (!PyStatus_Exception(status) && executable != NULL) {
        status = PyConfig_SetBytesString(&config, &config.executable, executable);
    }
    if (!PyStatus_Exception(status)) {
        status = Py_InitializeFromConfig(&config);
    }
    PyConfig_Clear(&config);
    if (PyStatus_Exception(status)) {
        Py_ExitStatusException(status);
    }
    return Py_RunMain();
}
EOF
aarch64-linux-gnu-gcc -O2 -I"/usr/include/python$py_version" -I"$(dirname "$pyconfig")" \
    "$qemu_python/main.c" -o "$qemu_python/python.elf" -L/usr/lib/aarch64-linux-gnu \
    "-l:libpython$py_version.so.1.0"
python_wrapper="$qemu_python/python"
printf '#!/bin/sh\nexec qemu-aarch64 "%s" "$@"\n' "$qemu_python/python.elf" >"$python_wrapper"
chmod +x "$python_wrapper"
export CSTR_QEMU_PYTHON="$python_wrapper"
"$python_wrapper" -c 'import platform, sys
print(sys.version.split()[0], platform.machine(), sys.executable)
assert platform.machine() == "aarch64", platform.machine()'

# --- 3. the wheel -------------------------------------------------------------------------------
begin "cross-build the wheel (maturin, release, burn included)"
build_venv="$work/build-venv"
rm -rf "$build_venv"
python3 -m venv "$build_venv"
"$build_venv/bin/python" -m pip install --quiet --disable-pip-version-check "maturin>=1.9,<2"
wheels="$work/wheels"
rm -rf "$wheels"
# Debian's toolchain for this command only (the host's python and pip stay first on the PATH).
env "${debian_toolchain[@]}" CARGO_TARGET_DIR="$work" \
    "$build_venv/bin/maturin" build --release --locked --target "$triple" -m crates/cstr-py/Cargo.toml -o "$wheels"
shopt -s nullglob
built=("$wheels"/cstr_rs-*.whl)
[[ ${#built[@]} == 1 ]] || { echo "expected one cstr_rs wheel in $wheels, found ${#built[@]}" >&2; false; }
wheel="${built[0]}"
echo "built: $(basename "$wheel")"
[[ $(basename "$wheel") == cstr_rs-*-cp39-abi3-manylinux_2_*_aarch64.whl ]] ||
    { echo "not an abi3 manylinux aarch64 wheel: $(basename "$wheel")" >&2; false; }
python3 - "$wheel" <<'PY'
import sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as wheel:
    [ext] = [n for n in wheel.namelist() if n.endswith(".so")]
    head = wheel.read(ext)[:20]
# ELF, 64-bit, little-endian, e_machine 0xb7 (aarch64)
assert head[:4] == b"\x7fELF" and head[4] == 2 and head[5] == 1 and head[18:20] == b"\xb7\x00", (ext, head)
print(f"{ext}: an aarch64 ELF shared object")
PY

# --- 4. installed and tested under QEMU ---------------------------------------------------------
begin "install for aarch64 CPython $py_version (numpy, pytest, the wheel)"
site="$work/site"
rm -rf "$site"
# The platforms QEMU runs: Debian's arm64 glibc (2.36 on Debian 12) and every older manylinux
# (pip takes an explicit --platform literally, without the older tags it implies).
glibc_minor="$(dpkg-query -W -f='${Version}' libc6:arm64 | sed -n 's/^2\.\([0-9]*\).*/\1/p')"
platforms=(--platform manylinux2014_aarch64)
for minor in $(seq 17 "$glibc_minor"); do platforms+=(--platform "manylinux_2_${minor}_aarch64"); done
PIP_ROOT_USER_ACTION=ignore python3 -m pip install --quiet --disable-pip-version-check --target "$site" --only-binary=:all: \
    "${platforms[@]}" --python-version "$py_version" --implementation cp numpy pytest "$wheel"

begin "pytest under QEMU (all but the Ray tests)"
# From outside the source tree, so that `import cstr_rs` is the installed wheel.
(cd "$site" && PYTHONPATH="$site" "$python_wrapper" - <<'PY'
import platform, cstr_rs
assert platform.machine() == "aarch64"
assert cstr_rs.__file__.startswith(__import__("os").getcwd()), cstr_rs.__file__
print("cstr_rs", cstr_rs.__version__, "levels", cstr_rs.isa_levels())
assert cstr_rs.isa_levels()[-1] == "neon", cstr_rs.isa_levels()
PY
)
(cd "$site" && PYTHONPATH="$site" "$python_wrapper" -m pytest -q -rs -p no:cacheprovider \
    "$repo/crates/cstr-py/tests" --ignore="$repo/crates/cstr-py/tests/test_ray.py" "$@")

finish "$(basename "$wheel")"
