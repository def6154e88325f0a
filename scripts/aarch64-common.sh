# Shared by scripts/test-aarch64.sh and scripts/test-wheel-aarch64.sh (sourced, not run): the
# step timings and failure line, the installation of Debian packages for the arm64 cross-build
# (multiarch arm64 added where missing; only what is missing installed, named first), and the
# environment that picks Debian's Rust toolchain.
# The sourcing script sets `label` (what its step headings start with) before sourcing this.

step=setup
timings=()
started=$SECONDS
step_started=$SECONDS
# With `set -E` the trap runs in subshells too: only the script's own shell prints the line.
trap 'failed_with=$?; if ((BASH_SUBSHELL == 0)); then echo "$(basename "$0"): FAILED in step \"$step\" (exit $failed_with)" >&2; fi' ERR

# `begin <step>`: ends the step that ran (its time kept for the summary) and starts the next.
begin() {
    timings+=("$step: $((SECONDS - step_started)) s")
    step="$1"
    step_started=$SECONDS
    echo "== $label: $step"
}

# `finish`: the summary line and every step's time.
finish() {
    begin done
    trap - ERR
    echo "== $label: passed in $((SECONDS - started)) s${1:+ ($1)}"
    printf '   %s\n' "${timings[@]}"
}

as_root() { if [[ $(id -u) == 0 ]]; then "$@"; else sudo "$@"; fi; }
installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q 'install ok installed'; }

# Debian's cargo, rustc and rustdoc come first (they have the arm64 std; rustup's have not), and
# the cross linker: `export "${debian_toolchain[@]}"` for a whole script, `env
# "${debian_toolchain[@]}" <command>` for one command.
debian_toolchain=("PATH=/usr/bin:$PATH" RUSTC=/usr/bin/rustc RUSTDOC=/usr/bin/rustdoc CARGO=/usr/bin/cargo
    CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc)

# `install_packages <package>...`, the first step: the arm64 architecture and the packages that
# are missing.
install_packages() {
    step=install
    echo "== $label: $step"
    command -v dpkg >/dev/null || { echo "$(basename "$0"): needs a Debian/Ubuntu machine (dpkg, apt-get)" >&2; exit 1; }
    local need_update=0 package missing=()
    if ! dpkg --print-foreign-architectures | grep -qx arm64; then
        echo "adding the arm64 architecture (dpkg --add-architecture arm64)"
        as_root dpkg --add-architecture arm64
        need_update=1
    fi
    for package in "$@"; do
        if installed "$package"; then echo "already installed: $package"; else missing+=("$package"); fi
    done
    if ((${#missing[@]})); then
        echo "installing: ${missing[*]}"
        need_update=1
    fi
    if ((need_update)); then
        as_root apt-get update
    fi
    if ((${#missing[@]})); then
        as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "${missing[@]}"
    fi
}
