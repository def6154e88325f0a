//! The `avx512` level's half of the direct 3×3 convolution ([`crate::conv::direct`]): 16-lane
//! `__m512` vectors, register blocks of 8 output channels × 3 vectors (48 pixels: 24
//! accumulators, 3 input vectors and a broadcast of the 32 registers), compiled with AVX-512F.

use std::arch::x86_64::__m512;

use crate::conv::direct::{Direct3x3Level, Tile, drive};
use crate::isa::Level;

/// The AVX-512F level.
pub(crate) struct Avx512;

impl Direct3x3Level for Avx512 {
    type V = __m512;
    const LEVEL: Level = Level::Avx512;

    #[target_feature(enable = "avx512f")]
    unsafe fn conv3x3(t: Tile, packed: &[f32], pixels: usize, out: *mut f32, out_stride: usize) {
        // SAFETY: AVX-512F is enabled here; the rest is the caller's contract.
        unsafe { drive::<Self, 8, 3>(t, packed, pixels, out, out_stride) }
    }
}
