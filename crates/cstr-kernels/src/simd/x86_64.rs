//! [`F32Vector`] for the x86-64 levels: `__m256` at `avx2` (AVX2 + FMA), `__m512` at `avx512`
//! (AVX-512F). Each method is the intrinsic the level's kernels used before they shared their
//! drivers, so the instructions, and the bits, are unchanged.

use std::arch::x86_64::*;

use super::F32Vector;

impl F32Vector for __m256 {
    const LANES: usize = 8;
    /// All bits set in a lane that is in the set (`vmaskmovps`'s form).
    type Mask = __m256i;

    #[inline(always)]
    unsafe fn zero() -> Self {
        // SAFETY: AVX (the trait's contract).
        unsafe { _mm256_setzero_ps() }
    }

    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        // SAFETY: AVX (the trait's contract).
        unsafe { _mm256_set1_ps(x) }
    }

    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: AVX, 8 values at p (the trait's contract).
        unsafe { _mm256_loadu_ps(p) }
    }

    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: AVX, 8 values at p (the trait's contract).
        unsafe { _mm256_storeu_ps(p, self) }
    }

    #[inline(always)]
    unsafe fn add(self, b: Self) -> Self {
        // SAFETY: AVX (the trait's contract).
        unsafe { _mm256_add_ps(self, b) }
    }

    #[inline(always)]
    unsafe fn sub(self, b: Self) -> Self {
        // SAFETY: AVX (the trait's contract).
        unsafe { _mm256_sub_ps(self, b) }
    }

    #[inline(always)]
    unsafe fn mul(self, b: Self) -> Self {
        // SAFETY: AVX (the trait's contract).
        unsafe { _mm256_mul_ps(self, b) }
    }

    #[inline(always)]
    unsafe fn max(self, b: Self) -> Self {
        // SAFETY: AVX (the trait's contract).
        unsafe { _mm256_max_ps(self, b) }
    }

    #[inline(always)]
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self {
        // SAFETY: FMA (the trait's contract).
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }

    #[inline(always)]
    unsafe fn neg_mul_add(a: Self, b: Self, c: Self) -> Self {
        // SAFETY: FMA (the trait's contract).
        unsafe { _mm256_fnmadd_ps(a, b, c) }
    }

    #[inline(always)]
    unsafe fn range_mask(start: isize, end: isize) -> Self::Mask {
        let lo = (-start).clamp(0, 8) as i32;
        let hi = (end - start).clamp(0, 8) as i32;
        // SAFETY: AVX2 (the trait's contract).
        unsafe {
            let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let from_lo = _mm256_cmpgt_epi32(lane, _mm256_set1_epi32(lo - 1));
            let below_hi = _mm256_cmpgt_epi32(_mm256_set1_epi32(hi), lane);
            _mm256_and_si256(from_lo, below_hi)
        }
    }

    #[inline(always)]
    unsafe fn load_masked(mask: Self::Mask, p: *const f32) -> Self {
        // SAFETY: AVX, the mask's lanes at p (the trait's contract); masked-off lanes are not
        // accessed by `vmaskmovps`.
        unsafe { _mm256_maskload_ps(p, mask) }
    }

    #[inline(always)]
    unsafe fn store_masked(self, mask: Self::Mask, p: *mut f32) {
        // SAFETY: as in `load_masked`.
        unsafe { _mm256_maskstore_ps(p, mask, self) }
    }

    /// Halves, then pairs, then the last pair.
    #[inline(always)]
    unsafe fn reduce_add(self) -> f32 {
        // SAFETY: AVX and SSE3 (the trait's contract).
        unsafe {
            let half = _mm_add_ps(_mm256_castps256_ps128(self), _mm256_extractf128_ps::<1>(self));
            let pairs = _mm_add_ps(half, _mm_movehl_ps(half, half));
            _mm_cvtss_f32(_mm_add_ss(pairs, _mm_movehdup_ps(pairs)))
        }
    }

    #[inline(always)]
    unsafe fn reduce_max(self) -> f32 {
        // SAFETY: AVX and SSE3 (the trait's contract).
        unsafe {
            let half = _mm_max_ps(_mm256_castps256_ps128(self), _mm256_extractf128_ps::<1>(self));
            let pairs = _mm_max_ps(half, _mm_movehl_ps(half, half));
            _mm_cvtss_f32(_mm_max_ss(pairs, _mm_movehdup_ps(pairs)))
        }
    }

    #[inline(always)]
    unsafe fn deinterleave(a: Self, b: Self) -> (Self, Self) {
        // SAFETY: AVX2 (the trait's contract).
        unsafe {
            // In-lane shuffles give (a0 a2 b0 b2 | a4 a6 b4 b6); the 64-bit permute restores the order.
            let even = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
            let odd = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
            // No closure: it would not inherit the caller's target features.
            (
                _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(even))),
                _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(odd))),
            )
        }
    }

    #[inline(always)]
    unsafe fn interleave(a: Self, b: Self) -> (Self, Self) {
        // SAFETY: AVX (the trait's contract).
        unsafe {
            // (a0 b0 a1 b1 | a4 ..) and (a2 .. | a6 ..): the halves in column order.
            let (lo, hi) = (_mm256_unpacklo_ps(a, b), _mm256_unpackhi_ps(a, b));
            (_mm256_permute2f128_ps::<0x20>(lo, hi), _mm256_permute2f128_ps::<0x31>(lo, hi))
        }
    }
}

impl F32Vector for __m512 {
    const LANES: usize = 16;
    type Mask = __mmask16;

    #[inline(always)]
    unsafe fn zero() -> Self {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_setzero_ps() }
    }

    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_set1_ps(x) }
    }

    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: AVX-512F, 16 values at p (the trait's contract).
        unsafe { _mm512_loadu_ps(p) }
    }

    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: AVX-512F, 16 values at p (the trait's contract).
        unsafe { _mm512_storeu_ps(p, self) }
    }

    #[inline(always)]
    unsafe fn add(self, b: Self) -> Self {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_add_ps(self, b) }
    }

    #[inline(always)]
    unsafe fn sub(self, b: Self) -> Self {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_sub_ps(self, b) }
    }

    #[inline(always)]
    unsafe fn mul(self, b: Self) -> Self {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_mul_ps(self, b) }
    }

    #[inline(always)]
    unsafe fn max(self, b: Self) -> Self {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_max_ps(self, b) }
    }

    #[inline(always)]
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_fmadd_ps(a, b, c) }
    }

    #[inline(always)]
    unsafe fn neg_mul_add(a: Self, b: Self, c: Self) -> Self {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_fnmadd_ps(a, b, c) }
    }

    #[inline(always)]
    unsafe fn range_mask(start: isize, end: isize) -> Self::Mask {
        let lo = (-start).clamp(0, 16);
        let hi = (end - start).clamp(0, 16);
        if hi <= lo { 0 } else { ((((1u32 << hi) - 1) >> lo) << lo) as __mmask16 }
    }

    #[inline(always)]
    unsafe fn load_masked(mask: Self::Mask, p: *const f32) -> Self {
        // SAFETY: AVX-512F, the mask's lanes at p (the trait's contract); masked-off lanes are
        // not accessed and raise no fault.
        unsafe { _mm512_maskz_loadu_ps(mask, p) }
    }

    #[inline(always)]
    unsafe fn store_masked(self, mask: Self::Mask, p: *mut f32) {
        // SAFETY: as in `load_masked`.
        unsafe { _mm512_mask_storeu_ps(p, mask, self) }
    }

    #[inline(always)]
    unsafe fn reduce_add(self) -> f32 {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_reduce_add_ps(self) }
    }

    #[inline(always)]
    unsafe fn reduce_max(self) -> f32 {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_reduce_max_ps(self) }
    }

    #[inline(always)]
    unsafe fn deinterleave(a: Self, b: Self) -> (Self, Self) {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe {
            let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
            let odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
            (_mm512_permutex2var_ps(a, even, b), _mm512_permutex2var_ps(a, odd, b))
        }
    }

    #[inline(always)]
    unsafe fn interleave(a: Self, b: Self) -> (Self, Self) {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe {
            let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
            let hi = _mm512_add_epi32(lo, _mm512_set1_epi32(8));
            (_mm512_permutex2var_ps(a, lo, b), _mm512_permutex2var_ps(a, hi, b))
        }
    }
}
