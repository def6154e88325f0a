//! Arm FEAT_BF16 (Armv8.6: `bfdot`, `bfcvtn`) for the `neon` level's bf16 kernels
//! ([`crate::isa::Bf16Dot::NeonBf16`]): the few instructions they use, in `asm!` because Rust's
//! NEON bf16 intrinsics (`vbfdotq_laneq_f32` and kin) are unstable (Rust 1.96). Like
//! [`crate::simd::F32Vector`]'s methods, the wrappers are `#[inline(always)]` without CPU
//! features of their own: they are compiled into a kernel's `#[target_feature(enable =
//! "bf16")]` entry, which runs only where [`super::bf16_available`] holds.
//!
//! # The arithmetic
//! A q register holds 8 bf16 values, 4 pairs: pair p (32-bit lane p) is halves 2p (low, the
//! even input) and 2p + 1, the layout of [`crate::bf16::pair`]. `bfdot` adds to each f32 lane
//! the two products of its pairs. The products of two bf16 values are exact in f32; without
//! FEAT_EBF16's `FPCR.EBF` (which Linux leaves clear) the two additions round to odd and flush
//! subnormals, so a `bfdot` sum differs from an exact one by up to 2 f32 ulps per instruction,
//! inside [`crate::bf16::sum_tolerance`]. `bfcvtn` rounds f32 to bf16 to nearest, ties to
//! even (the FPCR's mode, which Linux leaves at nearest): [`crate::bf16::to_bf16`] on every
//! normal value. Inputs below f32's normal range, which `bfcvtn` would round to bf16
//! subnormals (Linux leaves `FPCR.FZ` clear), become zeros of their sign first, as x86's
//! `vcvtneps2bf16` makes them: the one conversion [`crate::bf16`] states for every level.

use std::arch::aarch64::*;
use std::arch::asm;

/// 4 pairs of bf16 values (8 halves).
pub(crate) type Pairs = uint32x4_t;

/// `acc[λ] += w[λ]·x[LANE]`, pair by pair: for each of the 4 outputs λ, the dot product of its
/// pair in `w` with pair `LANE` of `x` (`bfdot acc.4s, w.8h, x.2h[LANE]`).
///
/// # Safety
/// FEAT_BF16.
#[inline(always)]
pub(crate) unsafe fn dot_lane<const LANE: i32>(acc: float32x4_t, w: Pairs, x: Pairs) -> float32x4_t {
    let mut acc = acc;
    // SAFETY: registers only; FEAT_BF16 (the caller's contract).
    unsafe {
        asm!(
            "bfdot {acc:v}.4s, {w:v}.8h, {x:v}.2h[{lane}]",
            acc = inout(vreg) acc, w = in(vreg) w, x = in(vreg) x, lane = const LANE,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    acc
}

/// `acc[λ] += a[λ]·b[λ]`, pair by pair (`bfdot acc.4s, a.8h, b.8h`).
///
/// # Safety
/// FEAT_BF16.
#[inline(always)]
pub(crate) unsafe fn dot(acc: float32x4_t, a: Pairs, b: Pairs) -> float32x4_t {
    let mut acc = acc;
    // SAFETY: registers only; FEAT_BF16 (the caller's contract).
    unsafe {
        asm!(
            "bfdot {acc:v}.4s, {a:v}.8h, {b:v}.8h",
            acc = inout(vreg) acc, a = in(vreg) a, b = in(vreg) b,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    acc
}

/// `x` with its values below f32's normal range made zeros of their sign (`facgt`, `bic`).
///
/// # Safety
/// NEON.
#[inline(always)]
unsafe fn flush_subnormals(x: float32x4_t) -> float32x4_t {
    // SAFETY: NEON.
    unsafe {
        let tiny = vcaltq_f32(x, vdupq_n_f32(f32::MIN_POSITIVE));
        let magnitude = vandq_u32(tiny, vdupq_n_u32(0x7fff_ffff));
        vreinterpretq_f32_u32(vbicq_u32(vreinterpretq_u32_f32(x), magnitude))
    }
}

/// 8 f32 values rounded to bf16: `lo`'s 4 in halves 0..4, `hi`'s in halves 4..8 (so 8
/// consecutive inputs become their 4 pairs), by `bfcvtn` and `bfcvtn2` (subnormals flushed).
///
/// # Safety
/// FEAT_BF16.
#[inline(always)]
pub(crate) unsafe fn round8(lo: float32x4_t, hi: float32x4_t) -> Pairs {
    let out: Pairs;
    // SAFETY: registers only; FEAT_BF16 (the caller's contract).
    unsafe {
        asm!(
            "bfcvtn {out:v}.4h, {lo:v}.4s",
            "bfcvtn2 {out:v}.8h, {hi:v}.4s",
            out = out(vreg) out, lo = in(vreg) flush_subnormals(lo), hi = in(vreg) flush_subnormals(hi),
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    out
}

/// Lane-wise pairs `(lo[λ], hi[λ])` of 4 values each rounded to bf16 (`lo` in the low half of
/// each 32-bit lane), by two `bfcvtn` and a `zip1`.
///
/// # Safety
/// FEAT_BF16.
#[inline(always)]
pub(crate) unsafe fn round_pairs(lo: float32x4_t, hi: float32x4_t) -> Pairs {
    let (low, high): (uint16x8_t, uint16x8_t);
    // SAFETY: registers only; FEAT_BF16 (the caller's contract).
    unsafe {
        asm!(
            "bfcvtn {low:v}.4h, {lo:v}.4s",
            "bfcvtn {high:v}.4h, {hi:v}.4s",
            low = out(vreg) low, high = out(vreg) high,
            lo = in(vreg) flush_subnormals(lo), hi = in(vreg) flush_subnormals(hi),
            options(pure, nomem, nostack, preserves_flags),
        );
        vreinterpretq_u32_u16(vzip1q_u16(low, high))
    }
}

/// Rounds `n` values of `src` into `dst` as bf16 (8 at a time by `bfcvtn`, subnormals
/// flushed; the tail by [`crate::bf16::to_bf16`]).
///
/// # Safety
/// FEAT_BF16; `n` values at `src` and at `dst`.
#[target_feature(enable = "bf16")]
pub(crate) unsafe fn round_into(src: *const f32, n: usize, dst: *mut u16) {
    let whole = n / 8 * 8;
    for i in (0..whole).step_by(8) {
        // SAFETY: values i..i + 8 ≤ n of both buffers (the caller's contract).
        unsafe {
            let pairs = round8(vld1q_f32(src.add(i)), vld1q_f32(src.add(i + 4)));
            vst1q_u16(dst.add(i), vreinterpretq_u16_u32(pairs));
        }
    }
    for i in whole..n {
        // SAFETY: i < n (the caller's contract).
        let x = unsafe { *src.add(i) };
        let x = if x.is_subnormal() { 0f32.copysign(x) } else { x };
        // SAFETY: i < n (the caller's contract).
        unsafe { *dst.add(i) = crate::bf16::to_bf16(x) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bf16::{pair, round, to_bf16};
    use crate::testing::noise;

    fn lanes(v: float32x4_t) -> [f32; 4] {
        let mut out = [0f32; 4];
        // SAFETY: 4 values.
        unsafe { vst1q_f32(out.as_mut_ptr(), v) };
        out
    }

    fn lanes_u32(v: Pairs) -> [u32; 4] {
        let mut out = [0u32; 4];
        // SAFETY: 4 values.
        unsafe { vst1q_u32(out.as_mut_ptr(), v) };
        out
    }

    fn pairs(p: [u32; 4]) -> Pairs {
        // SAFETY: 4 values.
        unsafe { vld1q_u32(p.as_ptr()) }
    }

    #[test]
    fn conversions_round_like_the_scalar_twin_and_dots_sum_pairs() {
        if !crate::aarch64::neon::bf16_available() {
            eprintln!("skipped: this CPU lacks FEAT_BF16");
            return;
        }
        // SAFETY: FEAT_BF16, checked just above.
        unsafe { check_conversions_and_dots() }
    }

    /// The checks, compiled with FEAT_BF16 (the wrappers' instructions assemble only there).
    #[target_feature(enable = "bf16")]
    unsafe fn check_conversions_and_dots() {
        let x: Vec<f32> = noise(67, 3).iter().map(|v| v * 300.0).collect();
        let mut got = vec![0u16; x.len()];
        // SAFETY: FEAT_BF16 (checked); 67 values each.
        unsafe { round_into(x.as_ptr(), x.len(), got.as_mut_ptr()) };
        assert_eq!(got, x.iter().map(|&v| to_bf16(v)).collect::<Vec<_>>());
        // Ties to even, as the scalar rounding.
        let ties = [1.0 + 1.0 / 256.0, 1.0 + 3.0 / 256.0, -2.5, 0.0, 1e-40, -1e-45, f32::MIN_POSITIVE, 4.0];
        let mut got = [0u16; 8];
        // SAFETY: FEAT_BF16 (checked); 8 values each.
        unsafe { round_into(ties.as_ptr(), 8, got.as_mut_ptr()) };
        assert_eq!(got[..4], [0x3f80, 0x3f82, to_bf16(-2.5), 0]);
        // Subnormals become zeros of their sign; the smallest normal stays.
        assert_eq!(got[4..7], [0, 0x8000, to_bf16(f32::MIN_POSITIVE)]);
        // SAFETY: FEAT_BF16 (checked); 4 values each.
        let interleaved = unsafe { lanes_u32(round_pairs(vld1q_f32(ties.as_ptr()), vld1q_f32(ties.as_ptr().add(4)))) };
        let flushed = |x: f32| if x.is_subnormal() { 0f32.copysign(x) } else { x };
        let want: Vec<u32> = (0..4).map(|l| pair(ties[l], flushed(ties[l + 4]))).collect();
        assert_eq!(interleaved[..], want[..], "pairs (lo, hi) per lane");

        let w = [pair(1.5, -2.0), pair(0.25, 3.0), pair(-1.0, -1.0), pair(7.0, 0.5)];
        let xs = [pair(2.0, 1.0), pair(-4.0, 0.5), pair(0.0, 8.0), pair(3.0, 3.0)];
        let w_f = |l: usize| (round(f32::from_bits(w[l] << 16)), round(f32::from_bits(w[l] & 0xffff_0000)));
        let x_f = |l: usize| (f32::from_bits(xs[l] << 16), f32::from_bits(xs[l] & 0xffff_0000));
        // SAFETY: FEAT_BF16 (checked).
        let (by_lane, by_vector) = unsafe {
            let acc = vdupq_n_f32(0.5);
            (lanes(dot_lane::<2>(acc, pairs(w), pairs(xs))), lanes(dot(acc, pairs(w), pairs(xs))))
        };
        for l in 0..4 {
            let ((w0, w1), (a0, a1), (b0, b1)) = (w_f(l), x_f(2), x_f(l));
            assert_eq!(by_lane[l], 0.5 + w0 * a0 + w1 * a1, "lane {l} by element");
            assert_eq!(by_vector[l], 0.5 + w0 * b0 + w1 * b1, "lane {l} by vector");
        }
    }
}
