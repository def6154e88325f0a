//! Where weights are found when the caller names none: `$CSTR_WEIGHTS`, then the user's data
//! folder (`$XDG_DATA_HOME/cstr-rs` or `~/.local/share/cstr-rs` on Linux, the platform's
//! equivalent elsewhere). The CLI and the Python binding both call [`find_weights`], so they
//! look in the same places in the same order.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The environment variable naming a weights file (or a folder holding one).
pub const WEIGHTS_ENV: &str = "CSTR_WEIGHTS";
/// The folder, under the user's data folder, that holds the weights.
pub const APP_DIR: &str = "cstr-rs";

/// The weights to use when none are named: `$CSTR_WEIGHTS` (a file, or a folder whose first
/// `.safetensors` file by name is taken), else the first `.safetensors` file in
/// [`user_weights_dir`]. The error names every place looked at.
pub fn find_weights() -> Result<PathBuf> {
    find_weights_in(&|name| std::env::var_os(name))
}

/// [`find_weights`] with the environment given as a lookup, so that tests need not touch the
/// process environment.
pub fn find_weights_in(env: &dyn Fn(&str) -> Option<OsString>) -> Result<PathBuf> {
    let mut tried = Vec::new();
    if let Some(named) = non_empty(env(WEIGHTS_ENV)) {
        // A setting that names nothing usable is an error, not a reason to look elsewhere:
        // the user meant those weights.
        if !named.is_dir() {
            return Ok(named);
        }
        match first_safetensors(&named) {
            Some(path) => return Ok(path),
            None => tried.push(format!("${WEIGHTS_ENV}={} (a folder with no .safetensors file)", named.display())),
        }
    } else {
        tried.push(format!("${WEIGHTS_ENV} (not set)"));
    }
    match user_weights_dir_in(env) {
        Some(dir) => match first_safetensors(&dir) {
            Some(path) => return Ok(path),
            None => tried.push(format!("{} (no .safetensors file)", dir.display())),
        },
        None => tried.push("the user data folder (its location is unknown: HOME is not set)".into()),
    }
    Err(Error::NoWeights { tried })
}

/// The folder users keep weights in: `$XDG_DATA_HOME/cstr-rs` (when set and absolute) or
/// `~/.local/share/cstr-rs` on Linux and other Unix systems, `~/Library/Application
/// Support/cstr-rs` on macOS, `%APPDATA%\cstr-rs` on Windows. `None` when the home folder is
/// unknown.
pub fn user_weights_dir() -> Option<PathBuf> {
    user_weights_dir_in(&|name| std::env::var_os(name))
}

fn user_weights_dir_in(env: &dyn Fn(&str) -> Option<OsString>) -> Option<PathBuf> {
    data_dir(env).map(|dir| dir.join(APP_DIR))
}

#[cfg(target_os = "windows")]
fn data_dir(env: &dyn Fn(&str) -> Option<OsString>) -> Option<PathBuf> {
    non_empty(env("APPDATA"))
}

#[cfg(target_os = "macos")]
fn data_dir(env: &dyn Fn(&str) -> Option<OsString>) -> Option<PathBuf> {
    non_empty(env("HOME")).map(|home| home.join("Library/Application Support"))
}

#[cfg(not(any(target_os = "windows", target_os = "macos")))]
fn data_dir(env: &dyn Fn(&str) -> Option<OsString>) -> Option<PathBuf> {
    // The XDG base-directory spec: a relative $XDG_DATA_HOME is invalid and ignored.
    if let Some(xdg) = non_empty(env("XDG_DATA_HOME")).filter(|p| p.is_absolute()) {
        return Some(xdg);
    }
    non_empty(env("HOME")).map(|home| home.join(".local/share"))
}

fn non_empty(value: Option<OsString>) -> Option<PathBuf> {
    value.filter(|v| !v.is_empty()).map(PathBuf::from)
}

/// The first `.safetensors` file of a folder by name, so the choice does not depend on the
/// order the file system lists them in.
fn first_safetensors(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    found.sort();
    found.into_iter().next()
}

#[cfg(all(test, not(any(target_os = "windows", target_os = "macos"))))]
mod tests {
    use super::*;

    fn env_of(pairs: &[(&str, &Path)]) -> impl Fn(&str) -> Option<OsString> + use<> {
        let pairs: Vec<(String, OsString)> = pairs.iter().map(|(k, v)| (k.to_string(), v.into())).collect();
        move |name| pairs.iter().find(|(k, _)| k == name).map(|(_, v)| v.clone())
    }

    fn scratch(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("cstr-default-weights-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn xdg_data_home_wins_over_home_and_relative_xdg_is_ignored() {
        let env = env_of(&[("XDG_DATA_HOME", Path::new("/data")), ("HOME", Path::new("/home/u"))]);
        assert_eq!(user_weights_dir_in(&env), Some(PathBuf::from("/data/cstr-rs")));
        let env = env_of(&[("XDG_DATA_HOME", Path::new("rel")), ("HOME", Path::new("/home/u"))]);
        assert_eq!(user_weights_dir_in(&env), Some(PathBuf::from("/home/u/.local/share/cstr-rs")));
        assert_eq!(user_weights_dir_in(&env_of(&[])), None);
    }

    #[test]
    fn cstr_weights_then_the_data_folder_and_the_error_names_both() {
        let root = scratch("order");
        let home = root.join("home");
        let env = env_of(&[("HOME", &home)]);
        let err = find_weights_in(&env).unwrap_err().to_string();
        assert!(err.contains("CSTR_WEIGHTS (not set)"), "{err}");
        assert!(err.contains(&home.join(".local/share/cstr-rs").display().to_string()), "{err}");

        let dir = home.join(".local/share/cstr-rs");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("b.safetensors"), b"").unwrap();
        std::fs::write(dir.join("a.safetensors"), b"").unwrap();
        std::fs::write(dir.join("0.txt"), b"").unwrap();
        assert_eq!(find_weights_in(&env).unwrap(), dir.join("a.safetensors"));

        let named = root.join("named.safetensors");
        let env = env_of(&[("HOME", &home), ("CSTR_WEIGHTS", &named)]);
        assert_eq!(find_weights_in(&env).unwrap(), named, "a named file is used even before it exists");
        let env = env_of(&[("HOME", &home), ("CSTR_WEIGHTS", &dir)]);
        assert_eq!(find_weights_in(&env).unwrap(), dir.join("a.safetensors"), "a named folder is searched");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
