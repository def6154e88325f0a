//! The NEON level's half of the blocked attention kernel (`attention/blocked.rs`, which has the
//! scheme and the driver): 4 lanes and 32 registers.
//!
//! # The blocking
//! Blocks of 16 queries × 4 keys: four groups of four shifts. Per channel the block loads 4 key
//! windows and 4 × 2 encoding vectors and broadcasts 16 queries, for 32 FMAs and 16 adds; its
//! registers are the 16 accumulators, the 8 encodings, a key window, its sum with an encoding
//! and a broadcast query (27 of 32). Fewer shifts per group would cost an encoding pair per
//! group and more would cost key loads (the loads per channel are `2·GROUPS + SHIFTS`, least at
//! 4 × 4 for 16 queries); four shifts also keep the masked blocks at the ends of a row (which
//! copy their lanes one by one, NEON having no masked loads) to three. Eight queries would use
//! half the registers and load more per FMA (8 vector loads for 16 FMAs rather than 12 for 32).
//! The value product takes 4 rows × 16 channels (16 accumulators, 4 value vectors): per key,
//! 4 vector loads and 4 broadcasts for 16 FMAs.
//!
//! `e^x` rounds with `frintn` and builds `2^n` in the exponent bits, 0 below −87.34 as in the
//! portable [`crate::fast_math::exp`] (within an ulp of it: this one fuses its multiply-adds).

use std::arch::aarch64::*;

use super::bf16;
use crate::attention::blocked::{Bf16, Blocking, Buffers, F32, Head, Kernel, PairDot, Task};
use crate::isa::Level;

/// The NEON level of the kernel.
pub(crate) struct Neon;

/// Its blocking (`QUERIES, SHIFTS, GROUPS, VALUE_ROWS, VALUE_VECS`, see the module docs): 16
/// queries per block of logits in 4 groups of 4 key shifts (rows r, r + 4, r + 8, r + 12 read
/// the same keys); values in blocks of 4 rows × 4 vectors (16 channels, two blocks per head).
type Blocks = Blocking<Neon, 16, 4, 4, 4, 4>;

impl Kernel for Neon {
    type V = float32x4_t;
    /// The smallest argument whose `2^n` is a normal f32; below, 0.
    const LEVEL: Level = Level::Neon;
    const EXP_FLOOR: f32 = -87.336_55;

    #[inline(always)]
    unsafe fn round(x: float32x4_t) -> float32x4_t {
        // SAFETY: NEON (`frintn`: to nearest, ties to even).
        unsafe { vrndnq_f32(x) }
    }

    #[inline(always)]
    unsafe fn scale(p: float32x4_t, n: float32x4_t, x: float32x4_t) -> float32x4_t {
        // SAFETY: NEON.
        unsafe {
            let underflow = vcltq_f32(x, vdupq_n_f32(Self::EXP_FLOOR));
            let biased = vaddq_s32(vcvtq_s32_f32(n), vdupq_n_s32(127));
            let pow2 = vreinterpretq_f32_s32(vshlq_n_s32::<23>(biased));
            vreinterpretq_f32_u32(vbicq_u32(vreinterpretq_u32_f32(vmulq_f32(p, pow2)), underflow))
        }
    }

    unsafe fn run(h: &Head, bufs: &mut Buffers, task: Task<'_>) {
        // SAFETY: NEON is part of the aarch64 baseline; the rest is the caller's contract.
        unsafe { Blocks::run::<F32>(h, bufs, task) }
    }
}

/// FEAT_BF16: `bfdot` (vector form) sums the two products of each lane's pair into its f32
/// lane, 8 multiply-adds per instruction where an `fmla` does 4. The f32 level's blocking: 16
/// accumulators of logits take 3 `bfdot` per channel pair (48 per block and pair, where f32
/// takes 32 FMAs and 16 additions per channel), the value product 4 rows × 16 channels per
/// pair of keys.
impl PairDot for Neon {
    fn pair_dot_available() -> bool {
        super::bf16_available()
    }

    #[inline(always)]
    unsafe fn dot_pairs(acc: float32x4_t, a: float32x4_t, b: float32x4_t) -> float32x4_t {
        // SAFETY: FEAT_BF16 (the trait's contract); the lanes hold bf16 pairs.
        unsafe { bf16::dot(acc, vreinterpretq_u32_f32(a), vreinterpretq_u32_f32(b)) }
    }

    #[inline(always)]
    unsafe fn round_pairs(lo: float32x4_t, hi: float32x4_t) -> float32x4_t {
        // SAFETY: FEAT_BF16 (the trait's contract).
        unsafe { vreinterpretq_f32_u32(bf16::round_pairs(lo, hi)) }
    }

    /// `bfcvtn` and `bfcvtn2`: `a`'s 4 values in halves 0..4, `b`'s in 4..8, the pairs in order.
    #[inline(always)]
    unsafe fn round_consecutive(a: float32x4_t, b: float32x4_t) -> float32x4_t {
        // SAFETY: FEAT_BF16 (the trait's contract).
        unsafe { vreinterpretq_f32_u32(bf16::round8(a, b)) }
    }

    #[target_feature(enable = "bf16")]
    unsafe fn run_bf16(h: &Head, bufs: &mut Buffers, task: Task<'_>) {
        // SAFETY: FEAT_BF16 is enabled here (NEON is baseline); the rest is the caller's contract.
        unsafe { Blocks::run::<Bf16>(h, bufs, task) }
    }
}
