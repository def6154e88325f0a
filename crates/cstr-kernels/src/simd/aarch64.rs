//! [`F32Vector`] for the `neon` level: `float32x4_t`. NEON has no masked loads, so the masked
//! forms copy the mask's lanes one by one (they run only at the ends of rows).

use std::arch::aarch64::*;

use super::F32Vector;

/// Lanes `lo..hi` of a 4-lane vector.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LaneRange {
    lo: usize,
    hi: usize,
}

impl F32Vector for float32x4_t {
    const LANES: usize = 4;
    type Mask = LaneRange;

    #[inline(always)]
    unsafe fn zero() -> Self {
        // SAFETY: NEON (the trait's contract; part of the aarch64 baseline).
        unsafe { vdupq_n_f32(0.0) }
    }

    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        // SAFETY: NEON.
        unsafe { vdupq_n_f32(x) }
    }

    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: NEON, 4 values at p (the trait's contract).
        unsafe { vld1q_f32(p) }
    }

    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: NEON, 4 values at p (the trait's contract).
        unsafe { vst1q_f32(p, self) }
    }

    #[inline(always)]
    unsafe fn add(self, b: Self) -> Self {
        // SAFETY: NEON.
        unsafe { vaddq_f32(self, b) }
    }

    #[inline(always)]
    unsafe fn sub(self, b: Self) -> Self {
        // SAFETY: NEON.
        unsafe { vsubq_f32(self, b) }
    }

    #[inline(always)]
    unsafe fn mul(self, b: Self) -> Self {
        // SAFETY: NEON.
        unsafe { vmulq_f32(self, b) }
    }

    #[inline(always)]
    unsafe fn max(self, b: Self) -> Self {
        // SAFETY: NEON.
        unsafe { vmaxq_f32(self, b) }
    }

    #[inline(always)]
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self {
        // SAFETY: NEON (`fmla`: c + a·b, rounded once).
        unsafe { vfmaq_f32(c, a, b) }
    }

    #[inline(always)]
    unsafe fn neg_mul_add(a: Self, b: Self, c: Self) -> Self {
        // SAFETY: NEON (`fmls`: c − a·b, rounded once).
        unsafe { vfmsq_f32(c, a, b) }
    }

    #[inline(always)]
    unsafe fn range_mask(start: isize, end: isize) -> Self::Mask {
        let lo = (-start).clamp(0, 4) as usize;
        let hi = (end - start).clamp(0, 4) as usize;
        LaneRange { lo, hi: hi.max(lo) }
    }

    #[inline(always)]
    unsafe fn load_masked(mask: Self::Mask, p: *const f32) -> Self {
        let mut lanes = [0f32; 4];
        for (lane, x) in lanes.iter_mut().enumerate().take(mask.hi).skip(mask.lo) {
            // SAFETY: a lane of the mask (the trait's contract).
            *x = unsafe { *p.wrapping_add(lane) };
        }
        // SAFETY: NEON; 4 values on the stack.
        unsafe { vld1q_f32(lanes.as_ptr()) }
    }

    #[inline(always)]
    unsafe fn store_masked(self, mask: Self::Mask, p: *mut f32) {
        let mut lanes = [0f32; 4];
        // SAFETY: NEON; 4 values on the stack.
        unsafe { vst1q_f32(lanes.as_mut_ptr(), self) };
        for (lane, &x) in lanes.iter().enumerate().take(mask.hi).skip(mask.lo) {
            // SAFETY: a lane of the mask (the trait's contract).
            unsafe { *p.wrapping_add(lane) = x };
        }
    }

    #[inline(always)]
    unsafe fn reduce_add(self) -> f32 {
        // SAFETY: NEON (`faddp` pairs, then the last pair).
        unsafe { vaddvq_f32(self) }
    }

    #[inline(always)]
    unsafe fn reduce_max(self) -> f32 {
        // SAFETY: NEON.
        unsafe { vmaxvq_f32(self) }
    }

    #[inline(always)]
    unsafe fn deinterleave(a: Self, b: Self) -> (Self, Self) {
        // SAFETY: NEON (`uzp1`, `uzp2`).
        unsafe { (vuzp1q_f32(a, b), vuzp2q_f32(a, b)) }
    }

    #[inline(always)]
    unsafe fn interleave(a: Self, b: Self) -> (Self, Self) {
        // SAFETY: NEON (`zip1`, `zip2`).
        unsafe { (vzip1q_f32(a, b), vzip2q_f32(a, b)) }
    }
}
