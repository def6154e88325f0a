//! Engine selection and thread count.

use std::fmt;
use std::str::FromStr;

#[cfg(feature = "burn")]
use burn::tensor::Device;

use crate::error::{Error, Result};

/// The engine (and, for burn, the device) the model runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// The host kernels (AVX-512, AVX2+FMA, AMX, NEON, portable GEMM): the fastest and the default.
    #[default]
    Native,
    /// The burn engine (`cstr_core::burn_engine`) on burn-flex, burn's maintained CPU backend.
    Flex,
    /// The burn engine on burn-ndarray: deprecated upstream, kept selectable and tested.
    NdArray,
    /// The burn engine on burn's wgpu device (Vulkan, Metal, DX12; the default adapter). Only in
    /// builds with the `wgpu` cargo feature; elsewhere selecting it is an error.
    Wgpu,
}

impl Backend {
    pub const ALL: [Backend; 4] = [Backend::Native, Backend::Flex, Backend::NdArray, Backend::Wgpu];

    /// Whether this build can run the backend (flex and ndarray need the `burn` cargo feature,
    /// wgpu the `wgpu` one).
    pub fn is_built(self) -> bool {
        self.missing_feature().is_none()
    }

    /// The cargo feature this build lacks for the backend, `None` where it is built.
    pub fn missing_feature(self) -> Option<&'static str> {
        match self {
            Backend::Native => None,
            Backend::Flex | Backend::NdArray if !cfg!(feature = "burn") => Some("burn"),
            Backend::Flex | Backend::NdArray => None,
            Backend::Wgpu if !cfg!(feature = "wgpu") => Some("wgpu"),
            Backend::Wgpu => None,
        }
    }

    /// An error naming the missing cargo feature where this build cannot run the backend.
    pub fn check_built(self) -> Result<()> {
        match self.missing_feature() {
            None => Ok(()),
            Some(feature) => Err(self.not_built(feature)),
        }
    }

    fn not_built(self, feature: &str) -> Error {
        Error::InvalidInput(format!(
            "the {self} backend is not in this build: rebuild with the `{feature}` cargo feature \
             (cargo build --release --features {feature})"
        ))
    }

    /// Whether the backend runs the burn engine (the others run the host kernels).
    pub fn is_burn(self) -> bool {
        self != Backend::Native
    }

    /// The burn device of a burn backend; `None` for the native engine. An error for wgpu in a
    /// build without the `wgpu` feature.
    #[cfg(feature = "burn")]
    pub fn burn_device(self) -> Result<Option<Device>> {
        Ok(match self {
            Backend::Native => None,
            Backend::Flex => Some(Device::flex()),
            #[allow(deprecated)]
            Backend::NdArray => Some(Device::ndarray()),
            Backend::Wgpu => Some(wgpu_device()?),
        })
    }

    /// What the backend runs on, for `cstr-cli info`.
    pub fn description(self) -> &'static str {
        match self {
            Backend::Native => {
                "native engine: host kernels (AVX-512, AVX2+FMA, NEON, portable GEMM; bf16 on AVX512-BF16, AMX or NEON-BF16)"
            }
            Backend::Flex => "burn engine on burn-flex (CPU)",
            Backend::NdArray => "burn engine on burn-ndarray (CPU)",
            Backend::Wgpu => "burn engine on burn-wgpu (Vulkan/Metal/DX12, default adapter)",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Backend::Native => "native",
            Backend::Flex => "flex",
            Backend::NdArray => "ndarray",
            Backend::Wgpu => "wgpu",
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
            "wgpu" => Ok(Backend::Wgpu),
            other => {
                Err(Error::InvalidInput(format!("unknown backend `{other}` (expected native, flex, ndarray or wgpu)")))
            }
        }
    }
}

#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<Device> {
    Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
}

#[cfg(all(feature = "burn", not(feature = "wgpu")))]
fn wgpu_device() -> Result<Device> {
    Err(Backend::Wgpu.not_built("wgpu"))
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
