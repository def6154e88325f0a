//! `cstr-core`: the CSTR stereo-depth model (Context-Enhanced Stereo Transformer, Guo et al.,
//! ECCV 2022) as a Rust inference engine on burn's CPU backends.
//!
//! ```no_run
//! use cstr_core::{Backend, Model};
//! let model = Model::load("cstr.safetensors", Backend::Native)?;
//! let left = image::open("left.png").unwrap();
//! let right = image::open("right.png").unwrap();
//! let out = model.predict(&left, &right)?;
//! println!("disparity at (0,0): {} px", out.disparity[0]);
//! # Ok::<(), cstr_core::Error>(())
//! ```

pub mod backend;
pub mod batch;
/// The burn engine (in builds with the `burn` cargo feature, the default).
#[cfg(feature = "burn")]
pub mod burn_engine;
pub mod convert;
pub mod default_weights;
pub mod error;
pub mod formats;
pub mod input;
pub mod metrics;
pub mod model;
pub mod precision;
pub mod predictor;
/// Deterministic test inputs (the kernel crate's), for the tests and benchmarks.
#[doc(hidden)]
pub use cstr_kernels::testing;
pub mod weights;

pub use backend::{Backend, set_num_threads};
pub use convert::{ConvertReport, convert_checkpoint};
pub use cstr_kernels::{Bf16Dot, Isa, IsaError, Level};
pub use default_weights::find_weights;
pub use error::{Error, Result};
pub use input::{NormalizedImage, load_image};
pub use precision::Precision;
pub use predictor::{Model, Prediction, estimate_peak_bytes};
pub use weights::{HostTensor, StateDict};
