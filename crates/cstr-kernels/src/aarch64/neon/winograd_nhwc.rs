//! The NEON half of the channels-last Winograd F(2×2, 3×3) kernel (the driver is
//! [`crate::conv::winograd_nhwc`]): lanes along the channels (4), register blocks of 4 tiles ×
//! 4 vectors (16 output channels).
//!
//! Why 4 × 4: with `fmla` by lane, four consecutive input channels of a tile are one loaded
//! vector, so no broadcasts are needed. 4 × 4 accumulators + 4 input vectors (one per tile) +
//! 4 filter vectors = 24 of the 32 registers: per input channel 16 `fmla` against 4 filter
//! loads (and one input load per 4 channels and tile). 6 tiles × 4 vectors would need 34
//! registers; 16-channel blocks keep the channel multiples small (4 in, 16 out) where 6 × 3
//! would ask for multiples of 12.

use std::arch::aarch64::*;

use crate::conv::winograd_nhwc::{Kernel, Task, task};
use crate::isa::Level;

/// Tiles per register block.
const TILE_ROWS: usize = 4;
/// Output vectors per register block.
const CO_VECS: usize = 4;

/// The NEON level: 4 lanes, 4 tiles × 16 channels per register block.
pub(crate) struct Neon;

impl Kernel for Neon {
    type V = float32x4_t;
    const TILE_ROWS: usize = TILE_ROWS;
    const CO_VECS: usize = CO_VECS;
    const CIN_MULTIPLE: usize = 4;
    const COUT_MULTIPLE: usize = 16;

    const LEVEL: Level = Level::Neon;

    unsafe fn task(t: Task<'_>) {
        // SAFETY: NEON is the target's baseline; the rest is the caller's contract.
        unsafe { task::<Self>(t) }
    }

    #[inline(always)]
    unsafe fn register_block(v: *const f32, u: *const f32, cin: usize, cout: usize, m: *mut f32) {
        // SAFETY: the caller's contract: 4 rows of cin (a multiple of 4) values at v, cin rows
        // of 16 at u (cout apart), 4 rows of 16 at m.
        unsafe {
            let zero = vdupq_n_f32(0.0);
            let mut acc = [[zero; CO_VECS]; TILE_ROWS];
            for c in (0..cin).step_by(4) {
                let mut x = [zero; TILE_ROWS];
                for (r, x) in x.iter_mut().enumerate() {
                    *x = vld1q_f32(v.add(r * cin + c));
                }
                // Input channels c .. c + 4, in order: lane λ of each tile's vector.
                by_lane::<0>(&mut acc, &x, u.add(c * cout));
                by_lane::<1>(&mut acc, &x, u.add((c + 1) * cout));
                by_lane::<2>(&mut acc, &x, u.add((c + 2) * cout));
                by_lane::<3>(&mut acc, &x, u.add((c + 3) * cout));
            }
            for (r, acc) in acc.iter().enumerate() {
                for (k, &a) in acc.iter().enumerate() {
                    vst1q_f32(m.add(r * cout + 4 * k), a);
                }
            }
        }
    }
}

/// `acc[r][k] += u[k] · x[r][λ]`: one input channel (lane λ of every tile's vector) times the
/// 16 filter values at `u`.
///
/// # Safety
/// NEON (the target's baseline); 16 values at `u`.
#[inline(always)]
unsafe fn by_lane<const LANE: i32>(
    acc: &mut [[float32x4_t; CO_VECS]; TILE_ROWS],
    x: &[float32x4_t; TILE_ROWS],
    u: *const f32,
) {
    // SAFETY: 16 values at u (the caller's contract).
    let w = unsafe { [vld1q_f32(u), vld1q_f32(u.add(4)), vld1q_f32(u.add(8)), vld1q_f32(u.add(12))] };
    for (acc, &x) in acc.iter_mut().zip(x) {
        for (a, &w) in acc.iter_mut().zip(&w) {
            // SAFETY: NEON, the target's baseline.
            *a = unsafe { vfmaq_laneq_f32::<LANE>(*a, w, x) };
        }
    }
}
