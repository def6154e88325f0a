#!/usr/bin/env bash
# The burn engine on burn's wgpu device, on Mesa's software Vulkan driver (llvmpipe), against
# the committed golden fixture (crates/cstr-core/tests/wgpu.rs), then `cstr-cli predict
# --backend wgpu` on the same fixture. Installs the driver where it is missing (Debian/Ubuntu,
# as root) and fails, saying why, where it cannot: a missing driver is an error, never a skip.
#
# Builds into its own target folder (default <repo>/target-wgpu): the wgpu feature changes
# burn's features, so building it into target/ would leave a second burn-core there
# (scripts/check-one-build.sh).
# Env: CSTR_WGPU_TARGET_DIR  the cargo target folder for the wgpu build
#      CSTR_WGPU_RUNS        how many times to run the test (default 1)
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
export CARGO_TARGET_DIR="${CSTR_WGPU_TARGET_DIR:-$repo/target-wgpu}"
runs="${CSTR_WGPU_RUNS:-1}"

fail() {
    echo "test-wgpu: $*" >&2
    exit 1
}

icds=(/usr/share/vulkan/icd.d/lvp_icd*.json)
if [[ ! -e "${icds[0]}" ]]; then
    [[ $(id -u) -eq 0 ]] || fail "Mesa's software Vulkan driver is missing and this is not root: apt-get install mesa-vulkan-drivers"
    command -v apt-get >/dev/null || fail "Mesa's software Vulkan driver is missing and there is no apt-get to install it"
    apt-get update && apt-get install -y mesa-vulkan-drivers
    icds=(/usr/share/vulkan/icd.d/lvp_icd*.json)
fi
[[ -e "${icds[0]}" ]] || fail "no /usr/share/vulkan/icd.d/lvp_icd*.json after installing mesa-vulkan-drivers"
ldconfig -p | grep -q 'libvulkan\.so\.1' || fail "no Vulkan loader (libvulkan.so.1): apt-get install libvulkan1"
# Only llvmpipe: the loader then offers no other adapter, whatever else the machine has.
export VK_DRIVER_FILES="${icds[0]}" VK_ICD_FILENAMES="${icds[0]}"
echo "== Vulkan driver: ${icds[0]}; cargo target: $CARGO_TARGET_DIR"

cargo test --release --locked -p cstr-core --features wgpu --test wgpu --no-run
for run in $(seq 1 "$runs"); do
    echo "== wgpu test, run $run of $runs"
    start=$EPOCHREALTIME
    cargo test --release --locked -p cstr-core --features wgpu --test wgpu -- --nocapture
    awk -v a="$start" -v b="$EPOCHREALTIME" -v r="$run" 'BEGIN { printf "== run %d: %.1f s\n", r, b - a }'
done

echo "== cstr-cli predict --backend wgpu on the committed fixture"
cargo build --release --locked -p cstr-cli --features wgpu
fixture=crates/cstr-core/tests/fixtures/syn-136x212-L2
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
"$CARGO_TARGET_DIR/release/cstr-cli" predict --backend wgpu --weights "$fixture/weights.safetensors" \
    "$fixture/left.png" "$fixture/right.png" \
    --disparity "$out/disparity.pfm" --occlusion "$out/occlusion.png" --color "$out/disparity_color.png"
for file in disparity.pfm occlusion.png disparity_color.png; do
    [[ -s "$out/$file" ]] || fail "cstr-cli predict --backend wgpu wrote no $file"
done
echo "== cstr-cli wrote disparity.pfm, occlusion.png and disparity_color.png"
