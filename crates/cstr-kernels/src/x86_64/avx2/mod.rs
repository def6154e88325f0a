//! AVX2+FMA kernels: the `avx2` level. Twins of the AVX-512 kernels with the same entry
//! points, data layouts and sums in the same order, so that CPUs without AVX-512 get a fast
//! path that gives the AVX-512 outputs.

pub mod attention;
pub mod conv;
pub mod linear;
pub mod winograd;
pub mod winograd_nhwc;

use crate::isa::{Isa, Level};

/// Whether this CPU runs these kernels: the soundness check of their safe entry points (which
/// kernels run is the caller's `Isa`).
pub fn available() -> bool {
    Isa::detected().has(Level::Avx2)
}
