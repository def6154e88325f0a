//! LayerNorm over the channels of token rows, in f32 like PyTorch, compiled per level.

use rayon::prelude::*;

use crate::par;

use crate::fast_math::multiversion;
use crate::isa::Isa;
#[cfg(target_arch = "aarch64")]
use crate::isa::Level;

/// Rows per parallel task.
const ROWS_PER_TASK: usize = 256;

/// Normalises each row of `weight.len()` channels of `x` into `out` (same length):
/// `(v − mean)/√(var + eps)·weight + bias`, rows in parallel.
pub fn layer_norm(isa: Isa, x: &[f32], out: &mut [f32], weight: &[f32], bias: &[f32], eps: f32) {
    let dim = weight.len();
    assert_eq!(x.len(), out.len(), "layer norm buffers");
    assert!(dim > 0 && bias.len() == dim && x.len().is_multiple_of(dim), "layer norm of {dim} channels");
    let rows = out.par_chunks_mut(dim * ROWS_PER_TASK).zip(x.par_chunks(dim * ROWS_PER_TASK));
    par::for_each("layer_norm", rows, |(out, x)| normalize_rows(isa, x, out, weight, bias, eps));
}

/// Σ of `values` in 16 lane sums (a serial f32 sum would not vectorise).
#[inline(always)]
fn lane_sum(values: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks = values.chunks_exact(16);
    for chunk in &mut chunks {
        lanes.iter_mut().zip(chunk).for_each(|(l, &v)| *l += f(v));
    }
    chunks.remainder().iter().map(|&v| f(v)).sum::<f32>() + lanes.iter().sum::<f32>()
}

/// Σ of a row, for its mean: [`lane_sum`] of the values themselves, the same additions in the
/// same order at every level. At `neon` the 16 lanes are four NEON vectors: LLVM's SLP pass
/// leaves this plain sum as 16 scalar `fadd`s on aarch64 (the variance pass, with a multiply
/// in it, it does vectorise; docs/aarch64-evidence/math.md).
#[inline(always)]
#[cfg_attr(not(target_arch = "aarch64"), allow(unused_variables))]
fn row_sum(isa: Isa, row: &[f32]) -> f32 {
    #[cfg(target_arch = "aarch64")]
    if isa.has(Level::Neon) {
        return neon_lane_sum(row);
    }
    lane_sum(row, |v| v)
}

/// [`lane_sum`] of the values themselves, lane `k` in vector `k / 4`, lane `k % 4`.
#[cfg(target_arch = "aarch64")]
#[inline(always)]
fn neon_lane_sum(values: &[f32]) -> f32 {
    use std::arch::aarch64::float32x4_t;

    use crate::simd::F32Vector;

    let mut chunks = values.chunks_exact(16);
    let mut lanes = [0f32; 16];
    // SAFETY: NEON is part of the aarch64 baseline; each load reads 4 of a chunk's 16 values
    // and each store writes 4 of `lanes`' 16.
    unsafe {
        let mut sums = [float32x4_t::zero(); 4];
        for chunk in &mut chunks {
            for (q, sum) in sums.iter_mut().enumerate() {
                *sum = sum.add(float32x4_t::load(chunk.as_ptr().add(4 * q)));
            }
        }
        for (q, sum) in sums.iter().enumerate() {
            sum.store(lanes.as_mut_ptr().add(4 * q));
        }
    }
    chunks.remainder().iter().sum::<f32>() + lanes.iter().sum::<f32>()
}

multiversion! {
/// LayerNorm of each `weight.len()`-channel row of `x` into `out`.
fn normalize_rows(isa: Isa, x: &[f32], out: &mut [f32], weight: &[f32], bias: &[f32], eps: f32) {
    let dim = weight.len();
    for (o, row) in out.chunks_mut(dim).zip(x.chunks(dim)) {
        let n = dim as f32;
        let mean = row_sum(isa, row) / n;
        let var = lane_sum(row, |v| (v - mean) * (v - mean)) / n;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &g), &b) in o.iter_mut().zip(row).zip(weight).zip(bias) {
            *o = (v - mean) * inv * g + b;
        }
    }
}
}

/// The naive twin: f64 statistics.
#[cfg(any(test, feature = "reference"))]
pub fn reference(x: &[f32], weight: &[f32], bias: &[f32], eps: f64) -> Vec<f32> {
    let dim = weight.len();
    x.chunks(dim)
        .flat_map(|row| {
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / dim as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / dim as f64;
            let inv = 1.0 / (var + eps).sqrt();
            row.iter()
                .zip(weight)
                .zip(bias)
                .map(move |((&v, &g), &b)| ((v as f64 - mean) * inv * g as f64 + b as f64) as f32)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    #[test]
    fn layer_norm_matches_f64_statistics_at_every_level() {
        for (seed, (rows, dim)) in [(1, 1), (3, 5), (300, 128), (7, 17), (513, 16), (5, 50)].into_iter().enumerate() {
            let seed = seed as u64 * 10;
            let (x, weight, bias) = (noise(rows * dim, seed), noise(dim, seed + 1), noise(dim, seed + 2));
            let want = reference(&x, &weight, &bias, 1e-5);
            let mut first: Option<Vec<f32>> = None;
            for isa in Isa::available() {
                let mut got = vec![f32::NAN; x.len()];
                layer_norm(isa, &x, &mut got, &weight, &bias, 1e-5);
                let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0f32, f32::max);
                assert!(worst < 1e-5, "{isa} {rows}x{dim}: max |Δ| {worst}");
                // Every level computes the same f32 operations in the same order.
                let first = first.get_or_insert_with(|| got.clone());
                assert!(first.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa} {rows}x{dim} differs");
            }
        }
    }
}
