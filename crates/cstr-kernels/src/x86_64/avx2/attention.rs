//! The AVX2+FMA level's half of the blocked attention kernel (`attention/blocked.rs`, which has
//! the scheme and the driver), for CPUs without AVX-512: 8 lanes and 16 registers.
//!
//! Blocks of 8 queries × 8 keys keep their logits in 8 accumulators, one group of 8 shifts
//! (every row shares the two encoding loads of a channel); the value product accumulates
//! 4 rows × 16 channels (8 accumulators). Each logit is summed over the channels in the AVX-512
//! level's order; the softmax sums 8 lanes instead of 16. `e^x` builds `2^n` in the exponent
//! bits and gives 0 below −87.34, where `2^n` would leave f32's normal range. Only compiled for
//! x86-64.

use std::arch::x86_64::*;

use crate::attention::blocked::{Blocking, Buffers, Head, Kernel, Task};
use crate::isa::Level;

/// The AVX2+FMA level of the kernel.
pub(crate) struct Avx2;

/// Its blocking (`QUERIES, SHIFTS, GROUPS, VALUE_ROWS, VALUE_VECS`): 8 queries per block of
/// logits, each with its own key shift (one group); values in blocks of 4 rows × 2 vectors (16
/// channels, two blocks per head).
type Blocks = Blocking<Avx2, 8, 8, 1, 4, 2>;

impl Kernel for Avx2 {
    type V = __m256;
    /// The smallest argument whose `2^n` is a normal f32; below, 0.
    const LEVEL: Level = Level::Avx2;
    const EXP_FLOOR: f32 = -87.336_55;

    #[inline(always)]
    unsafe fn round(x: __m256) -> __m256 {
        // SAFETY: AVX (the trait's contract).
        unsafe { _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x) }
    }

    #[inline(always)]
    unsafe fn scale(p: __m256, n: __m256, x: __m256) -> __m256 {
        // SAFETY: AVX2 (the trait's contract).
        unsafe {
            let underflow = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(Self::EXP_FLOOR));
            let biased = _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127));
            let pow2 = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(biased));
            _mm256_andnot_ps(underflow, _mm256_mul_ps(p, pow2))
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn run(h: &Head, bufs: &mut Buffers, task: Task<'_>) {
        // SAFETY: AVX2 and FMA are enabled here; the rest is the caller's contract.
        unsafe { Blocks::run(h, bufs, task) }
    }
}
