//! The `neon` level's half of the packed linear kernel ([`crate::linear::driver`]): 4-lane
//! `float32x4_t` vectors, register blocks of 5 tokens × 4 vectors (one packed 16-output block),
//! and its own form of the products: `fmla` by element.
//!
//! Why 5 × 4 and by element: NEON has 32 vector registers and an `fmla` that takes its
//! multiplier from one lane of another register. Loading 4 consecutive inputs of each token in
//! one `ldr q` then serves 4 input steps, instead of one broadcast load per token and input.
//! 5 × 4 = 20 accumulators, the 5 token vectors and the 4 weight vectors of an input (a 64-byte
//! row of the packed block, two `ldp q`) make 29 registers; 6 tokens would need 34 (spills).
//! Four vectors are one packed block, so the weight rows a block reads are contiguous (the
//! common packing). Per 4 inputs: 80 `fmla` (320 useful FMAs) for 5 + 8 loads. Each sum still
//! runs from zero in input order, one rounding per product, so the outputs are the generic
//! loop's. NEON is part of the aarch64 baseline: the entry needs no `#[target_feature]`.

use std::arch::aarch64::*;

use crate::isa::Level;
use crate::linear::driver::{Call, LinearLevel, drive, product_step, weight_offset};
use crate::simd::F32Vector;

/// The NEON level.
pub(crate) struct Neon;

/// Inputs per step of the by-element loop (the lanes of a token vector).
const STEP: usize = 4;

impl LinearLevel for Neon {
    type V = float32x4_t;
    type Step = float32x4_t;
    const LEVEL: Level = Level::Neon;
    const ROWS: usize = 5;
    const VECS: usize = 4;

    unsafe fn run(call: &Call<'_>) {
        // SAFETY: NEON is baseline on aarch64; the rest is the caller's contract.
        unsafe { drive::<Self>(call) }
    }

    #[inline(always)]
    unsafe fn products<const R: usize, const V: usize>(
        x: *const f32,
        x_stride: usize,
        w: *const f32,
        k: usize,
    ) -> [[float32x4_t; V]; R] {
        // SAFETY: NEON.
        let mut acc = [[unsafe { float32x4_t::zero() }; V]; R];
        let whole = k / STEP * STEP;
        for i0 in (0..whole).step_by(STEP) {
            // SAFETY: values i0..i0 + 4 ≤ k of row r < R of `x` (the caller's contract).
            let xv: [float32x4_t; R] = std::array::from_fn(|r| unsafe { vld1q_f32(x.add(r * x_stride + i0)) });
            // SAFETY: inputs i0..i0 + 4 of the block's vectors (the caller's contract).
            unsafe {
                lane_step::<0, R, V>(&mut acc, &xv, w, k, i0);
                lane_step::<1, R, V>(&mut acc, &xv, w, k, i0 + 1);
                lane_step::<2, R, V>(&mut acc, &xv, w, k, i0 + 2);
                lane_step::<3, R, V>(&mut acc, &xv, w, k, i0 + 3);
            }
        }
        for i in whole..k {
            // SAFETY: input i < k (the caller's contract).
            unsafe { product_step::<Self, R, V>(&mut acc, x, x_stride, w, k, i) };
        }
        acc
    }
}

/// Input `i` of a register block's products, the token values in lane `LANE` of `xv`.
///
/// # Safety
/// Input i of the V weight vectors at `w` inside the packed data.
#[inline(always)]
unsafe fn lane_step<const LANE: i32, const R: usize, const V: usize>(
    acc: &mut [[float32x4_t; V]; R],
    xv: &[float32x4_t; R],
    w: *const f32,
    k: usize,
    i: usize,
) {
    // SAFETY: input i of the block's vectors (the caller's contract).
    let wv: [float32x4_t; V] = std::array::from_fn(|v| unsafe { vld1q_f32(w.add(weight_offset::<Neon>(v, i, k))) });
    for (acc, &x) in acc.iter_mut().zip(xv) {
        for (a, &wv) in acc.iter_mut().zip(&wv) {
            // SAFETY: NEON (`fmla` by element: a + wv·x[LANE], rounded once).
            *a = unsafe { vfmaq_laneq_f32::<LANE>(*a, wv, x) };
        }
    }
}
