//! The AVX2+FMA half of the Winograd F(2×2, 3×3) kernel of NCHW planes (the driver is
//! [`crate::conv::winograd`]): 8 column tiles per vector, register blocks of 4 channels × 3
//! vectors (24 tiles, 12 accumulators), each filter value broadcast. Each sum runs over the
//! input channels in the AVX-512 level's order and the transforms are the same additions, so
//! the outputs are the same. Only compiled for x86-64; the driver checks `available` first.

use std::arch::x86_64::__m256;

use crate::conv::winograd::{Pair, PairKernel, broadcast_block, pair_body};
use crate::isa::Level;

/// Output channels per register block: half of a filter block.
const CO_ROWS: usize = 4;

/// The AVX2+FMA level: 8 tiles per vector, 4 channels × 24 tiles per register block.
pub(crate) struct Avx2;

impl PairKernel for Avx2 {
    type V = __m256;
    const CO_ROWS: usize = CO_ROWS;
    const TILE_VECS: usize = 3;

    const LEVEL: Level = Level::Avx2;

    #[target_feature(enable = "avx2,fma")]
    unsafe fn pair(step: Pair<'_>) {
        // SAFETY: AVX2 and FMA are enabled here; the rest is the caller's contract.
        unsafe { pair_body::<Self>(step) }
    }

    #[inline(always)]
    unsafe fn register_block<const VECS: usize>(u: &[f32], c0: usize, v: *const f32, cin: usize, m: *mut f32) {
        // SAFETY: the caller's contract.
        unsafe { broadcast_block::<__m256, CO_ROWS, VECS>(u, c0, v, cin, m) }
    }
}
