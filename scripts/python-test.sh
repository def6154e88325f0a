#!/usr/bin/env bash
# Builds the cstr_rs wheel as users get it, checks it, tests it in a fresh virtual environment,
# builds and installs the sdist, and runs every command block of the README.
#
# 1. The wheel. By default (CI, and the README's command) `maturin build --release` with the
#    host's toolchain, on the release build the tests made (only the binding crate compiles);
#    `auditwheel show` reports the platform tag it is consistent with. With
#    CSTR_WHEEL=manylinux_2_28 (before handing wheels to other machines) the portable wheel
#    instead: `maturin build --zig` links against zig's glibc 2.28 stubs (RHEL 8, Debian 10,
#    Ubuntu 20.04 and later), a second full build in a folder of its own (about 20 minutes on
#    2 cores), and `auditwheel show` must find it consistent with manylinux_2_28 or older.
# 2. That wheel, with its `ray` extra, in a fresh venv: the pytest suite (the Ray tests on a
#    local Ray cluster).
# 3. The README's shell and Python blocks (scripts/readme-test.py), in that venv.
# 4. `maturin sdist`, installed with `pip install` from source in another fresh venv: an import
#    and one prediction on the committed fixture.
#
# Usage: scripts/python-test.sh [pytest args...]
# Env:   CARGO_TARGET_DIR  shared cargo target (default: <repo>/target). The wheel and the sdist
#                          reuse the release build of the dependencies there; the zig build has
#                          its own folder there (<target>/x86_64-unknown-linux-gnu: maturin
#                          passes an explicit --target), reused from run to run.
#        CSTR_WHEEL        `native` (default) or `manylinux_2_28` (step 1)
#        PYTHON            interpreter for the venvs (default: python3)
#        KEEP_VENV=1       keep the test venv (<target>/cstr-py-venv) afterwards
#        SKIP_SDIST=1      leave out step 4
#        CSTR_CLI          the cstr-cli binary the Ray tests compare files with (default:
#                          $CARGO_TARGET_DIR/release/cstr-cli when built; else that test skips)
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"

target="${CARGO_TARGET_DIR:-$repo/target}"
# Each venv always at one path: pyo3's build script keys its cache on the interpreter path, so
# a new path each run would recompile pyo3 and the bindings.
build_venv="$target/cstr-py-build-venv"
venv="$target/cstr-py-venv"
sdist_venv="$target/cstr-py-sdist-venv"
cleanup() {
    rm -rf "$build_venv" "$sdist_venv"
    if [[ "${KEEP_VENV:-0}" == 1 ]]; then echo "venv kept at $venv"; else rm -rf "$venv"; fi
}
trap cleanup EXIT
pip_install() { "$1" -m pip install --quiet --disable-pip-version-check "${@:2}"; }
step_start=$SECONDS
step_done() { echo "== $1: $((SECONDS - step_start)) s"; step_start=$SECONDS; }

mkdir -p "$target"
rm -rf "$build_venv" "$venv" "$sdist_venv"
"${PYTHON:-python3}" -m venv "$build_venv"
bpy="$build_venv/bin/python"
wheel_kind="${CSTR_WHEEL:-native}"
case "$wheel_kind" in
    native) zig=() zig_package=() how="on the tests' build" ;;
    manylinux_2_28) zig=(--zig --compatibility manylinux_2_28) zig_package=(ziglang) how="zig, in a folder of its own" ;;
    *) echo "CSTR_WHEEL=$wheel_kind: expected native or manylinux_2_28" >&2; exit 2 ;;
esac
pip_install "$bpy" "maturin>=1.9,<2" auditwheel "${zig_package[@]}"

echo "== building the $wheel_kind wheel (release, $how)"
wheels="$repo/target/wheels"
mkdir -p "$wheels"
rm -f "$wheels"/cstr_rs-*.whl # exactly one wheel to install below
# maturin finds zig as `python3 -m ziglang` on PATH: the build venv's python3, which has it.
PATH="$build_venv/bin:$PATH" CARGO_TARGET_DIR="$target" "$build_venv/bin/maturin" build --release \
    "${zig[@]}" -m crates/cstr-py/Cargo.toml -o "$wheels" -i "$bpy"
shopt -s nullglob
built=("$wheels"/cstr_rs-*.whl)
if [[ ${#built[@]} -ne 1 ]]; then
    echo "expected one cstr_rs wheel in $wheels, found ${#built[@]}" >&2
    exit 1
fi
wheel="${built[0]}"
step_done "wheel built"

echo "== auditwheel show $(basename "$wheel")"
report="$("$build_venv/bin/auditwheel" show "$wheel")"
echo "$report"
# auditwheel names the oldest policy the wheel is consistent with; a library outside the
# policies, or a symbol too new, would make it a plain linux tag.
# (auditwheel wraps its lines: join them before matching.)
policy="$(tr -s ' \n' '  ' <<<"$report" \
    | grep -o 'consistent with the following platform tag: "manylinux_2_[0-9]*_x86_64"' \
    | grep -o '2_[0-9]*' | head -1 || true)"
echo "auditwheel: consistent with manylinux_${policy:-(none)}"
if [[ "$wheel_kind" == manylinux_2_28 ]]; then
    if [[ -z "$policy" || "${policy#2_}" -gt 28 ]]; then
        echo "auditwheel: the wheel is not manylinux_2_28 or older" >&2
        exit 1
    fi
    if [[ "$(basename "$wheel")" != *manylinux_2_28_x86_64*.whl ]]; then
        echo "the wheel is not tagged manylinux_2_28_x86_64: $(basename "$wheel")" >&2
        exit 1
    fi
fi
step_done "auditwheel"

echo "== fresh venv: $venv"
"${PYTHON:-python3}" -m venv "$venv"
py="$venv/bin/python"
pip_install "$py" numpy pytest
# With the `ray` extra, as a user installs it: the Ray tests run on a real local cluster.
pip_install "$py" "${wheel}[ray]"
step_done "wheel installed"

# The Ray tests compare their files with the CLI's, when it is built (scripts/test.sh builds it).
if [[ -z "${CSTR_CLI:-}" && -x "$target/release/cstr-cli" ]]; then
    export CSTR_CLI="$target/release/cstr-cli"
fi
# Ray: no usage statistics, nothing sent over the network.
export RAY_USAGE_STATS_ENABLED=0

echo "== pytest"
# Run from outside the source tree so that `import cstr_rs` is the installed wheel.
(cd "$venv" && "$py" -m pytest -q -p no:cacheprovider "$repo/crates/cstr-py/tests" "$@")
step_done "pytest"

echo "== the README's commands"
"$py" "$repo/scripts/readme-test.py"
step_done "README commands"

if [[ "${SKIP_SDIST:-0}" == 1 ]]; then
    echo "== sdist: skipped (SKIP_SDIST=1)"
    exit 0
fi
echo "== sdist, installed from source in a fresh venv"
sdists="$target/sdist"
rm -rf "$sdists"
"$build_venv/bin/maturin" sdist -m crates/cstr-py/Cargo.toml -o "$sdists"
sdist=("$sdists"/cstr_rs-*.tar.gz)
"${PYTHON:-python3}" -m venv "$sdist_venv"
# The target folder is shared, so that cargo reuses the release build of the dependencies
# (only the project's own crates compile, from the unpacked sdist).
CARGO_TARGET_DIR="$target" pip_install "$sdist_venv/bin/python" "${sdist[0]}"
# maturin leaves the wheel it built from the sdist in $CARGO_TARGET_DIR/wheels too (tagged
# linux_x86_64): remove it, so that the README's `pip install target/wheels/cstr_rs-*.whl`
# still finds the one wheel of step 1.
for other in "$target"/wheels/cstr_rs-*-linux_x86_64.whl; do
    [[ "$other" -ef "$wheel" ]] || rm -f "$other"
done
(cd "$sdist_venv" && "$sdist_venv/bin/python" - "$repo/crates/cstr-core/tests/fixtures/syn-136x212-L2" <<'EOF'
import json, struct, sys, warnings
import numpy as np
import cstr_rs

fixture = sys.argv[1]
assert cstr_rs.__file__.startswith(sys.prefix), f"cstr_rs from {cstr_rs.__file__}, not the sdist's install"
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    model = cstr_rs.Model(fixture + "/weights.safetensors")
assert any(issubclass(w.category, cstr_rs.RandomWeightsWarning) for w in caught), "no random-weights warning"
pred = model.predict(cstr_rs.read_image(fixture + "/left.png"), cstr_rs.read_image(fixture + "/right.png"))
assert pred.disparity.shape == (136, 212) and pred.occlusion.dtype.name == "float32"
# Against the official float64 reference of the fixture, at the project's bar.
data = open(fixture + "/io.safetensors", "rb").read()
(n,) = struct.unpack("<Q", data[:8])
info = json.loads(data[8 : 8 + n])["disp_pred_f64"]
start, end = info["data_offsets"]
ref = np.frombuffer(data[8 + n + start : 8 + n + end], {"F32": "<f4", "F64": "<f8"}[info["dtype"]]).reshape(136, 212)
assert np.abs(pred.disparity - ref).max() <= 1e-5 * np.abs(ref).max(), "disparity off the reference"
print(f"sdist: cstr_rs {cstr_rs.__version__} from source predicts {pred.disparity.shape}")
EOF
)
step_done "sdist built and installed"
