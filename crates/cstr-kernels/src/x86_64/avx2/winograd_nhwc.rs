//! AVX2+FMA twin of the channels-last Winograd F(2×2, 3×3) kernel (`x86_64/avx512/winograd_nhwc.rs`), with
//! the same entry points and filters: lanes along the channels (8 here), the per-frequency
//! products in 6-tile × 16-channel register blocks (12 accumulators). The task split, the
//! transforms and the product loops are the AVX-512 kernel's own code (its `Kernel` trait); each
//! sum runs over the input channels in its order, so the outputs are the same. Only compiled for
//! x86-64; callers check [`takes`].

use std::arch::x86_64::*;

use crate::x86_64::avx512::winograd_nhwc::{Filters, Kernel, TILE_ROWS, Task, conv2d_same_on, task};

const LANES: usize = 8;
/// Output vectors of a register block (6 tiles × 2: 12 accumulators).
const CO_VECS: usize = 2;

/// Whether [`conv2d_same`] takes a convolution with these channels on this CPU: the channel
/// multiples of the AVX-512 kernel (16 in, 64 out), so both take the same convolutions.
pub fn takes(cin: usize, cout: usize) -> bool {
    cin.is_multiple_of(16) && cout.is_multiple_of(64) && super::available()
}

/// The 3×3 "same" convolution of `x` `[batch, h, w, cin]` into `out` `[batch, h, w, cout]`,
/// plus `bias`.
pub fn conv2d_same(x: &[f32], filters: &Filters, bias: &[f32], batch: usize, h: usize, w: usize, out: &mut [f32]) {
    conv2d_same_on::<Avx2>(x, filters, bias, batch, h, w, out);
}

/// The AVX2+FMA level: 8 lanes, 6 tiles × 16 channels per register block.
struct Avx2;

impl Kernel for Avx2 {
    type V = __m256;
    const CO_VECS: usize = CO_VECS;

    fn takes(cin: usize, cout: usize) -> bool {
        takes(cin, cout)
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn task(t: Task<'_>) {
        // SAFETY: AVX2 and FMA are enabled here; the rest is the caller's contract.
        unsafe { task::<Self>(t) }
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn register_block(v: *const f32, u: *const f32, cin: usize, cout: usize, m: *mut f32) {
        let mut acc = [[_mm256_setzero_ps(); CO_VECS]; TILE_ROWS];
        for ci in 0..cin {
            // SAFETY: row ci of u, 16 values from co (the caller's contract).
            let w: [__m256; CO_VECS] =
                std::array::from_fn(|k| unsafe { _mm256_loadu_ps(u.add(ci * cout + k * LANES)) });
            for (r, acc) in acc.iter_mut().enumerate() {
                // SAFETY: value ci of tile row r.
                let x = _mm256_set1_ps(unsafe { *v.add(r * cin + ci) });
                for (a, &w) in acc.iter_mut().zip(&w) {
                    *a = _mm256_fmadd_ps(x, w, *a);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (k, &a) in acc.iter().enumerate() {
                // SAFETY: tile row r, 16 values from co (the caller's contract).
                unsafe { _mm256_storeu_ps(m.add(r * cout + k * LANES), a) };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::x86_64::avx512::winograd_nhwc::tests::check_conv;

    #[test]
    fn matches_the_naive_convolution_on_random_shapes() {
        if !super::super::available() {
            eprintln!("skipped: no AVX2+FMA");
            return;
        }
        check_conv(conv2d_same);
    }
}
