#!/usr/bin/env bash
# The burn engine on burn's wgpu device, on Mesa's software Vulkan driver (llvmpipe), against
# the committed golden fixture. Installs the driver where it is missing (Debian/Ubuntu, root).
# Not part of CI: compiling burn's wgpu backend is slow on a 2-core machine.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! compgen -G "/usr/share/vulkan/icd.d/lvp_icd*.json" >/dev/null; then
    apt-get update && apt-get install -y mesa-vulkan-drivers
fi
time cargo test --release -p cstr-core --features wgpu --test wgpu -- --nocapture
