//! Log-domain Sinkhorn with dustbins (the regression head's optimal transport), compiled per
//! level: exponentials in f32 (the vectorisable [`crate::fast_math::exp`]), sums in f64, every
//! loop branch-free so that it vectorises.

use crate::fast_math::{exp, max_of, multiversion};
use crate::isa::Isa;

/// Σ e^(x − shift) over `values`, exponentials in f32, sums in f64 (16 lanes, so that it
/// vectorises).
#[inline(always)]
fn sum_exp(values: &[f32], shift: f32) -> f64 {
    let mut lanes = [0f64; 16];
    let mut chunks = values.chunks_exact(16);
    for chunk in &mut chunks {
        for (lane, &x) in lanes.iter_mut().zip(chunk) {
            *lane += exp(x - shift) as f64;
        }
    }
    chunks.remainder().iter().map(|&x| exp(x - shift) as f64).sum::<f64>() + lanes.iter().sum::<f64>()
}

/// Log-sum-exp of a slice; `−inf` for an all-`−inf` input.
#[inline(always)]
fn log_sum_exp(values: &[f32]) -> f32 {
    let max = max_of(values);
    if max == f32::NEG_INFINITY {
        return f32::NEG_INFINITY;
    }
    max + sum_exp(values, max).ln() as f32
}

/// The transport plan of one row: `logits` `[w, w]` (left × right) bordered by a dustbin row
/// and column of `phi`, log marginals `log([1,…,1, w]/(2w))`, `iterations` rounds (v first,
/// then u), returned as `exp(S + u + v + log 2w)`, `[w+1, w+1]`.
pub fn optimal_transport(isa: Isa, logits: &[f32], w: usize, phi: f32, iterations: usize) -> Vec<f32> {
    assert!(w > 0 && logits.len() == w * w, "optimal transport of {} logits as {w}x{w}", logits.len());
    sinkhorn(isa, logits, w, phi, iterations)
}

multiversion! {
fn sinkhorn(isa: Isa, logits: &[f32], w: usize, phi: f32, iterations: usize) -> Vec<f32> {
    let n = w + 1;
    let mut s = vec![phi; n * n];
    for i in 0..w {
        s[i * n..i * n + w].copy_from_slice(&logits[i * w..(i + 1) * w]);
    }
    let log_inner = (1.0 / (2.0 * w as f64)).ln() as f32;
    let log_bin = (w as f64 / (2.0 * w as f64)).ln() as f32;
    let log_marginal = |k: usize| if k < w { log_inner } else { log_bin };
    let mut u = vec![0f32; n];
    let mut v = vec![0f32; n];
    let mut col_max = vec![0f32; n];
    let mut col_sum = vec![0f64; n];
    let mut shifted = vec![0f32; n];
    for _ in 0..iterations {
        // v_j = log ν_j − LSE_i(S_ij + u_i): column reductions, done row by row for locality.
        col_max.fill(f32::NEG_INFINITY);
        for (row, &ui) in s.chunks_exact(n).zip(&u) {
            for (m, &x) in col_max.iter_mut().zip(row) {
                let y = x + ui;
                *m = if y > *m { y } else { *m };
            }
        }
        col_sum.fill(0.0);
        for (row, &ui) in s.chunks_exact(n).zip(&u) {
            for ((sum, &x), &m) in col_sum.iter_mut().zip(row).zip(&col_max) {
                // an all-−inf column has −inf − (−inf) = NaN here: it contributes nothing
                let e = exp(x + ui - m) as f64;
                *sum += if m > f32::NEG_INFINITY { e } else { 0.0 };
            }
        }
        for j in 0..n {
            let lse = if col_max[j] == f32::NEG_INFINITY { f32::NEG_INFINITY } else { col_max[j] + col_sum[j].ln() as f32 };
            v[j] = log_marginal(j) - lse;
        }
        // u_i = log μ_i − LSE_j(S_ij + v_j)
        for (i, row) in s.chunks_exact(n).enumerate() {
            shifted.iter_mut().zip(row).zip(&v).for_each(|((t, &x), &vj)| *t = x + vj);
            u[i] = log_marginal(i) - log_sum_exp(&shifted);
        }
    }
    let log_scale = (2.0 * w as f64).ln() as f32;
    let mut plan = s;
    for (row, &ui) in plan.chunks_exact_mut(n).zip(&u) {
        for (x, &vj) in row.iter_mut().zip(&v) {
            *x = exp(*x + ui + vj + log_scale);
        }
    }
    plan
}
}

/// The naive twin: the same iteration in f64 with libm's `exp`.
#[cfg(any(test, feature = "reference"))]
pub fn reference(logits: &[f32], w: usize, phi: f32, iterations: usize) -> Vec<f64> {
    let n = w + 1;
    let s: Vec<f64> = (0..n * n)
        .map(|k| if k / n < w && k % n < w { logits[k / n * w + k % n] as f64 } else { phi as f64 })
        .collect();
    let marginal = |k: usize| if k < w { (1.0 / (2.0 * w as f64)).ln() } else { 0.5f64.ln() };
    let lse = |vals: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = vals.collect();
        let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
    };
    let (mut u, mut v) = (vec![0f64; n], vec![0f64; n]);
    for _ in 0..iterations {
        for j in 0..n {
            v[j] = marginal(j) - lse(&mut (0..n).map(|i| s[i * n + j] + u[i]));
        }
        for i in 0..n {
            u[i] = marginal(i) - lse(&mut (0..n).map(|j| s[i * n + j] + v[j]));
        }
    }
    (0..n * n).map(|k| (s[k] + u[k / n] + v[k % n] + (2.0 * w as f64).ln()).exp()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    #[test]
    fn plans_match_the_f64_twin_at_every_level() {
        for (seed, w) in [1, 2, 6, 17, 40].into_iter().enumerate() {
            let logits: Vec<f32> = noise(w * w, seed as u64).into_iter().map(|v| v * 4.0).collect();
            let want = reference(&logits, w, 0.37, 10);
            for isa in Isa::available() {
                let plan = optimal_transport(isa, &logits, w, 0.37, 10);
                for (k, (&g, &r)) in plan.iter().zip(&want).enumerate() {
                    assert!((g as f64 - r).abs() <= 1e-4 * (1.0 + r.abs()), "{isa} w={w} [{k}]: {g} vs {r}");
                }
                // After a final u-update every row sums to 2w·μ_i: 1 inside, w for the bin.
                for i in 0..=w {
                    let sum: f32 = plan[i * (w + 1)..(i + 1) * (w + 1)].iter().sum();
                    let row_want = if i < w { 1.0 } else { w as f32 };
                    assert!((sum - row_want).abs() < 1e-4 * row_want.max(1.0), "{isa} w={w} row {i} sums to {sum}");
                }
            }
        }
    }
}
