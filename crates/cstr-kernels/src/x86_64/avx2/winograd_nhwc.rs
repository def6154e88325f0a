//! The AVX2+FMA half of the channels-last Winograd F(2×2, 3×3) kernel (the driver is
//! [`crate::conv::winograd_nhwc`]): lanes along the channels (8), register blocks of 6 tiles ×
//! 2 vectors (16 channels, 12 accumulators), each input value broadcast. It takes the AVX-512
//! level's channel multiples (16 in, 64 out), so both take the same convolutions, and each sum
//! runs over the input channels in its order, so the outputs are the same. Only compiled for
//! x86-64; the driver checks `takes` first.

use std::arch::x86_64::__m256;

use crate::conv::winograd_nhwc::{Kernel, Task, broadcast_block, task};
use crate::isa::Level;

/// Tiles per register block.
const TILE_ROWS: usize = 6;
/// Output vectors per register block.
const CO_VECS: usize = 2;

/// The AVX2+FMA level: 8 lanes, 6 tiles × 16 channels per register block.
pub(crate) struct Avx2;

impl Kernel for Avx2 {
    type V = __m256;
    const TILE_ROWS: usize = TILE_ROWS;
    const CO_VECS: usize = CO_VECS;
    const CIN_MULTIPLE: usize = 16;
    const COUT_MULTIPLE: usize = 64;

    const LEVEL: Level = Level::Avx2;

    #[target_feature(enable = "avx2,fma")]
    unsafe fn task(t: Task<'_>) {
        // SAFETY: AVX2 and FMA are enabled here; the rest is the caller's contract.
        unsafe { task::<Self>(t) }
    }

    #[inline(always)]
    unsafe fn register_block(v: *const f32, u: *const f32, cin: usize, cout: usize, m: *mut f32) {
        // SAFETY: the caller's contract.
        unsafe { broadcast_block::<__m256, TILE_ROWS, CO_VECS>(v, u, cin, cout, m) }
    }
}
