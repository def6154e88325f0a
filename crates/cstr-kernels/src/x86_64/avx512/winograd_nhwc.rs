//! The AVX-512 half of the channels-last Winograd F(2×2, 3×3) kernel (the driver is
//! [`crate::conv::winograd_nhwc`]): lanes along the channels (16), register blocks of 6 tiles
//! × 4 vectors (64 channels, 24 accumulators), each input value broadcast. Only compiled for
//! x86-64; the driver checks `takes` first.

use std::arch::x86_64::__m512;

use crate::conv::winograd_nhwc::{Kernel, Task, broadcast_block, task};
use crate::isa::Level;

/// Tiles per register block.
const TILE_ROWS: usize = 6;
/// Output vectors per register block.
const CO_VECS: usize = 4;

/// The AVX-512 level: 16 lanes, 6 tiles × 64 channels per register block.
pub(crate) struct Avx512;

impl Kernel for Avx512 {
    type V = __m512;
    const TILE_ROWS: usize = TILE_ROWS;
    const CO_VECS: usize = CO_VECS;
    const CIN_MULTIPLE: usize = 16;
    const COUT_MULTIPLE: usize = 64;

    const LEVEL: Level = Level::Avx512;

    #[target_feature(enable = "avx512f")]
    unsafe fn task(t: Task<'_>) {
        // SAFETY: AVX-512F is enabled here; the rest is the caller's contract.
        unsafe { task::<Self>(t) }
    }

    #[inline(always)]
    unsafe fn register_block(v: *const f32, u: *const f32, cin: usize, cout: usize, m: *mut f32) {
        // SAFETY: the caller's contract.
        unsafe { broadcast_block::<__m512, TILE_ROWS, CO_VECS>(v, u, cin, cout, m) }
    }
}
