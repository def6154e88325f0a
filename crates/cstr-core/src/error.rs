//! The one error type of `cstr-core`.

use std::path::PathBuf;

/// Everything that can go wrong when loading weights, reading inputs or running the model.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a safetensors file: {reason}")]
    NotSafetensors { path: PathBuf, reason: String },
    #[error("{path}: cannot read PyTorch checkpoint: {reason}")]
    BadCheckpoint { path: PathBuf, reason: String },
    #[error("weights: missing tensor `{key}` (expected shape {expected:?})")]
    MissingTensor { key: String, expected: Vec<usize> },
    #[error("weights: missing tensors: {}", .keys.join(", "))]
    MissingTensors { keys: Vec<String> },
    #[error("weights: unknown tensor `{key}` (shape {shape:?}) is not part of CSTR")]
    UnknownTensor { key: String, shape: Vec<usize> },
    #[error("weights: tensor `{key}` has shape {found:?}, expected {expected:?}")]
    ShapeMismatch { key: String, expected: Vec<usize>, found: Vec<usize> },
    #[error("weights: tensor `{key}` has dtype {dtype}, expected a float type")]
    BadDtype { key: String, dtype: String },
    #[error("weights: {0}")]
    BadWeights(String),
    #[error("left image is {left_w}x{left_h} but right image is {right_w}x{right_h}; a stereo pair must have one size")]
    SizeMismatch { left_w: usize, left_h: usize, right_w: usize, right_h: usize },
    #[error("{path}: cannot decode image: {reason}")]
    BadImage { path: PathBuf, reason: String },
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// A request that cannot be carried out as given: an unsupported output extension, a
    /// missing option, a folder with no pairs in it.
    #[error("{0}")]
    BadRequest(String),
    #[error("{path}: invalid {format} file: {reason}")]
    BadFormat { path: PathBuf, format: &'static str, reason: String },
    #[error("{precision} precision is not supported on this machine: it needs {needs} (use f32)")]
    UnsupportedPrecision { precision: &'static str, needs: &'static str },
    /// A misspelt instruction-set level, or one this CPU lacks (`--isa`, `isa=`, `CSTR_ISA`).
    #[error("{0}")]
    Isa(#[from] cstr_kernels::IsaError),
    #[error(
        "a {width}x{height} pair needs about {needed_mb} MB, over the memory limit of {limit_mb} MB (raise it with --max-memory)"
    )]
    OverMemoryLimit { width: usize, height: usize, needed_mb: u64, limit_mb: u64 },
    #[error(
        "no weights found (looked at: {}); name a .safetensors file, set CSTR_WEIGHTS, or put one in the data folder \
         above (`cstr-cli convert` makes one from the official checkpoint)",
        .tried.join("; ")
    )]
    NoWeights { tried: Vec<String> },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}
