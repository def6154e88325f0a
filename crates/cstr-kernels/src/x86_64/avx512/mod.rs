//! AVX-512 kernels (F, VL, DQ, BW, with AVX2 and FMA): the `avx512` level.

pub mod attention;
pub mod conv;
pub mod linear;
pub mod winograd;
pub mod winograd_nhwc;

use crate::isa::{Isa, Level};

/// Whether this CPU runs these kernels: the soundness check of their safe entry points (which
/// kernels run is the caller's `Isa`).
pub fn available() -> bool {
    Isa::detected().has(Level::Avx512)
}

/// Whether this CPU runs the AVX512-BF16 kernels of this level (the `avx512` level and
/// AVX512-BF16): the soundness check of their entry points.
pub fn bf16_available() -> bool {
    available() && std::arch::is_x86_feature_detected!("avx512bf16")
}
