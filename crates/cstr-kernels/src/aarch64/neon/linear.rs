//! The `neon` level's halves of the packed linear kernel ([`crate::linear::driver`]): 4-lane
//! `float32x4_t` vectors, register blocks of 5 tokens × 4 vectors (one packed 16-output block),
//! and its own form of the products: `fmla` by element; and the same block in bf16 on Arm
//! FEAT_BF16, `bfdot` by element ([`NeonBf16`]).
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

use super::bf16::{Pairs, dot, dot_lane, round_into};
use crate::isa::Level;
use crate::linear::driver::{Bf16Linear, Call, DotStep, Elem, LinearLevel, drive, product_step, weight_offset};
use crate::simd::F32Vector;

/// The NEON level.
pub(crate) struct Neon;

/// Packed elements per step of the by-element loop (the lanes of a token register: 4 inputs,
/// or 4 pairs of inputs).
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
        // SAFETY: forwarded contract.
        unsafe { products_by_lane::<Self, R, V>(x, x_stride, w, k) }
    }
}

/// A NEON product step with a by-element form: `acc + w·x[LANE]`, the token's element in lane
/// `LANE` of a register of 4 (`fmla` by element for f32, `bfdot` by element for bf16 pairs).
pub(crate) trait ByLane: DotStep<Acc = float32x4_t> {
    /// # Safety
    /// The level's CPU features.
    unsafe fn lane_dot<const LANE: i32>(acc: float32x4_t, w: Self::W, x: Self::W) -> float32x4_t;
}

impl ByLane for float32x4_t {
    #[inline(always)]
    unsafe fn lane_dot<const LANE: i32>(acc: float32x4_t, w: float32x4_t, x: float32x4_t) -> float32x4_t {
        // SAFETY: NEON (`fmla` by element: acc + w·x[LANE], rounded once).
        unsafe { vfmaq_laneq_f32::<LANE>(acc, w, x) }
    }
}

/// The NEON levels' products of a register block: one load of 4 elements per token serves 4
/// steps by element, the elements past the last whole 4 take the driver's broadcast step.
/// Each sum runs from zero in element order, as the driver's generic loop.
///
/// # Safety
/// As [`LinearLevel::products`].
#[inline(always)]
unsafe fn products_by_lane<L, const R: usize, const V: usize>(
    x: *const Elem<L>,
    x_stride: usize,
    w: *const Elem<L>,
    k: usize,
) -> [[float32x4_t; V]; R]
where
    L: LinearLevel<V = float32x4_t, Step: ByLane>,
{
    // SAFETY: NEON.
    let mut acc = [[unsafe { float32x4_t::zero() }; V]; R];
    let whole = k / STEP * STEP;
    for i0 in (0..whole).step_by(STEP) {
        // SAFETY: elements i0..i0 + 4 ≤ k of row r < R of `x` (the caller's contract).
        let xv: [_; R] = std::array::from_fn(|r| unsafe { L::Step::load_w(x.add(r * x_stride + i0)) });
        // SAFETY: elements i0..i0 + 4 of the block's vectors (the caller's contract).
        unsafe {
            lane_step::<L, 0, R, V>(&mut acc, &xv, w, k, i0);
            lane_step::<L, 1, R, V>(&mut acc, &xv, w, k, i0 + 1);
            lane_step::<L, 2, R, V>(&mut acc, &xv, w, k, i0 + 2);
            lane_step::<L, 3, R, V>(&mut acc, &xv, w, k, i0 + 3);
        }
    }
    for i in whole..k {
        // SAFETY: element i < k (the caller's contract).
        unsafe { product_step::<L, R, V>(&mut acc, x, x_stride, w, k, i) };
    }
    acc
}

/// Element `i` of a register block's products, the tokens' elements in lane `LANE` of `xv`.
///
/// # Safety
/// The level's CPU features; element i of the V weight vectors at `w` inside the packed data.
#[inline(always)]
unsafe fn lane_step<L, const LANE: i32, const R: usize, const V: usize>(
    acc: &mut [[float32x4_t; V]; R],
    xv: &[<L::Step as DotStep>::W; R],
    w: *const Elem<L>,
    k: usize,
    i: usize,
) where
    L: LinearLevel<V = float32x4_t, Step: ByLane>,
{
    // SAFETY: element i of the block's vectors (the caller's contract).
    let wv: [_; V] = std::array::from_fn(|v| unsafe { L::Step::load_w(w.add(weight_offset::<L>(v, i, k))) });
    for (acc, &x) in acc.iter_mut().zip(xv) {
        for (a, &wv) in acc.iter_mut().zip(&wv) {
            // SAFETY: the level's features (the caller's contract).
            *a = unsafe { L::Step::lane_dot::<LANE>(*a, wv, x) };
        }
    }
}

/// The `neon` level with FEAT_BF16 ([`crate::isa::Bf16Dot::NeonBf16`]): the f32 level's
/// blocking with a pair of bf16 inputs per packed element.
///
/// Why `bfdot` by element, the f32 level's form: `bfdot v.4s, w.8h, x.2h[λ]` adds to each of
/// 4 outputs the products of its pair of weights with pair λ of a token register, so one
/// `ldr q` of a token's 8 rounded inputs serves 4 pair steps, as `fmla` by element serves 4
/// inputs. 5 tokens × 4 vectors: 20 accumulators, 5 token registers and the 4 weight registers
/// of a pair step (a 64-byte row of the packed block) make 29 of the 32. Per 8 inputs: 80
/// `bfdot` (640 multiply-adds, twice the f32 block's per instruction) for 5 + 8 loads.
/// `bfmmla` (2 × 4 by 4 × 2 per instruction, twice again on cores that issue it as fast)
/// would take another packing (pairs of tokens × 4 inputs), not the driver's common one.
pub(crate) struct NeonBf16;

/// A pair of bf16 inputs per 32-bit lane: `bfdot` by vector (the driver's broadcast step, for
/// the pairs past the last whole 4) and by element.
pub(crate) struct PairsNeon;

impl ByLane for PairsNeon {
    #[inline(always)]
    unsafe fn lane_dot<const LANE: i32>(acc: float32x4_t, w: Pairs, x: Pairs) -> float32x4_t {
        // SAFETY: FEAT_BF16 (the trait's contract).
        unsafe { dot_lane::<LANE>(acc, w, x) }
    }
}

impl DotStep for PairsNeon {
    type Acc = float32x4_t;
    type E = u32;
    type W = Pairs;

    #[inline(always)]
    unsafe fn load_w(p: *const u32) -> Pairs {
        // SAFETY: 4 pairs at p (the trait's contract).
        unsafe { vld1q_u32(p) }
    }

    #[inline(always)]
    unsafe fn splat_x(x: u32) -> Pairs {
        // SAFETY: NEON.
        unsafe { vdupq_n_u32(x) }
    }

    #[inline(always)]
    unsafe fn dot(acc: float32x4_t, x: Pairs, w: Pairs) -> float32x4_t {
        // SAFETY: FEAT_BF16 (the trait's contract).
        unsafe { dot(acc, w, x) }
    }
}

impl LinearLevel for NeonBf16 {
    type V = float32x4_t;
    type Step = PairsNeon;
    const LEVEL: Level = Level::Neon;
    const ROWS: usize = 5;
    const VECS: usize = 4;

    fn available() -> bool {
        super::bf16_available()
    }

    #[target_feature(enable = "bf16")]
    unsafe fn run(call: &Call<'_, u32>) {
        // SAFETY: FEAT_BF16 is enabled here (NEON is baseline); the rest is the caller's contract.
        unsafe { drive::<Self>(call) }
    }

    #[inline(always)]
    unsafe fn products<const R: usize, const V: usize>(
        x: *const u32,
        x_stride: usize,
        w: *const u32,
        k: usize,
    ) -> [[float32x4_t; V]; R] {
        // SAFETY: forwarded contract.
        unsafe { products_by_lane::<Self, R, V>(x, x_stride, w, k) }
    }
}

impl Bf16Linear for NeonBf16 {
    fn round_rows(x: &[f32], x_stride: usize, rows: usize, k: usize, dst: &mut [u32]) {
        let pairs = k.div_ceil(2);
        assert!(super::bf16_available(), "FEAT_BF16 kernel on a CPU without it");
        assert!(rows == 0 || x.len() >= (rows - 1) * x_stride + k && dst.len() >= rows * pairs, "bf16 rows");
        for (r, row) in dst.chunks_exact_mut(pairs).take(rows).enumerate() {
            // An odd last input pairs with zero.
            row[pairs - 1] = 0;
            // SAFETY: FEAT_BF16 (asserted); k values of row r of `x` and the k halves of the
            // row's pairs (u32 pairs are two u16, little-endian: the even input low).
            unsafe { round_into(x[r * x_stride..].as_ptr(), k, row.as_mut_ptr().cast::<u16>()) };
        }
    }
}
