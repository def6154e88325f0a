//! The `avx2` level's half of the direct 3×3 convolution ([`crate::conv::direct`]): 8-lane
//! `__m256` vectors, register blocks of 4 output channels × 3 vectors (24 pixels: 12
//! accumulators, 3 input vectors and a broadcast of the 16 registers), compiled with AVX2 and
//! FMA. Each output sums its taps in the driver's order, so the outputs are the `avx512`
//! level's.

use std::arch::x86_64::__m256;

use crate::conv::direct::{Direct3x3Level, Tile, drive};
use crate::isa::Level;

/// The AVX2+FMA level.
pub(crate) struct Avx2;

impl Direct3x3Level for Avx2 {
    type V = __m256;
    const LEVEL: Level = Level::Avx2;

    #[target_feature(enable = "avx2,fma")]
    unsafe fn conv3x3(t: Tile, packed: &[f32], pixels: usize, out: *mut f32, out_stride: usize) {
        // SAFETY: AVX2 and FMA are enabled here; the rest is the caller's contract.
        unsafe { drive::<Self, 4, 3>(t, packed, pixels, out, out_stride) }
    }
}
