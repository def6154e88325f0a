//! bf16 values and the rounding contract every bf16 kernel keeps, at every level with a bf16
//! dot product ([`crate::isa::Bf16Dot`]: AVX512-BF16, AMX-BF16, Arm FEAT_BF16).
//!
//! # The contract
//! - **Inputs** (weights, activations, attention probabilities and values) are rounded f32 →
//!   bf16 to nearest, ties to even ([`to_bf16`]). The vector conversions (`vcvtneps2bf16`,
//!   `bfcvt`) round the same way, except that inputs below f32's normal range (|x| < 1.2e-38)
//!   become zero; no finite input of the model is that small and non-zero in a way that
//!   matters, so the naive twins use [`to_bf16`].
//! - **Products** of pairs of bf16 values are exact in f32 (8-bit significands), and are
//!   **summed in f32**, from zero or from the bias, in the order the instruction gives.
//! - **Naive twins** round their inputs with [`to_bf16`] and sum the products in f64. A kernel
//!   of depth `k` then differs from its twin by at most `k` f32 roundings of partial sums, each
//!   ≤ 2⁻²⁴ of the sum of the magnitudes: the tests allow [`sum_tolerance`]`(k, Σ|terms|)`,
//!   `(k + 2)·2⁻²³·Σ|terms|` (twice the bound, for the order of additions inside one
//!   instruction, which the vendors' documents leave loose).
//!
//! Pairs: the dot-product instructions take two consecutive inputs per 32-bit lane, the lower
//! input in the low half ([`pair`]); an odd depth is padded with a zero input.

/// f32 → bf16, rounding to nearest even (finite inputs).
pub fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    ((bits + 0x7fff + ((bits >> 16) & 1)) >> 16) as u16
}

pub fn from_bf16(x: u16) -> f32 {
    f32::from_bits((x as u32) << 16)
}

/// `x` rounded to the nearest bf16, as an f32 (what the naive twins multiply).
pub fn round(x: f32) -> f32 {
    from_bf16(to_bf16(x))
}

/// Two bf16 values in one 32-bit lane, `low` (the even input) in bits 0..16.
pub fn pair(low: f32, high: f32) -> u32 {
    to_bf16(low) as u32 | (to_bf16(high) as u32) << 16
}

/// Rounds `x` into pairs (`out.len() == x.len().div_ceil(2)`; an odd tail pairs with zero).
pub fn round_pairs(x: &[f32], out: &mut [u32]) {
    assert_eq!(out.len(), x.len().div_ceil(2), "bf16 pairs");
    let mut chunks = x.chunks_exact(2);
    for (o, c) in out.iter_mut().zip(chunks.by_ref()) {
        *o = pair(c[0], c[1]);
    }
    if let [last] = chunks.remainder() {
        out[x.len() / 2] = pair(*last, 0.0);
    }
}

/// What a bf16 kernel of depth `k` may differ from its naive twin by, where `abs_sum` is the
/// sum of the magnitudes of its terms (products, bias, old value): see the module header.
pub fn sum_tolerance(k: usize, abs_sum: f64) -> f64 {
    (k as f64 + 2.0) * f64::powi(2.0, -23) * abs_sum + 1e-30
}

/// The AVX512-BF16 conversions of 16 lanes and of rows (`vcvtneps2bf16`), shared by the
/// `avx512` and `amx` kernels.
#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use std::arch::x86_64::*;

    use super::to_bf16;

    /// [`round16_packed`] widened: the bf16 bits in the low half of each 32-bit lane, for the
    /// kernels that interleave two rows into pairs.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(crate) fn round16(x: __m512) -> __m512i {
        _mm512_cvtepu16_epi32(round16_packed(x))
    }

    /// [`to_bf16`] on 16 lanes, packed: one `vcvtneps2bf16`, the same round-to-nearest-even
    /// except that inputs below f32's normal range (under 1.2e-38) become zero.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(crate) fn round16_packed(x: __m512) -> __m256i {
        // SAFETY: __m256bh and __m256i are both 256 bits of plain integers.
        unsafe { std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(x)) }
    }

    /// Rounds `valid` rows of `k` values of `x` (rows at `x_stride`) to bf16 into `dst`
    /// (`[rows, padded_k]`); the inputs past `k` and the rows past `valid` are zero.
    #[target_feature(enable = "avx512f,avx512bf16")]
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn round_rows(
        x: &[f32],
        x_stride: usize,
        valid: usize,
        k: usize,
        rows: usize,
        padded_k: usize,
        dst: &mut [u16],
    ) {
        for r in 0..rows {
            let out = &mut dst[r * padded_k..(r + 1) * padded_k];
            if r >= valid {
                out.fill(0);
                continue;
            }
            let row = &x[r * x_stride..][..k];
            let full = k / 16 * 16;
            for i in (0..full).step_by(16) {
                // SAFETY: i + 16 ≤ k ≤ row.len() and ≤ out.len().
                unsafe {
                    _mm256_storeu_si256(
                        out.as_mut_ptr().add(i).cast(),
                        round16_packed(_mm512_loadu_ps(row.as_ptr().add(i))),
                    );
                }
            }
            for i in full..k {
                out[i] = to_bf16(row[i]);
            }
            out[k..].fill(0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between bf16 1.0 and 1 + 2^-7: ties go to the even mantissa (1.0).
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
        assert_eq!(round(1.0 + 1.0 / 128.0 + 1.0 / 512.0), 1.0 + 1.0 / 128.0);
    }

    #[test]
    fn pairs_put_the_even_input_low_and_pad_odd_rows_with_zero() {
        assert_eq!(pair(1.0, -2.0), 0x3f80 | 0xc000 << 16);
        let mut out = [0u32; 2];
        round_pairs(&[1.0, 2.0, 3.0], &mut out);
        assert_eq!(out, [pair(1.0, 2.0), to_bf16(3.0) as u32]);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_vector_conversion_rounds_like_the_scalar_one() {
        if !std::arch::is_x86_feature_detected!("avx512bf16") {
            eprintln!("skipped: the vector conversion needs AVX512-BF16 (this CPU lacks it)");
            return;
        }
        let x: Vec<f32> = crate::testing::noise(37, 5).iter().map(|v| v * 1e3).collect();
        let mut dst = vec![1u16; 3 * 40];
        // SAFETY: AVX512-BF16 (checked above) implies AVX-512F.
        unsafe { x86::round_rows(&x, 37, 1, 37, 3, 40, &mut dst) };
        let want: Vec<u16> = x.iter().map(|&v| to_bf16(v)).collect();
        assert_eq!(&dst[..37], &want[..]);
        assert!(dst[37..].iter().all(|&v| v == 0));
    }
}
