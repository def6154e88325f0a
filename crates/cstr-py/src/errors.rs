//! Turning `cstr_core::Error` into Python exceptions, in one place.
//!
//! Bad caller input becomes `ValueError`, file-system failures the matching `OSError` subclass
//! (`FileNotFoundError`, `PermissionError`, ... with `.filename` set), and everything else
//! (bad weights, corrupt files) `cstr_rs.CstrError`.

use std::path::Path;

use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyOSError, PyUserWarning, PyValueError};
use pyo3::prelude::*;

create_exception!(
    cstr_rs,
    CstrError,
    PyException,
    "Raised for errors of the CSTR engine that are not bad arguments or missing files: \
     weights that are not a CSTR state dict, corrupt PFM/image files, and the like."
);

create_exception!(
    cstr_rs,
    RandomWeightsWarning,
    PyUserWarning,
    "Warned when a model loads weights whose file marks them random (the committed test \
     fixture's): its outputs check the pipeline and are not depth."
);

/// Warns with `RandomWeightsWarning` when the weights' file carries the random-weights marker.
pub fn warn_if_random(py: Python<'_>, path: &Path, marker: Option<&str>) -> PyResult<()> {
    let Some(marker) = marker else { return Ok(()) };
    let text = cstr_core::weights::random_weights_warning(path, marker).replace('\0', " ");
    let message = std::ffi::CString::new(text).expect("NULs replaced above");
    PyErr::warn(py, &py.get_type::<RandomWeightsWarning>(), &message, 1)
}

/// The Python exception for a core error.
pub fn to_py(err: cstr_core::Error) -> PyErr {
    use cstr_core::Error as E;
    match &err {
        E::Io { path, source } => io_error(path, source),
        E::NoWeights { .. } => pyo3::exceptions::PyFileNotFoundError::new_err(err.to_string()),
        E::SizeMismatch { .. }
        | E::InvalidInput(_)
        | E::BadRequest(_)
        | E::OverMemoryLimit { .. }
        | E::UnsupportedPrecision { .. }
        | E::Isa(_) => PyValueError::new_err(err.to_string()),
        // Weights, checkpoint, format and decoding errors, and any variant added later.
        _ => CstrError::new_err(err.to_string()),
    }
}

/// `OSError(errno, strerror, filename)`: Python itself then picks the subclass from the errno
/// (ENOENT gives `FileNotFoundError`), exactly as `open()` would.
fn io_error(path: &Path, source: &std::io::Error) -> PyErr {
    let filename = path.display().to_string();
    match source.raw_os_error() {
        Some(errno) => PyOSError::new_err((errno, strerror(source), filename)),
        None => io_error_by_kind(source.kind(), format!("{filename}: {source}")),
    }
}

/// For I/O errors that carry no errno (rare: synthetic errors from std).
fn io_error_by_kind(kind: std::io::ErrorKind, message: String) -> PyErr {
    use pyo3::exceptions::{PyFileNotFoundError, PyIsADirectoryError, PyPermissionError};
    use std::io::ErrorKind as K;
    match kind {
        K::NotFound => PyFileNotFoundError::new_err(message),
        K::IsADirectory => PyIsADirectoryError::new_err(message),
        K::PermissionDenied => PyPermissionError::new_err(message),
        _ => PyOSError::new_err(message),
    }
}

/// std formats OS errors as "No such file or directory (os error 2)"; Python prints the errno
/// itself, so keep only the text.
fn strerror(source: &std::io::Error) -> String {
    let text = source.to_string();
    match text.rfind(" (os error ") {
        Some(cut) => text[..cut].to_string(),
        None => text,
    }
}

/// Prefixes an exception's message (e.g. with the pair index of a batch), keeping its type.
pub fn with_context(py: Python<'_>, err: PyErr, context: &str) -> PyErr {
    let message = format!("{context}: {}", err.value(py));
    PyErr::from_type(err.get_type(py), message)
}
