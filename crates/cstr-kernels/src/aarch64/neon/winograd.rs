//! The NEON half of the Winograd F(2×2, 3×3) kernel of NCHW planes (the driver is
//! [`crate::conv::winograd`]): 4 column tiles per vector, register blocks of all 8 channels of
//! a filter block × 3 vectors (12 tiles).
//!
//! Why 8 × 3: NEON has 32 vector registers and `fmla` by lane (`fmla v.4s, v.4s, v.s[λ]`), so
//! the 8 filter values of an input channel are two loaded vectors, not 8 broadcasts. 8 × 3
//! accumulators + 3 input vectors + 2 filter vectors = 29 registers: 24 `fmla` per input
//! channel against 4 loads, the most products per instruction that fits (8 × 4 would need 32
//! accumulators alone; 4 × 4 does 16 `fmla` per 5 loads). A chunk's 16, 32 or 48 tiles are 4,
//! 8 or 12 vectors: whole blocks of 3 and a last one of 1 or 2.

use std::arch::aarch64::*;

use crate::conv::winograd::{CHUNK_TILES, CO_BLOCK, M_ROW, Pair, PairKernel, pair_body};
use crate::isa::Level;

/// The NEON level: 4 tiles per vector, 8 channels × 12 tiles per register block.
pub(crate) struct Neon;

impl PairKernel for Neon {
    type V = float32x4_t;
    const CO_ROWS: usize = CO_BLOCK;
    const TILE_VECS: usize = 3;

    const LEVEL: Level = Level::Neon;

    unsafe fn pair(step: Pair<'_>) {
        // SAFETY: NEON is the target's baseline; the rest is the caller's contract.
        unsafe { pair_body::<Self>(step) }
    }

    #[inline(always)]
    unsafe fn register_block<const VECS: usize>(u: &[f32], c0: usize, v: *const f32, cin: usize, m: *mut f32) {
        debug_assert_eq!(c0, 0, "a NEON register block is a whole filter block");
        // SAFETY: the caller's contract: cin rows of 4·VECS values at v, 8 rows at m.
        unsafe {
            let zero = vdupq_n_f32(0.0);
            let mut acc = [[[zero; VECS]; 4]; 2];
            assert!(u.len() >= cin * CO_BLOCK, "Winograd filter block bounds");
            // One counter (pointers, not a zipped iterator): two fewer loop instructions.
            for ci in 0..cin {
                let mut x = [zero; VECS];
                for (k, x) in x.iter_mut().enumerate() {
                    *x = vld1q_f32(v.add(ci * CHUNK_TILES + 4 * k));
                }
                let w = u.as_ptr().add(ci * CO_BLOCK);
                let (w0, w1) = (vld1q_f32(w), vld1q_f32(w.add(4)));
                by_lanes(&mut acc[0], &x, w0);
                by_lanes(&mut acc[1], &x, w1);
            }
            for (c, acc) in acc.iter().flatten().enumerate() {
                for (k, &a) in acc.iter().enumerate() {
                    vst1q_f32(m.add(c * M_ROW + 4 * k), a);
                }
            }
        }
    }
}

/// `acc[λ][k] += x[k] · w[λ]` for the four lanes λ of `w` (four output channels).
///
/// # Safety
/// NEON (the target's baseline).
#[inline(always)]
unsafe fn by_lanes<const VECS: usize>(acc: &mut [[float32x4_t; VECS]; 4], x: &[float32x4_t; VECS], w: float32x4_t) {
    for (k, &x) in x.iter().enumerate() {
        // SAFETY: NEON (the caller's contract).
        unsafe {
            acc[0][k] = vfmaq_laneq_f32::<0>(acc[0][k], x, w);
            acc[1][k] = vfmaq_laneq_f32::<1>(acc[1][k], x, w);
            acc[2][k] = vfmaq_laneq_f32::<2>(acc[2][k], x, w);
            acc[3][k] = vfmaq_laneq_f32::<3>(acc[3][k], x, w);
        }
    }
}
