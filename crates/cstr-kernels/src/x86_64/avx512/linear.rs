//! The `avx512` level's halves of the packed linear kernel ([`crate::linear::driver`]): 16-lane
//! `__m512` vectors, register blocks of 6 tokens × 4 vectors (64 outputs: 24 accumulators, 4
//! weight vectors and a broadcast of the 32 registers), compiled with AVX-512F; and the same
//! block in bf16 on AVX512-BF16 (one `vdpbf16ps` per vector and pair of inputs).

use std::arch::x86_64::*;

use crate::isa::Level;
use crate::linear::driver::{Bf16Linear, Call, DotStep, LinearLevel, drive};

/// The AVX-512F level.
pub(crate) struct Avx512;

impl LinearLevel for Avx512 {
    type V = __m512;
    type Step = __m512;
    const LEVEL: Level = Level::Avx512;
    const ROWS: usize = 6;
    const VECS: usize = 4;

    #[target_feature(enable = "avx512f")]
    unsafe fn run(call: &Call<'_>) {
        // SAFETY: AVX-512F is enabled here; the rest is the caller's contract.
        unsafe { drive::<Self>(call) }
    }
}

/// The `avx512` level with AVX512-BF16 ([`crate::isa::Bf16Dot::Avx512Bf16`]): bf16 pairs.
pub(crate) struct Avx512Bf16;

/// A pair of bf16 inputs per 32-bit lane: `acc += x₀·w₀ + x₁·w₁` per lane by `vdpbf16ps`.
pub(crate) struct PairsBf16;

impl DotStep for PairsBf16 {
    type Acc = __m512;
    type E = u32;
    type W = __m512bh;

    #[inline(always)]
    unsafe fn load_w(p: *const u32) -> __m512bh {
        // SAFETY: AVX-512F, 16 pairs at p (the trait's contract); __m512i and __m512bh are both
        // 512 bits of plain integers.
        unsafe { std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(p.cast())) }
    }

    #[inline(always)]
    unsafe fn splat_x(x: u32) -> __m512bh {
        // SAFETY: AVX-512F (the trait's contract); as in `load`.
        unsafe { std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(x as i32)) }
    }

    #[inline(always)]
    unsafe fn dot(acc: __m512, x: __m512bh, w: __m512bh) -> __m512 {
        // SAFETY: AVX512-BF16 (the trait's contract).
        unsafe { _mm512_dpbf16_ps(acc, x, w) }
    }
}

impl LinearLevel for Avx512Bf16 {
    type V = __m512;
    type Step = PairsBf16;
    const LEVEL: Level = Level::Avx512;
    const ROWS: usize = 6;
    const VECS: usize = 4;

    fn available() -> bool {
        crate::x86_64::avx512::bf16_available()
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn run(call: &Call<'_, u32>) {
        // SAFETY: AVX-512F and AVX512-BF16 are enabled here; the rest is the caller's contract.
        unsafe { drive::<Self>(call) }
    }
}

impl Bf16Linear for Avx512Bf16 {
    fn round_rows(x: &[f32], x_stride: usize, rows: usize, k: usize, dst: &mut [u32]) {
        let pairs = k.div_ceil(2);
        assert!(crate::x86_64::avx512::bf16_available(), "AVX512-BF16 kernel on a CPU without it");
        assert!(rows == 0 || x.len() >= (rows - 1) * x_stride + k && dst.len() >= rows * pairs, "bf16 rows");
        // SAFETY: u32 pairs are two u16 each, little-endian (the even input low).
        let dst16 = unsafe { std::slice::from_raw_parts_mut(dst.as_mut_ptr().cast::<u16>(), dst.len() * 2) };
        // SAFETY: AVX512-BF16 checked above; bounds asserted.
        unsafe { crate::bf16::x86::round_rows(x, x_stride, rows, k, rows, 2 * pairs, dst16) };
    }
}
