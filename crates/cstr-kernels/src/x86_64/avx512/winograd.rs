//! The AVX-512 half of the Winograd F(2×2, 3×3) kernel of NCHW planes (the driver is
//! [`crate::conv::winograd`]): 16 column tiles per vector, register blocks of all 8 channels of
//! a filter block × 3 vectors (48 tiles, 24 accumulators, as in the direct kernel), each filter
//! value broadcast. Only compiled for x86-64; the driver checks `available` first.

use std::arch::x86_64::__m512;

use crate::conv::winograd::{CO_BLOCK, Pair, PairKernel, broadcast_block, pair_body};
use crate::isa::Level;

/// The AVX-512 level: 16 tiles per vector, 8 channels × 48 tiles per register block.
pub(crate) struct Avx512;

impl PairKernel for Avx512 {
    type V = __m512;
    const CO_ROWS: usize = CO_BLOCK;
    const TILE_VECS: usize = 3;

    const LEVEL: Level = Level::Avx512;

    #[target_feature(enable = "avx512f")]
    unsafe fn pair(step: Pair<'_>) {
        // SAFETY: AVX-512F is enabled here; the rest is the caller's contract.
        unsafe { pair_body::<Self>(step) }
    }

    #[inline(always)]
    unsafe fn register_block<const VECS: usize>(u: &[f32], c0: usize, v: *const f32, cin: usize, m: *mut f32) {
        // SAFETY: the caller's contract.
        unsafe { broadcast_block::<__m512, CO_BLOCK, VECS>(u, c0, v, cin, m) }
    }
}
