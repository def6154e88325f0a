//! AVX-512 kernel for the f32 linear layers: `y (+)= x·Wᵀ + b` over rows of tokens.
//!
//! The attention projections (`in_proj`, `out_proj`) and the fusion's 1×1 conv (`merge.0`)
//! all have 128 inputs. Through the `gemm` crate each call repacks the weight and first
//! copies the bias into the output; here the weight is packed once, in blocks of 16 outputs
//! stored input-major (`[out/16][in][16]`), and a register block of [`ROWS`] tokens × 64
//! outputs (24 accumulators) runs down the inputs, adding the bias as it stores. One
//! 64-output slice of the weight (32 KiB at 128 inputs) stays in L1 while every token of
//! the call goes through it. Only compiled for x86-64; callers check [`available`] first.
//!
//! Each output sums its products from zero in input order (one FMA chain), then adds the
//! bias (and, when accumulating, the old value): the order the `gemm` crate uses at these
//! depths. The KITTI disparity came out bit-identical to the `gemm` path's.

use std::arch::x86_64::*;
use std::ops::Range;

use crate::gemm::Accumulate;

const LANES: usize = 16;
/// Tokens per register block.
const ROWS: usize = 6;
/// Output vectors per register block (64 outputs).
const VECS: usize = 4;

pub use super::available;

/// Whether a call may use the kernel for `outputs` (whole vectors of outputs).
pub fn takes_outputs(outputs: &Range<usize>) -> bool {
    outputs.start.is_multiple_of(LANES) && outputs.len().is_multiple_of(LANES)
}

/// A `[out, in]` weight in blocks of 16 outputs, input-major: element (o, i) at
/// `data[(o/16)·in·16 + i·16 + o%16]`.
#[derive(Debug, Clone)]
pub struct PackedWeight {
    data: Vec<f32>,
    in_dim: usize,
    out_dim: usize,
}

impl PackedWeight {
    /// `None` unless `out_dim` is whole vectors.
    pub fn new(weight: &[f32], out_dim: usize, in_dim: usize) -> Option<Self> {
        assert_eq!(weight.len(), out_dim * in_dim, "linear weight size");
        if !out_dim.is_multiple_of(LANES) || in_dim == 0 {
            return None;
        }
        let mut data = vec![0f32; out_dim * in_dim];
        for (b, block) in data.chunks_exact_mut(in_dim * LANES).enumerate() {
            for (i, lanes) in block.chunks_exact_mut(LANES).enumerate() {
                for (lane, v) in lanes.iter_mut().enumerate() {
                    *v = weight[(b * LANES + lane) * in_dim + i];
                }
            }
        }
        Some(Self { data, in_dim, out_dim })
    }

    /// The packed blocks, `[out/16][in][16]`.
    pub(crate) fn blocks(&self) -> &[f32] {
        &self.data
    }

    pub(crate) fn in_dim(&self) -> usize {
        self.in_dim
    }

    pub(crate) fn out_dim(&self) -> usize {
        self.out_dim
    }
}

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
    let (k, n) = (p.in_dim, outputs.len());
    assert!(
        available() && takes_outputs(&outputs) && outputs.end <= p.out_dim && bias.len() == n,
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
    let first = outputs.start / LANES;
    for v0 in (0..n / LANES).step_by(VECS) {
        let vecs = (n / LANES - v0).min(VECS);
        let w = p.data[(first + v0) * k * LANES..].as_ptr();
        let b = bias[v0 * LANES..].as_ptr();
        for r0 in (0..rows).step_by(ROWS) {
            let r = (rows - r0).min(ROWS);
            // SAFETY: AVX-512F checked; `vecs` blocks of the weight from first + v0 lie inside
            // `p.data` (outputs.end ≤ out_dim); bias holds them; rows r0..r0 + r of x and of y
            // columns v0·16..(v0 + vecs)·16 are inside the buffers (asserted above).
            unsafe { call.dispatch(r, vecs, w, b, r0, v0 * LANES) };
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

macro_rules! dispatch_rows {
    ($self:ident, $r:expr, $vecs:literal, $args:tt) => {
        match $r {
            1 => $self.block::<1, $vecs> $args,
            2 => $self.block::<2, $vecs> $args,
            3 => $self.block::<3, $vecs> $args,
            4 => $self.block::<4, $vecs> $args,
            5 => $self.block::<5, $vecs> $args,
            6 => $self.block::<6, $vecs> $args,
            _ => unreachable!("register blocks hold 1 to {ROWS} rows"),
        }
    };
}

impl Call {
    /// # Safety
    /// As [`Self::block`], with `r ≤ ROWS` and `vecs ≤ VECS`.
    #[target_feature(enable = "avx512f")]
    unsafe fn dispatch(&self, r: usize, vecs: usize, w: *const f32, bias: *const f32, r0: usize, col: usize) {
        // SAFETY: forwarded contract.
        unsafe {
            match vecs {
                4 => dispatch_rows!(self, r, 4, (w, bias, r0, col)),
                3 => dispatch_rows!(self, r, 3, (w, bias, r0, col)),
                2 => dispatch_rows!(self, r, 2, (w, bias, r0, col)),
                1 => dispatch_rows!(self, r, 1, (w, bias, r0, col)),
                _ => unreachable!("register blocks hold 1 to {VECS} output vectors"),
            }
        }
    }

    /// Rows `r0..r0 + R` × outputs `col..col + 16·V` (of `y`): `w` points at the first of `V`
    /// packed 16-output blocks, `bias` at their `16·V` biases.
    ///
    /// # Safety
    /// AVX-512F; the blocks, the biases and those rows of `x` (k values) and `y` (columns
    /// `col..col + 16·V`) must lie inside their buffers.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn block<const R: usize, const V: usize>(&self, w: *const f32, bias: *const f32, r0: usize, col: usize) {
        // SAFETY: rows r0.. of `x` and `y` (from column `col`) lie inside their buffers (the
        // caller's contract), so these offsets stay inside them.
        let (x, y) = unsafe { (self.x.add(r0 * self.x_stride), self.y.add(r0 * self.y_stride + col)) };
        // SAFETY: `bias` points at the blocks' 16·V biases (the caller's contract).
        let b: [__m512; V] = std::array::from_fn(|v| unsafe { _mm512_loadu_ps(bias.add(v * LANES)) });
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        for i in 0..self.k {
            // SAFETY: input i < k of packed block v < V, 16 values at w + (v·k + i)·16 (the
            // caller's contract).
            let wv: [__m512; V] = std::array::from_fn(|v| unsafe { _mm512_loadu_ps(w.add((v * self.k + i) * LANES)) });
            for (r, acc) in acc.iter_mut().enumerate() {
                // SAFETY: value i < k of row r < R of `x`, inside the buffer (the caller's contract).
                let xb = _mm512_set1_ps(unsafe { *x.add(r * self.x_stride + i) });
                for (a, &wv) in acc.iter_mut().zip(&wv) {
                    *a = _mm512_fmadd_ps(xb, wv, *a);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (v, &a) in acc.iter().enumerate() {
                // SAFETY: columns col + 16v..+16 of row r < R of `y`, inside the buffer (the
                // caller's contract); AVX-512F is enabled in this function.
                unsafe {
                    let out = y.add(r * self.y_stride + v * LANES);
                    let base = if self.add { _mm512_add_ps(_mm512_loadu_ps(out), b[v]) } else { b[v] };
                    _mm512_storeu_ps(out, _mm512_add_ps(base, a));
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::testing::noise;

    /// `y (+)= x·Wᵀ + b` in f64.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        weight: &[f32],
        in_dim: usize,
        outputs: Range<usize>,
        bias: &[f32],
        x: &[f32],
        x_stride: usize,
        rows: usize,
        y: &mut [f64],
        y_stride: usize,
    ) {
        for r in 0..rows {
            for (j, o) in outputs.clone().enumerate() {
                let dot: f64 = (0..in_dim).map(|i| x[r * x_stride + i] as f64 * weight[o * in_dim + i] as f64).sum();
                y[r * y_stride + j] += dot + bias[j] as f64;
            }
        }
    }

    #[test]
    fn matches_naive_sums_on_random_shapes() {
        if !available() {
            eprintln!("skipped: no AVX-512");
            return;
        }
        check_against_naive(linear);
    }

    /// The signature of [`linear`] and its twins.
    pub(crate) type LinearFn =
        fn(&PackedWeight, Range<usize>, &[f32], &[f32], usize, usize, &mut [f32], usize, Accumulate);

    /// `linear` against the f64 naive sums on random shapes, both accumulation modes.
    pub(crate) fn check_against_naive(linear: LinearFn) {
        // (out, in, outputs, rows, x padding, y padding): whole and partial register blocks
        // of rows and of output vectors, strided rows, output ranges not at 0.
        let cases = [
            (384, 128, 0..384, 640, 0, 0),
            (384, 128, 128..384, 13, 128, 128),
            (128, 128, 0..128, 156, 0, 5),
            (48, 7, 16..48, 5, 3, 0),
            (16, 1, 0..16, 1, 0, 0),
            (80, 33, 0..80, 7, 2, 16),
            (32, 3, 16..32, 11, 1, 1),
        ];
        for (seed, (out_dim, in_dim, outputs, rows, x_pad, y_pad)) in cases.into_iter().enumerate() {
            let seed = seed as u64 * 10;
            let weight = noise(out_dim * in_dim, seed);
            let bias = noise(outputs.len(), seed + 1);
            let (x_stride, y_stride) = (in_dim + x_pad, outputs.len() + y_pad);
            let x = noise(rows * x_stride, seed + 2);
            let start = noise(rows * y_stride, seed + 3);
            let packed = PackedWeight::new(&weight, out_dim, in_dim).expect("whole vectors");
            for acc in [Accumulate::Overwrite, Accumulate::Add] {
                let mut got = start.clone();
                linear(&packed, outputs.clone(), &bias, &x, x_stride, rows, &mut got, y_stride, acc);
                let mut want: Vec<f64> = match acc {
                    Accumulate::Add => start.iter().map(|&v| v as f64).collect(),
                    Accumulate::Overwrite => start
                        .iter()
                        .enumerate()
                        .map(|(i, &v)| if i % y_stride < outputs.len() { 0.0 } else { v as f64 })
                        .collect(),
                };
                naive(&weight, in_dim, outputs.clone(), &bias, &x, x_stride, rows, &mut want, y_stride);
                for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
                    // in_dim products of |x|, |w| ≤ 1 rounded in f32: ≤ in_dim · 2⁻²³ each
                    assert!(
                        (g as f64 - w).abs() <= 1e-6 * (in_dim as f64 + 2.0),
                        "{out_dim}x{in_dim} {outputs:?} {acc:?}: [{i}] {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn refuses_partial_vectors() {
        assert!(PackedWeight::new(&[0.0; 24], 12, 2).is_none());
        assert!(!takes_outputs(&(8..24)) && !takes_outputs(&(0..20)) && takes_outputs(&(16..48)));
    }
}
