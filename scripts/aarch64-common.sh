# Shared by scripts/test-aarch64.sh and scripts/test-wheel-aarch64.sh (sourced, not run), and by
# the commands of docs/aarch64-evidence/ (`source scripts/aarch64-common.sh && aarch64_env`):
# which cross toolchain to use, or whether to skip (`aarch64_decide`, one line), the environment
# that picks it, the installation of Debian packages for the arm64 cross-build (only when asked:
# CI=true or CSTR_AARCH64=install), and the scripts' step timings and failure line.
# A sourcing script sets `label` (what its step headings start with) before sourcing this.

aarch64_triple=aarch64-unknown-linux-gnu

step=setup
timings=()
started=$SECONDS
step_started=$SECONDS
# With `set -E` the trap runs in subshells too: only the script's own shell prints the line. Only
# a script (which sets `label`) gets the trap, not a shell that sources this for `aarch64_env`.
if [[ -n ${label:-} ]]; then
    trap 'failed_with=$?; if ((BASH_SUBSHELL == 0)); then echo "$(basename "$0"): FAILED in step \"$step\" (exit $failed_with)" >&2; fi' ERR
fi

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

# Debian's cargo, rustc and rustdoc come first (they have the arm64 std, from
# libstd-rust-web-dev:arm64), and the cross linker: `export "${debian_toolchain[@]}"` for a whole
# script, `env "${debian_toolchain[@]}" <command>` for one command.
debian_toolchain=("PATH=/usr/bin:$PATH" RUSTC=/usr/bin/rustc RUSTDOC=/usr/bin/rustdoc CARGO=/usr/bin/cargo
    CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc)
# Debian 12's packages for the native engine's cross-build, its clippy and its QEMU runs.
aarch64_debian_packages=(rustc-web cargo-web rust-web-clippy libstd-rust-web-dev:arm64 gcc-aarch64-linux-gnu
    libc6-dev-arm64-cross qemu-user)

# `aarch64_decide [Debian package]...`: which cross toolchain the aarch64 step uses, or whether it
# is skipped. It only looks (rustup target list, command -v, dpkg-query): it installs, builds and
# changes nothing. It prints its decision as one line, `== <label>: <plan>: <why>` (a failure on
# stderr), keeps the plan in `aarch64_plan` and the environment that selects the toolchain in
# `aarch64_toolchain` (`export "${aarch64_toolchain[@]}"`). The plans, first that applies:
#   rustup   rustup's aarch64-unknown-linux-gnu target is installed, the cross linker
#            (aarch64-linux-gnu-gcc, or $CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER) finds an
#            aarch64 C library, and qemu-aarch64 is on PATH;
#   debian   Debian's packages (the arguments; default aarch64_debian_packages) are all installed;
#   install  neither, and the caller asked for the step: CI=true (where it is required) or
#            CSTR_AARCH64=install. Debian's missing packages (and the arm64 architecture) are to be
#            installed by `install_packages`, as root or through sudo;
#   skip     (printed `skipped`) neither, and nobody asked (the default, CSTR_AARCH64=auto), or
#            CSTR_AARCH64=skip: the line says what is missing and how to run the step; returns 0;
#   fail     the step must run and cannot (CI=true or CSTR_AARCH64=install without dpkg and
#            apt-get, or without root or sudo; CI=true with CSTR_AARCH64=skip), or a misspelt
#            setting: returns 1.
# CSTR_AARCH64_TOOLCHAIN=rustup or debian considers that toolchain only (the evidence pages'
# counts were taken with Debian's rustc; rustup's may compile a loop differently).
aarch64_decide() {
    local packages=("$@") mode=${CSTR_AARCH64:-auto} only=${CSTR_AARCH64_TOOLCHAIN:-} asked
    local linker=${CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER:-aarch64-linux-gnu-gcc}
    ((${#packages[@]})) || packages=("${aarch64_debian_packages[@]}")
    aarch64_plan=fail
    aarch64_toolchain=()
    case $mode in
        auto | install | skip) ;;
        *) _aarch64_say fail "CSTR_AARCH64=$mode: expected auto, install or skip"; return 1 ;;
    esac
    case $only in
        "" | rustup | debian) ;;
        *) _aarch64_say fail "CSTR_AARCH64_TOOLCHAIN=$only: expected rustup or debian"; return 1 ;;
    esac
    asked="CSTR_AARCH64=install"
    if [[ ${CI:-} == true || ${CI:-} == 1 ]]; then
        if [[ $mode == skip ]]; then
            _aarch64_say fail "CI=$CI: the aarch64 step is required there; CSTR_AARCH64=skip is refused"
            return 1
        fi
        mode=install asked="CI=$CI (the step is required)"
    fi
    if [[ $mode == skip ]]; then
        _aarch64_say skip "CSTR_AARCH64=skip; bash scripts/test-aarch64.sh runs it"
        return 0
    fi

    local rustup_lacks="" debian_lacks="" needs=()
    if [[ $only != debian ]]; then
        rustup_lacks="$(_aarch64_rustup_lacks "$linker")"
        if [[ -z $rustup_lacks ]]; then
            aarch64_toolchain=("CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=$linker")
            _aarch64_say rustup "rustup's $aarch64_triple target, linker $linker, qemu-aarch64"
            return 0
        fi
        needs+=("rustup's $aarch64_triple target with $linker and qemu-aarch64 on PATH (lacking: $rustup_lacks)")
    fi
    if [[ $only != rustup ]]; then
        debian_lacks="$(_aarch64_debian_lacks "${packages[@]}")"
        if [[ -z $debian_lacks ]]; then
            aarch64_toolchain=("${debian_toolchain[@]}")
            _aarch64_say debian "Debian's cross packages, all installed (${packages[*]})"
            return 0
        fi
        needs+=("Debian 12's cross packages (lacking: $debian_lacks)")
    fi

    local needed
    needed="$(printf '%s, or ' "${needs[@]}")"
    needed="${needed%, or }"
    if [[ $mode == install ]]; then
        local cannot
        cannot="$(_aarch64_cannot_install)"
        if [[ $only == rustup ]]; then
            cannot="CSTR_AARCH64_TOOLCHAIN=rustup, and only Debian's packages are installed by this script"
        fi
        if [[ -n $cannot ]]; then
            _aarch64_say fail "$asked: needs $needed; Debian's cannot be installed here: $cannot"
            return 1
        fi
        aarch64_toolchain=("${debian_toolchain[@]}")
        _aarch64_say install "$asked: installing what Debian's cross build lacks: $debian_lacks"
        return 0
    fi
    _aarch64_say skip "needs $needed; CSTR_AARCH64=install bash scripts/test-aarch64.sh installs Debian's (as root or with sudo; docs/aarch64.md)"
}

# `aarch64_env`: for a shell that runs docs/aarch64-evidence/'s commands by hand. Decides as
# `aarch64_decide` does, never installing (CI and CSTR_AARCH64 are ignored here), and exports the
# chosen toolchain's environment and the QEMU runner; returns 1 with the line that says what is
# missing when no toolchain is ready.
aarch64_env() {
    local CI="" CSTR_AARCH64=auto
    aarch64_decide && [[ $aarch64_plan != skip ]] || return 1
    export "${aarch64_toolchain[@]}" CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER=qemu-aarch64
}

# `_aarch64_say <plan> <why>`: keeps the plan and prints the decision line (`skipped` for skip).
_aarch64_say() {
    aarch64_plan="$1"
    if [[ $1 == fail ]]; then
        echo "== ${label:-aarch64}: fail: $2" >&2
    else
        echo "== ${label:-aarch64}: ${1/#skip/skipped}: $2"
    fi
}

# What rustup's route lacks here, comma-separated (empty: nothing).
_aarch64_rustup_lacks() {
    local linker="$1" lacks=()
    if ! command -v rustup >/dev/null; then
        lacks+=("rustup")
    elif ! grep -qx "$aarch64_triple" <<<"$(rustup target list --installed 2>/dev/null)"; then
        lacks+=("the target: rustup target add $aarch64_triple")
    fi
    if ! command -v "$linker" >/dev/null; then
        lacks+=("$linker")
    elif [[ $("$linker" -print-file-name=libc.so 2>/dev/null) != /* ]]; then
        # gcc prints the bare name when it finds no such file: no aarch64 libc to link against.
        lacks+=("an aarch64 C library for $linker")
    fi
    command -v qemu-aarch64 >/dev/null || lacks+=("qemu-aarch64")
    _aarch64_join "${lacks[@]}"
}

# What Debian's route lacks here, comma-separated (empty: nothing).
_aarch64_debian_lacks() {
    if ! command -v dpkg-query >/dev/null || ! command -v dpkg >/dev/null; then
        echo "dpkg: not a Debian or Ubuntu system"
        return
    fi
    local lacks=() package
    grep -qx arm64 <<<"$(dpkg --print-foreign-architectures 2>/dev/null)" || lacks+=("the arm64 architecture")
    for package in "$@"; do
        installed "$package" || lacks+=("$package")
    done
    _aarch64_join "${lacks[@]}"
}

# Why Debian's packages cannot be installed here (empty: they can).
_aarch64_cannot_install() {
    local cannot=()
    command -v dpkg >/dev/null && command -v apt-get >/dev/null || cannot+=("no dpkg and apt-get")
    [[ $(id -u) == 0 ]] || command -v sudo >/dev/null || cannot+=("not root, and no sudo")
    _aarch64_join "${cannot[@]}"
}

_aarch64_join() {
    local joined
    joined="$(printf '%s, ' "$@")"
    echo "${joined%, }"
}

# `install_packages <package>...`, the first step: the arm64 architecture and the packages that
# are missing. Only where asked: test-aarch64.sh calls it for `aarch64_decide`'s plan `install`
# (CI=true or CSTR_AARCH64=install); test-wheel-aarch64.sh, which only runs by hand, always.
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
