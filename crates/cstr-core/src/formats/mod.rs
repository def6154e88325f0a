//! File formats of the stereo benchmarks.

pub mod camera;
pub mod kitti;
pub mod middlebury;
pub mod npy;
pub mod pfm;
pub mod png;
pub mod sintel;

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A ground-truth disparity map with its per-pixel validity, rows top-down.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    pub width: usize,
    pub height: usize,
    pub disparity: Vec<f32>,
    /// `false` where the benchmark has no ground truth for the pixel.
    pub valid: Vec<bool>,
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so that
/// `path` is either the old file or the complete new one, never half-written.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temporary_path(path)?;
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Checks, before any work, that [`write_atomic`] can write `path`: `path` is not a folder, and
/// the temporary file it would write can be made in the path's folder (it is removed again). A
/// run whose output folder is missing or read-only then fails at once, with the error the write
/// would give, instead of after minutes of computing.
pub fn check_writable(path: &Path) -> Result<()> {
    if path.is_dir() {
        let source = std::io::Error::new(std::io::ErrorKind::IsADirectory, "is a folder, not a file name");
        return Err(Error::io(path, source));
    }
    let tmp = temporary_path(path)?;
    std::fs::File::create(&tmp).map_err(|e| Error::io(path, e))?;
    let _ = std::fs::remove_file(&tmp);
    Ok(())
}

/// The folder `path` is written in (`.` for a bare file name).
pub fn folder_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Where [`write_atomic`] writes `path` before renaming it: beside it, hidden, per process.
fn temporary_path(path: &Path) -> Result<PathBuf> {
    let name = path.file_name().ok_or_else(|| Error::InvalidInput(format!("{}: not a file path", path.display())))?;
    Ok(folder_of(path).join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id())))
}

/// The error for a file whose content is not what its format says.
pub(crate) fn bad_format(path: &Path, format: &'static str, reason: impl Into<String>) -> Error {
    Error::BadFormat { path: path.to_path_buf(), format, reason: reason.into() }
}

#[cfg(test)]
mod tests {
    use std::io::ErrorKind;

    use super::*;

    fn refusal(path: &Path) -> ErrorKind {
        match check_writable(path) {
            Err(Error::Io { source, .. }) => source.kind(),
            other => panic!("{}: {other:?}", path.display()),
        }
    }

    #[test]
    fn check_writable_passes_what_write_atomic_can_write_and_leaves_nothing() {
        let dir = std::env::temp_dir().join(format!("cstr-check-writable-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        check_writable(&dir.join("out.pfm")).unwrap();
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0, "the probe file was removed");

        assert_eq!(refusal(&dir.join("missing/out.pfm")), ErrorKind::NotFound);
        std::fs::write(dir.join("file"), b"x").unwrap();
        assert_eq!(refusal(&dir.join("file/out.pfm")), ErrorKind::NotADirectory);
        assert_eq!(refusal(&dir), ErrorKind::IsADirectory);
        for path in [dir.join("missing/out.pfm"), dir.join("file/out.pfm")] {
            assert!(write_atomic(&path, b"y").is_err(), "{}: the write fails as the check said", path.display());
        }
        write_atomic(&dir.join("out.pfm"), b"y").unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
