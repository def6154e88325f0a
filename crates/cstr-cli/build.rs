//! Records the git commit the CLI is built from, for `cstr-cli --version`, as the
//! `CSTR_GIT_COMMIT` compile-time variable. Where there is no git checkout of this project
//! (a crates tarball, an sdist, a copy of the sources) it says so instead of failing: a
//! packaged crate's `.cargo_vcs_info.json` still names the commit it was packaged from.

use std::path::{Path, PathBuf};
use std::process::Command;

fn main() {
    let manifest_dir = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("set by cargo"));
    let commit = git_commit(&manifest_dir)
        .or_else(|| packaged_commit(&manifest_dir))
        .unwrap_or_else(|| "unknown (not built from a git checkout)".to_owned());
    println!("cargo:rustc-env=CSTR_GIT_COMMIT={commit}");
    println!("cargo:rerun-if-changed=build.rs");
}

/// Reruns the build script when `path` changes. Only an existing file: cargo reruns on every
/// build for a missing one, and for a folder on any change inside it (all of `.git`).
fn watch(path: &Path) {
    if path.is_file() {
        println!("cargo:rerun-if-changed={}", path.display());
    }
}

/// `git` run in `dir`, its trimmed stdout when it succeeds.
fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).current_dir(dir).output().ok()?;
    let text = String::from_utf8(out.stdout).ok()?;
    (out.status.success() && !text.trim().is_empty()).then(|| text.trim().to_owned())
}

/// The checkout's HEAD commit (uncommitted edits are not told: a build script cannot see every
/// edit without rerunning on each one). Only when the checkout is this project's: sources
/// unpacked inside some other repository must not take its commit.
fn git_commit(manifest_dir: &Path) -> Option<String> {
    let top = PathBuf::from(git(manifest_dir, &["rev-parse", "--show-toplevel"])?);
    let workspace = manifest_dir.join("../..").canonicalize().ok()?;
    if top.canonicalize().ok()? != workspace || !top.join("crates/cstr-cli/Cargo.toml").is_file() {
        return None;
    }
    let commit = git(manifest_dir, &["rev-parse", "--short=12", "HEAD"])?;
    // Rebuild when HEAD moves: its file, the branch's file it names, and packed refs (where a
    // branch without a file of its own is kept).
    let branch = git(manifest_dir, &["symbolic-ref", "-q", "HEAD"]);
    for name in ["HEAD", "packed-refs"].into_iter().chain(branch.as_deref()) {
        if let Some(path) = git(manifest_dir, &["rev-parse", "--git-path", name]) {
            watch(&manifest_dir.join(path));
        }
    }
    Some(commit)
}

/// `"sha1"` of the `.cargo_vcs_info.json` that `cargo package` writes into a crate (a packaged
/// crate's files never change, so it needs no watching).
fn packaged_commit(manifest_dir: &Path) -> Option<String> {
    let info = std::fs::read_to_string(manifest_dir.join(".cargo_vcs_info.json")).ok()?;
    let rest = &info[info.find("\"sha1\"")? + 6..];
    let sha: String = rest.trim_start_matches([' ', ':', '"']).chars().take_while(char::is_ascii_hexdigit).collect();
    (sha.len() >= 12).then(|| format!("{} (packaged)", &sha[..12]))
}
