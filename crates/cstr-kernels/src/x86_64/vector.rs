//! The f32 vector of each x86-64 level (`__m256` at `avx2`, `__m512` at `avx512`) behind one
//! trait, so that a kernel's loops and transforms are written once for both levels and only
//! its register blocks per level.
//!
//! The methods are `#[inline(always)]` wrappers of one intrinsic each, without a
//! `#[target_feature]` of their own: code generic over [`F32Vector`] must itself be
//! `#[inline(always)]` and reached from a level's `#[target_feature]` function, where the
//! intrinsics inline as if written there (the same instructions in the same order).

use std::arch::x86_64::*;

/// An f32 vector of one level and the operations the shared kernels need.
///
/// # Safety
/// Every method needs the CPU features of its level: AVX for `__m256`, AVX-512F for
/// `__m512`; pointers must be valid for `LANES` values.
pub(crate) trait F32Vector: Copy {
    /// f32 values per vector.
    const LANES: usize;
    /// All lanes zero.
    unsafe fn zero() -> Self;
    /// `LANES` values from `p` (unaligned).
    unsafe fn load(p: *const f32) -> Self;
    /// `self` to `LANES` values at `p` (unaligned).
    unsafe fn store(self, p: *mut f32);
    /// Lane-wise `self + b`.
    unsafe fn add(self, b: Self) -> Self;
    /// Lane-wise `self − b`.
    unsafe fn sub(self, b: Self) -> Self;
}

/// The impl for one level's vector type and intrinsics.
macro_rules! f32_vector {
    ($vector:ty, $lanes:literal, $setzero:ident, $loadu:ident, $storeu:ident, $add:ident, $sub:ident) => {
        impl F32Vector for $vector {
            const LANES: usize = $lanes;

            #[inline(always)]
            unsafe fn zero() -> Self {
                // SAFETY: the level's features (the trait's contract).
                unsafe { $setzero() }
            }

            #[inline(always)]
            unsafe fn load(p: *const f32) -> Self {
                // SAFETY: the level's features, LANES values at p (the trait's contract).
                unsafe { $loadu(p) }
            }

            #[inline(always)]
            unsafe fn store(self, p: *mut f32) {
                // SAFETY: the level's features, LANES values at p (the trait's contract).
                unsafe { $storeu(p, self) }
            }

            #[inline(always)]
            unsafe fn add(self, b: Self) -> Self {
                // SAFETY: the level's features (the trait's contract).
                unsafe { $add(self, b) }
            }

            #[inline(always)]
            unsafe fn sub(self, b: Self) -> Self {
                // SAFETY: the level's features (the trait's contract).
                unsafe { $sub(self, b) }
            }
        }
    };
}

f32_vector!(__m256, 8, _mm256_setzero_ps, _mm256_loadu_ps, _mm256_storeu_ps, _mm256_add_ps, _mm256_sub_ps);
f32_vector!(__m512, 16, _mm512_setzero_ps, _mm512_loadu_ps, _mm512_storeu_ps, _mm512_add_ps, _mm512_sub_ps);
