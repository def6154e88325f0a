//! AVX2+FMA twin of the f32 linear kernel (`x86_64/avx512/linear.rs`), with the same entry points and
//! the same packed weight (`[out/16][in][16]`: each 16-output block is two 8-lane vectors per
//! input here). A register block of [`ROWS`] tokens × 16 outputs (12 accumulators) runs down
//! the inputs, adding the bias as it stores. Each output sums its products from zero in input
//! order, then adds the bias (and, when accumulating, the old value): the AVX-512 kernel's
//! order, so both give the same outputs. Only compiled for x86-64; callers check [`available`]
//! first.

use std::arch::x86_64::*;
use std::ops::Range;

use crate::gemm::Accumulate;
pub use crate::x86_64::avx512::linear::{PackedWeight, takes_outputs};

const LANES: usize = 8;
/// Outputs per packed block of the weight.
const BLOCK: usize = 16;
/// Tokens per register block.
const ROWS: usize = 6;
/// Output vectors per register block (one packed block).
const VECS: usize = BLOCK / LANES;

pub use super::available;

/// For `rows` rows of `x` (row stride `x_stride`), writes or adds outputs `outputs` (plus
/// their `bias`) into `y` (row stride `y_stride`). Single-threaded.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    p: &PackedWeight,
    outputs: Range<usize>,
    bias: &[f32],
    x: &[f32],
    x_stride: usize,
    rows: usize,
    y: &mut [f32],
    y_stride: usize,
    acc: Accumulate,
) {
    let (k, n) = (p.in_dim(), outputs.len());
    assert!(
        available() && takes_outputs(&outputs) && outputs.end <= p.out_dim() && bias.len() == n,
        "linear kernel outputs"
    );
    if rows == 0 || n == 0 {
        return;
    }
    assert!(
        x_stride >= k && y_stride >= n && x.len() >= (rows - 1) * x_stride + k && y.len() >= (rows - 1) * y_stride + n,
        "linear kernel buffers"
    );
    let call = Call { k, x: x.as_ptr(), x_stride, y: y.as_mut_ptr(), y_stride, add: acc == Accumulate::Add };
    let first = outputs.start / BLOCK;
    for b in 0..n / BLOCK {
        let w = p.blocks()[(first + b) * k * BLOCK..].as_ptr();
        let bias = bias[b * BLOCK..].as_ptr();
        for r0 in (0..rows).step_by(ROWS) {
            let r = (rows - r0).min(ROWS);
            // SAFETY: AVX2+FMA checked; block first + b of the weight lies inside the packed
            // data (outputs.end ≤ out_dim); bias holds its 16 values; rows r0..r0 + r of x and
            // of y columns b·16..(b + 1)·16 are inside the buffers (asserted above).
            unsafe { call.dispatch(r, w, bias, r0, b * BLOCK) };
        }
    }
}

/// The buffers of one [`linear`] call.
struct Call {
    k: usize,
    x: *const f32,
    x_stride: usize,
    y: *mut f32,
    y_stride: usize,
    add: bool,
}

impl Call {
    /// # Safety
    /// As [`Self::block`], with `r ≤ ROWS`.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn dispatch(&self, r: usize, w: *const f32, bias: *const f32, r0: usize, col: usize) {
        // SAFETY: forwarded contract.
        unsafe {
            match r {
                1 => self.block::<1>(w, bias, r0, col),
                2 => self.block::<2>(w, bias, r0, col),
                3 => self.block::<3>(w, bias, r0, col),
                4 => self.block::<4>(w, bias, r0, col),
                5 => self.block::<5>(w, bias, r0, col),
                6 => self.block::<6>(w, bias, r0, col),
                _ => unreachable!("register blocks hold 1 to {ROWS} rows"),
            }
        }
    }

    /// Rows `r0..r0 + R` × outputs `col..col + 16` (of `y`): `w` points at one packed 16-output
    /// block, `bias` at its 16 biases.
    ///
    /// # Safety
    /// AVX2 and FMA; the block, the biases and those rows of `x` (k values) and `y` (columns
    /// `col..col + 16`) must lie inside their buffers.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn block<const R: usize>(&self, w: *const f32, bias: *const f32, r0: usize, col: usize) {
        // SAFETY: rows r0.. of `x` and `y` (from column `col`) lie inside their buffers (the
        // caller's contract), so these offsets stay inside them.
        let (x, y) = unsafe { (self.x.add(r0 * self.x_stride), self.y.add(r0 * self.y_stride + col)) };
        // SAFETY: `bias` points at the block's 16 biases (the caller's contract).
        let b: [__m256; VECS] = std::array::from_fn(|v| unsafe { _mm256_loadu_ps(bias.add(v * LANES)) });
        let mut acc = [[_mm256_setzero_ps(); VECS]; R];
        for i in 0..self.k {
            // SAFETY: input i < k of the packed block, 16 values at w + i·16 (the caller's contract).
            let wv: [__m256; VECS] = std::array::from_fn(|v| unsafe { _mm256_loadu_ps(w.add(i * BLOCK + v * LANES)) });
            for (r, acc) in acc.iter_mut().enumerate() {
                // SAFETY: value i < k of row r < R of `x`, inside the buffer (the caller's contract).
                let xb = _mm256_set1_ps(unsafe { *x.add(r * self.x_stride + i) });
                for (a, &wv) in acc.iter_mut().zip(&wv) {
                    *a = _mm256_fmadd_ps(xb, wv, *a);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (v, &a) in acc.iter().enumerate() {
                // SAFETY: columns col + 8v..+8 of row r < R of `y`, inside the buffer (the
                // caller's contract); AVX2 is enabled in this function.
                unsafe {
                    let out = y.add(r * self.y_stride + v * LANES);
                    let base = if self.add { _mm256_add_ps(_mm256_loadu_ps(out), b[v]) } else { b[v] };
                    _mm256_storeu_ps(out, _mm256_add_ps(base, a));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    #[test]
    fn matches_naive_sums_on_random_shapes() {
        if !available() {
            eprintln!("skipped: no AVX2+FMA");
            return;
        }
        crate::x86_64::avx512::linear::tests::check_against_naive(linear);
    }

    #[test]
    fn gives_the_avx512_kernels_outputs() {
        if !available() || !crate::x86_64::avx512::linear::available() {
            eprintln!("skipped: needs AVX2+FMA and AVX-512");
            return;
        }
        let (out_dim, in_dim, rows) = (128, 128, 23);
        let weight = noise(out_dim * in_dim, 91);
        let (bias, x) = (noise(out_dim, 92), noise(rows * in_dim, 93));
        let packed = PackedWeight::new(&weight, out_dim, in_dim).expect("whole vectors");
        let mut got = vec![0f32; rows * out_dim];
        let mut want = got.clone();
        linear(&packed, 0..out_dim, &bias, &x, in_dim, rows, &mut got, out_dim, Accumulate::Overwrite);
        let avx512 = crate::x86_64::avx512::linear::linear;
        avx512(&packed, 0..out_dim, &bias, &x, in_dim, rows, &mut want, out_dim, Accumulate::Overwrite);
        assert_eq!(got, want);
    }
}
