#!/usr/bin/env bash
# Tests the aarch64 step's decision (`aarch64_decide` in scripts/aarch64-common.sh, through
# `scripts/test-aarch64.sh --dry-run` and, where it skips, the real script): which toolchain it
# picks, when it skips with its one line, when it installs, when it fails. Each case runs in a
# clean environment (`env -i`) whose PATH holds only the basic tools and that case's fakes
# (rustup, the cross linker, qemu-aarch64, dpkg, dpkg-query, apt-get, sudo), so the answer does
# not depend on what this machine has. The fakes of the commands that change the system (dpkg
# other than its query, apt-get, sudo, qemu-aarch64) only log their call and fail: every case
# checks that the log stays empty. The plain-user cases run as uid 65534 (nobody, through
# setpriv) when this runs as root. Nothing is installed or built. Prints one line per case and
# a closing line; exit 1 on any failure.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash_path="$(command -v bash)"

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
# A copy of the two scripts the decision needs: a plain user may not be able to read the clone.
mkdir -p "$work/repo/scripts"
cp "$repo/scripts/test-aarch64.sh" "$repo/scripts/aarch64-common.sh" "$work/repo/scripts/"
log="$work/log/calls"
mkdir -p "$work/log"
: >"$log"
chmod 0755 "$work" "$work/repo" "$work/repo/scripts"
chmod 0777 "$work/log"
chmod 0666 "$log"

# The basic tools the scripts use up to their decision, and nothing else.
base="$work/base"
mkdir -p "$base"
for tool in dirname basename id grep cat env; do
    ln -s "$(command -v "$tool")" "$base/$tool"
done

# `fake <dir> <name> <shell body>`: an executable <dir>/<name> running the body under /bin/sh.
fake() {
    mkdir -p "$1"
    printf '#!/bin/sh\n%s\n' "$3" >"$1/$2"
    chmod 0755 "$1/$2"
}
# A command that changes the system: logs the call and fails.
forbidden() { fake "$1" "$2" "echo \"$2 \$*\" >>'$log'; exit 1"; }

# Fake toolchains, one folder each, combined per case on PATH.
rustup_with_target="$work/rustup-with-target"
fake "$rustup_with_target" rustup 'if [ "$*" = "target list --installed" ]; then
    printf "x86_64-unknown-linux-gnu\naarch64-unknown-linux-gnu\n"; else exit 1; fi'
rustup_without_target="$work/rustup-without-target"
fake "$rustup_without_target" rustup 'if [ "$*" = "target list --installed" ]; then
    echo x86_64-unknown-linux-gnu; else exit 1; fi'
cross="$work/cross" # a cross gcc that finds its aarch64 C library, and qemu-user
fake "$cross" aarch64-linux-gnu-gcc 'case "$1" in
    -print-file-name=*) echo "/usr/aarch64-linux-gnu/lib/${1#-print-file-name=}" ;; *) exit 1 ;; esac'
forbidden "$cross" qemu-aarch64
cross_no_libc="$work/cross-no-libc" # gcc prints the bare name when it finds no such file
fake "$cross_no_libc" aarch64-linux-gnu-gcc 'case "$1" in
    -print-file-name=*) echo "${1#-print-file-name=}" ;; *) exit 1 ;; esac'
forbidden "$cross_no_libc" qemu-aarch64
# `fake_dpkg <dir> <installed|none> <architectures>`: a dpkg-query that finds every package
# installed or none, and a dpkg that lists those foreign architectures and logs anything else.
fake_dpkg() {
    if [[ $2 == installed ]]; then
        fake "$1" dpkg-query 'printf "install ok installed"'
    else
        fake "$1" dpkg-query 'exit 1'
    fi
    fake "$1" dpkg "if [ \"\$1\" = --print-foreign-architectures ]; then printf '$3'; exit 0; fi
echo \"dpkg \$*\" >>'$log'; exit 1"
    forbidden "$1" apt-get
}
debian_bare="$work/debian-bare" # Debian without the cross packages, with sudo
fake_dpkg "$debian_bare" none ""
forbidden "$debian_bare" sudo
debian_ready="$work/debian-ready" # Debian with every cross package installed
fake_dpkg "$debian_ready" installed 'arm64\n'
debian_no_sudo="$work/debian-no-sudo" # Debian without the packages, and no sudo
fake_dpkg "$debian_no_sudo" none ""

# How to run as a plain user: uid 65534 where this runs as root, else as this (plain) user.
if [[ $(id -u) == 0 ]]; then
    setpriv="$(command -v setpriv)" || { echo "test-aarch64-decision: running as root, and no setpriv to run as a plain user" >&2; exit 1; }
    as_plain=("$setpriv" --reuid=65534 --regid=65534 --clear-groups)
    plain_user="uid 65534"
else
    as_plain=()
    plain_user="uid $(id -u)"
fi

passed=0
failures=0
# `check <name> <user: plain|self> <expected exit> <expected line regex> <PATH dirs, colon-separated>
#  [VAR=value...] -- [script args]`: runs the script in a clean environment and checks that it
# exits as expected and prints exactly one line, matching the regex, and that no forbidden
# command was called.
check() {
    local name="$1" user="$2" want_status="$3" want_line="$4" dirs="$5"
    shift 5
    local settings=()
    while [[ $1 != -- ]]; do settings+=("$1"); shift; done
    shift
    local runner=() status=0 output
    [[ $user == plain ]] && runner=("${as_plain[@]}")
    : >"$log"
    output="$(cd "$work" && "${runner[@]}" env -i PATH="$dirs:$base" HOME="$work" "${settings[@]}" \
        "$bash_path" "$work/repo/scripts/test-aarch64.sh" "$@" 2>&1)" || status=$?
    local problems=()
    [[ $status == "$want_status" ]] || problems+=("exit $status, expected $want_status")
    [[ $(wc -l <<<"$output") == 1 ]] || problems+=("$(wc -l <<<"$output") lines, expected one")
    [[ $output =~ $want_line ]] || problems+=("the line does not match /$want_line/")
    [[ ! -s $log ]] || problems+=("called: $(tr '\n' ';' <"$log")")
    local who="$plain_user"
    [[ $user == self ]] && who="uid $(id -u)"
    if ((${#problems[@]})); then
        failures=$((failures + 1))
        echo "FAIL $name ($who): $(printf '%s; ' "${problems[@]}")"
        printf '     output: %s\n' "$output"
    else
        passed=$((passed + 1))
        echo "ok   $name ($who): $output"
    fi
}

skip_line="^== aarch64: skipped: needs .*; CSTR_AARCH64=install bash scripts/test-aarch64\\.sh installs Debian's \\(as root or with sudo; docs/aarch64\\.md\\)$"
# 1. No toolchain, a plain user, not CI: the one skip line, from the dry run and from the real
#    script (which stops there, exit 0).
check "no toolchain, plain user, dry run" plain 0 \
    "^== aarch64: skipped: needs rustup's aarch64-unknown-linux-gnu target .*lacking: rustup, aarch64-linux-gnu-gcc, qemu-aarch64.* or Debian 12's cross packages \(lacking: dpkg: not a Debian or Ubuntu system\); CSTR_AARCH64=install bash scripts/test-aarch64\.sh installs Debian's" \
    "$work/none" -- --dry-run
check "no toolchain, plain user, the real script" plain 0 "$skip_line" "$work/none" --
# 2. Debian without the cross packages, as whoever runs this (root here): still a skip, and
#    neither dpkg --add-architecture nor apt-get nor sudo is called.
check "Debian without the packages, not CI, the real script" self 0 \
    "^== aarch64: skipped: .*Debian 12's cross packages \(lacking: the arm64 architecture, rustc-web, cargo-web, rust-web-clippy, libstd-rust-web-dev:arm64, gcc-aarch64-linux-gnu, libc6-dev-arm64-cross, qemu-user\)" \
    "$debian_bare" --
# 3. rustup's target, the cross linker and qemu present: rustup's toolchain, also under CI (no
#    install), also where Debian's packages are there too.
check "rustup target present" plain 0 \
    "^== aarch64: rustup: rustup's aarch64-unknown-linux-gnu target, linker aarch64-linux-gnu-gcc, qemu-aarch64$" \
    "$rustup_with_target:$cross" -- --dry-run
check "rustup target present, CI=true" self 0 "^== aarch64: rustup: " \
    "$rustup_with_target:$cross:$debian_bare" CI=true -- --dry-run
check "rustup target and Debian's packages present" self 0 "^== aarch64: rustup: " \
    "$rustup_with_target:$cross:$debian_ready" -- --dry-run
check "... CSTR_AARCH64_TOOLCHAIN=debian" self 0 "^== aarch64: debian: Debian's cross packages, all installed" \
    "$rustup_with_target:$cross:$debian_ready" CSTR_AARCH64_TOOLCHAIN=debian -- --dry-run
# 4. rustup without the target, or a linker without its C library: a skip naming what lacks.
check "rustup without the aarch64 target" plain 0 \
    "^== aarch64: skipped: .*lacking: the target: rustup target add aarch64-unknown-linux-gnu\)" \
    "$rustup_without_target:$cross" -- --dry-run
check "cross gcc without an aarch64 C library" plain 0 \
    "^== aarch64: skipped: .*lacking: an aarch64 C library for aarch64-linux-gnu-gcc\)" \
    "$rustup_with_target:$cross_no_libc" -- --dry-run
# 5. Debian's packages all installed: Debian's toolchain, no root needed.
check "Debian's packages installed, plain user" plain 0 \
    "^== aarch64: debian: Debian's cross packages, all installed \(rustc-web .* qemu-user\)$" \
    "$debian_ready" -- --dry-run
# 6. CI=true: required. Nothing ready on Debian: install (what it lacks, named); not Debian, or
#    CSTR_AARCH64=skip: exit 1.
check "CI=true, Debian without the packages" self 0 \
    "^== aarch64: install: CI=true \(the step is required\): installing what Debian's cross build lacks: the arm64 architecture, rustc-web, .*, qemu-user$" \
    "$debian_bare" CI=true -- --dry-run
check "CI=true, not Debian, no toolchain" self 1 \
    "^== aarch64: fail: CI=true \(the step is required\): needs .*; Debian's cannot be installed here: no dpkg and apt-get" \
    "$work/none" CI=true -- --dry-run
check "CI=true, CSTR_AARCH64=skip" self 1 "^== aarch64: fail: CI=true: the aarch64 step is required there" \
    "$work/none" CI=true CSTR_AARCH64=skip -- --dry-run
# ... and the real script under CI=true does go on to install: with only fakes on PATH, its first
#     install command (adding the arm64 architecture) reaches the fake dpkg (or, for a plain user,
#     the fake sudo), which logs it and fails.
: >"$log"
status=0
output="$(cd "$work" && env -i PATH="$debian_bare:$base" HOME="$work" CI=true \
    "$bash_path" "$work/repo/scripts/test-aarch64.sh" 2>&1)" || status=$?
if [[ $status != 0 && $(cat "$log") =~ ^(sudo )?dpkg\ --add-architecture\ arm64$ && $output == "== aarch64: install: "* ]]; then
    passed=$((passed + 1))
    echo "ok   CI=true, the real script: goes on to install (its first call, to a fake: $(cat "$log"))"
else
    failures=$((failures + 1))
    echo "FAIL CI=true, the real script: exit $status, calls: $(tr '\n' ';' <"$log"), output: $output"
fi
# 7. The opt-in outside CI: CSTR_AARCH64=install installs (root or sudo), and fails for a plain
#    user without sudo; CSTR_AARCH64=skip skips; a misspelt value fails.
check "CSTR_AARCH64=install, sudo present" plain 0 "^== aarch64: install: CSTR_AARCH64=install: installing what" \
    "$debian_bare" CSTR_AARCH64=install -- --dry-run
check "CSTR_AARCH64=install, plain user without sudo" plain 1 \
    "^== aarch64: fail: CSTR_AARCH64=install: needs .*Debian's cannot be installed here: not root, and no sudo$" \
    "$debian_no_sudo" CSTR_AARCH64=install -- --dry-run
check "CSTR_AARCH64=skip, toolchain present" self 0 "^== aarch64: skipped: CSTR_AARCH64=skip; bash scripts/test-aarch64\.sh runs it$" \
    "$rustup_with_target:$cross" CSTR_AARCH64=skip -- --dry-run
check "CSTR_AARCH64=yes (misspelt)" self 1 "^== aarch64: fail: CSTR_AARCH64=yes: expected auto, install or skip$" \
    "$work/none" CSTR_AARCH64=yes -- --dry-run

# 8. aarch64_env, which the docs' aarch64 commands source: exports the chosen toolchain and the
#    runner; with nothing ready it returns 1 with the skip line, and never installs, even under CI.
env_probe='source "$1/scripts/aarch64-common.sh" && aarch64_env &&
    echo "linker=$CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER runner=$CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER"'
check_env() {
    local name="$1" want_status="$2" want="$3" dirs="$4" status=0 output
    shift 4
    : >"$log"
    output="$(cd "$work" && env -i PATH="$dirs:$base" HOME="$work" "$@" "$bash_path" -c "$env_probe" _ "$work/repo" 2>&1)" || status=$?
    if [[ $status == "$want_status" && $output =~ $want && ! -s $log ]]; then
        passed=$((passed + 1))
        echo "ok   $name: $(tr '\n' '|' <<<"$output")"
    else
        failures=$((failures + 1))
        echo "FAIL $name: exit $status (expected $want_status), output: $output, calls: $(tr '\n' ';' <"$log")"
    fi
}
check_env "aarch64_env, rustup target present" 0 \
    "^== aarch64: rustup: .*"$'\n'"linker=aarch64-linux-gnu-gcc runner=qemu-aarch64$" "$rustup_with_target:$cross"
check_env "aarch64_env, nothing ready, CI=true" 1 "^== aarch64: skipped: needs " "$debian_bare" CI=true

total=$((passed + failures))
if ((failures)); then
    echo "test-aarch64-decision: $failures of $total cases FAILED" >&2
    exit 1
fi
echo "test-aarch64-decision: all $total cases passed (the aarch64 step's decision; nothing installed or built)"
