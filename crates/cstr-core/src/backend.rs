//! Engine selection and thread count.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;

use crate::error::{Error, Result};

/// The engine (and, for burn, the device) the model runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// The host kernels (AVX-512, AMX, portable GEMM): the fastest and the default.
    #[default]
    Native,
    /// burn-flex: im2col + gemm, the maintained and faster CPU backend.
    Flex,
    /// burn-ndarray: deprecated upstream, kept selectable and tested.
    NdArray,
}

impl Backend {
    pub const ALL: [Backend; 3] = [Backend::Native, Backend::Flex, Backend::NdArray];

    pub fn device(self) -> Device {
        match self {
            Backend::Native | Backend::Flex => Device::flex(),
            #[allow(deprecated)]
            Backend::NdArray => Device::ndarray(),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Backend::Native => "native",
            Backend::Flex => "flex",
            Backend::NdArray => "ndarray",
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Backend {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "native" => Ok(Backend::Native),
            "flex" => Ok(Backend::Flex),
            "ndarray" => Ok(Backend::NdArray),
            other => Err(Error::InvalidInput(format!("unknown backend `{other}` (expected native, flex or ndarray)"))),
        }
    }
}

/// Sizes the process-wide rayon pool that both backends and the host-side kernels use.
/// Without a call, rayon's default applies (`RAYON_NUM_THREADS`, else one thread per core).
/// The pool can be sized once per process; a later call with another size is an error.
pub fn set_num_threads(threads: usize) -> Result<()> {
    if threads == 0 {
        return Err(Error::InvalidInput("thread count must be at least 1".into()));
    }
    match rayon::ThreadPoolBuilder::new().num_threads(threads).build_global() {
        Ok(()) => Ok(()),
        Err(_) if rayon::current_num_threads() == threads => Ok(()),
        Err(_) => Err(Error::InvalidInput(format!(
            "the thread pool already runs {} threads and cannot be resized to {threads}",
            rayon::current_num_threads()
        ))),
    }
}
