//! The `neon` level's half of the direct 3×3 convolution ([`crate::conv::direct`]): 4-lane
//! `float32x4_t` vectors, register blocks of 8 output channels × 3 vectors (12 pixels).
//!
//! Why 8 × 3: NEON has 32 vector registers. 8 × 3 = 24 accumulators, the 3 input vectors of a
//! tap and the broadcast weight (`fmla` by element reads it from lane 0 of a register loaded
//! with `ldr s`) make 28, with room for the compiler; 8 × 4 would need 36. A whole weight block
//! of 8 channels per register block means each tap's 8 weights are read once per 12 pixels and
//! each input vector feeds 8 FMAs; 12 pixels divide the common rounding of 48. Each tap costs
//! 24 `fmla` (96 useful FMAs) for 3 + 8 loads. NEON is part of the aarch64 baseline: the entry
//! needs no `#[target_feature]`.

use std::arch::aarch64::float32x4_t;

use crate::conv::direct::{Direct3x3Level, Tile, drive};
use crate::isa::Level;

/// The NEON level.
pub(crate) struct Neon;

impl Direct3x3Level for Neon {
    type V = float32x4_t;
    const LEVEL: Level = Level::Neon;

    unsafe fn conv3x3(t: Tile, packed: &[f32], pixels: usize, out: *mut f32, out_stride: usize) {
        // SAFETY: NEON is baseline on aarch64; the rest is the caller's contract.
        unsafe { drive::<Self, 8, 3>(t, packed, pixels, out, out_stride) }
    }
}
