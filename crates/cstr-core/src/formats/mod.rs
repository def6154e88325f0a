//! File formats of the stereo benchmarks.

pub mod kitti;
pub mod middlebury;
pub mod npy;
pub mod pfm;
pub mod png;
pub mod sintel;

use std::io::Write;
use std::path::Path;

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
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let name = path.file_name().ok_or_else(|| Error::InvalidInput(format!("{}: not a file path", path.display())))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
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

/// The error for a file whose content is not what its format says.
pub(crate) fn bad_format(path: &Path, format: &'static str, reason: impl Into<String>) -> Error {
    Error::BadFormat { path: path.to_path_buf(), format, reason: reason.into() }
}
