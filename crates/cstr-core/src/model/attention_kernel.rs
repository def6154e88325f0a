//! Fused host kernel for relative-position attention: for one sequence and one head at a time,
//! content and positional logits, the skew, the mask, the softmax and the product with the
//! values, all in per-thread scratch buffers that stay in cache. Sequences run in parallel.
//!
//! Inputs are the projections of `MultiheadAttentionRelative` (see `attention.rs`): `q`, `k`,
//! `v` as `[B, L, C]` (q already scaled), and the projected encoding rows `q_r`, `k_r` as
//! `[2L−1, C]` (q_r scaled), row `(L−1−i)+j` belonging to query i and key j. The GEMMs go to
//! the `gemm` crate (the kernels burn-flex uses), with strides instead of transposes.
//! `reference` is the naive twin the tests compare against.

use gemm::Parallelism;
use rayon::prelude::*;

use super::attention::Mask;

/// Shapes of one call: `batch` sequences of `len` tokens of `dim = heads · head_dim` channels.
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    pub batch: usize,
    pub len: usize,
    pub dim: usize,
    pub heads: usize,
}

impl Shape {
    fn head_dim(&self) -> usize {
        self.dim / self.heads
    }

    fn positions(&self) -> usize {
        2 * self.len - 1
    }
}

/// The projected inputs of one attention call (see the module docs for layouts).
#[derive(Debug, Clone, Copy)]
pub struct Projections<'a> {
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub q_r: &'a [f32],
    pub k_r: &'a [f32],
}

/// `dst[m×n] = lhs[m×k] · rhs[k×n]`, each operand given by its pointer and (row, column) strides.
///
/// # Safety
/// Every index reached through the strides must lie inside the slices the pointers come from.
#[allow(clippy::too_many_arguments)]
unsafe fn matmul(m: usize, n: usize, k: usize, dst: *mut f32, dst_rs: usize, lhs: *const f32, lhs_rs: usize, lhs_cs: usize, rhs: *const f32, rhs_rs: usize, rhs_cs: usize) {
    unsafe {
        gemm::gemm(
            m, n, k,
            dst, 1, dst_rs as isize, false,
            lhs, lhs_cs as isize, lhs_rs as isize,
            rhs, rhs_cs as isize, rhs_rs as isize,
            0.0, 1.0, false, false, false, Parallelism::None,
        );
    }
}

/// Rows per block of the positional products. Row i only needs the `L` encodings
/// `(L−1−i)..(2L−1−i)`, so a block of R rows needs `L+R−1` of them rather than all `2L−1`.
const BLOCK: usize = 32;

struct Scratch {
    /// `[BLOCK, L+BLOCK−1]`: a block of q_i · k_r[t] or k_j · q_r[t]
    positional: Vec<f32>,
    /// `[L, L]`: logits, then probabilities
    logits: Vec<f32>,
}

impl Scratch {
    fn new(s: Shape) -> Self {
        Self {
            positional: vec![0.0; BLOCK * (s.len + BLOCK - 1)],
            logits: vec![0.0; s.len * s.len],
        }
    }
}

/// Masked logits of head `e` of sequence `b` into `scratch.logits`.
fn head_logits(s: Shape, p: &Projections, b: usize, e: usize, mask: Mask, scratch: &mut Scratch) {
    let (l, c, d, np) = (s.len, s.dim, s.head_dim(), s.positions());
    assert!(p.q.len() >= s.batch * l * c && p.k.len() >= s.batch * l * c && p.q_r.len() >= np * c && p.k_r.len() >= np * c);
    let q = &p.q[b * l * c + e * d..];
    let k = &p.k[b * l * c + e * d..];
    let (q_r, k_r) = (&p.q_r[e * d..], &p.k_r[e * d..]);
    // SAFETY (all matmuls below): operands are read at (row·c + ch) for rows inside the block
    // and ch < d, inside the slices by the assert; destinations are scratch buffers sized in
    // `new` (logits L×L, positional BLOCK×(L+BLOCK−1)).
    // Content: [L, D] · [D, L], keys read transposed with strides (1, C).
    unsafe { matmul(l, l, d, scratch.logits.as_mut_ptr(), l, q.as_ptr(), c, 1, k.as_ptr(), 1, c) };
    for start in (0..l).step_by(BLOCK) {
        let rows = BLOCK.min(l - start);
        let width = l + rows - 1;
        let out = scratch.positional.as_mut_ptr();
        // Queries start..start+rows against encodings from t0 = L − (start+rows).
        let t0 = l - start - rows;
        unsafe { matmul(rows, width, d, out, width, q[start * c..].as_ptr(), c, 1, k_r[t0 * c..].as_ptr(), 1, c) };
        for r in 0..rows {
            let i = start + r;
            let pos = &scratch.positional[r * width + (l - 1 - i - t0)..][..l];
            scratch.logits[i * l..(i + 1) * l].iter_mut().zip(pos).for_each(|(x, v)| *x += v);
        }
        // Keys start..start+rows against encodings from t0 = start: key j, query i reads t = L−1−i+j.
        unsafe { matmul(rows, width, d, out, width, k[start * c..].as_ptr(), c, 1, q_r[start * c..].as_ptr(), 1, c) };
        for i in 0..l {
            let row = &mut scratch.logits[i * l + start..i * l + start + rows];
            for (r, x) in row.iter_mut().enumerate() {
                *x += scratch.positional[r * width + (l - 1 - i) + r];
            }
        }
    }
    if mask == Mask::FutureKeys {
        for i in 0..l {
            scratch.logits[i * l + i + 1..(i + 1) * l].fill(f32::NEG_INFINITY);
        }
    }
}

fn softmax_rows(logits: &mut [f32], len: usize) {
    for row in logits.chunks_mut(len) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for x in row.iter_mut() {
            *x = (*x - max).exp();
            sum += *x;
        }
        let inv = 1.0 / sum;
        row.iter_mut().for_each(|x| *x *= inv);
    }
}

/// Attention outputs before `out_proj`: `[B, L, C]`, heads side by side on channels.
pub fn attend(s: Shape, p: &Projections) -> Vec<f32> {
    let (l, c, d) = (s.len, s.dim, s.head_dim());
    let mut out = vec![0f32; s.batch * l * c];
    assert!(p.v.len() >= s.batch * l * c);
    out.par_chunks_mut(l * c).enumerate().for_each_init(
        || Scratch::new(s),
        |scratch, (b, out_b)| {
            for e in 0..s.heads {
                head_logits(s, p, b, e, Mask::None, scratch);
                softmax_rows(&mut scratch.logits, l);
                let v = p.v[b * l * c + e * d..].as_ptr();
                // SAFETY: out_b is [L, C] and v_b is [L, C]; head e spans columns e·d..(e+1)·d.
                unsafe { matmul(l, d, l, out_b[e * d..].as_mut_ptr(), c, scratch.logits.as_ptr(), l, 1, v, c, 1) };
            }
        },
    );
    out
}

/// The masked logits of each sequence summed over heads (`[L, L]`), handed to `f` one sequence
/// at a time and never all at once: `f(b, logits)` for every b, results in order.
pub fn map_summed_logits<R: Send>(s: Shape, p: &Projections, mask: Mask, f: impl Fn(usize, &[f32]) -> R + Sync) -> Vec<R> {
    let l = s.len;
    (0..s.batch)
        .into_par_iter()
        .map_init(
            || (Scratch::new(s), vec![0f32; l * l]),
            |(scratch, summed), b| {
                summed.fill(0.0);
                for e in 0..s.heads {
                    head_logits(s, p, b, e, mask, scratch);
                    summed.iter_mut().zip(&scratch.logits).for_each(|(o, x)| *o += x);
                }
                f(b, summed)
            },
        )
        .collect()
}

/// The masked logits summed over heads for all sequences, `[B, L, L]`.
pub fn summed_logits(s: Shape, p: &Projections, mask: Mask) -> Vec<f32> {
    map_summed_logits(s, p, mask, |_, logits| logits.to_vec()).concat()
}

/// Naive twin of [`attend`] / [`summed_logits`], straight from the official formula with f64
/// sums: returns (outputs `[B, L, C]`, summed logits `[B, L, L]`).
pub fn reference(s: Shape, p: &Projections, mask: Mask) -> (Vec<f32>, Vec<f32>) {
    let (l, c, d) = (s.len, s.dim, s.head_dim());
    let mut out = vec![0f32; s.batch * l * c];
    let mut summed = vec![0f32; s.batch * l * l];
    for b in 0..s.batch {
        for e in 0..s.heads {
            let at = |m: &[f32], row: usize, ch: usize| m[row * c + e * d + ch] as f64;
            let seq = |m: &[f32], row: usize, ch: usize| at(m, b * l + row, ch);
            let mut logits = vec![0f64; l * l];
            for i in 0..l {
                for j in 0..l {
                    let t = l - 1 - i + j;
                    let x: f64 = (0..d)
                        .map(|ch| seq(p.q, i, ch) * seq(p.k, j, ch) + seq(p.q, i, ch) * at(p.k_r, t, ch) + seq(p.k, j, ch) * at(p.q_r, t, ch))
                        .sum();
                    logits[i * l + j] = if mask == Mask::FutureKeys && j > i { f64::NEG_INFINITY } else { x };
                    summed[b * l * l + i * l + j] += logits[i * l + j] as f32;
                }
            }
            for i in 0..l {
                let row = &logits[i * l..(i + 1) * l];
                let max = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let total: f64 = row.iter().map(|x| (x - max).exp()).sum();
                for ch in 0..d {
                    let value: f64 = (0..l).map(|j| (row[j] - max).exp() / total * seq(p.v, j, ch)).sum();
                    out[(b * l + i) * c + e * d + ch] = value as f32;
                }
            }
        }
    }
    (out, summed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    #[test]
    fn fused_kernel_matches_naive_reference_on_random_shapes() {
        for (seed, (batch, len, heads, head_dim)) in [(1, 1, 1, 4), (3, 5, 2, 3), (2, 17, 4, 8), (4, 9, 1, 16), (2, 70, 2, 8)].into_iter().enumerate() {
            let s = Shape { batch, len, dim: heads * head_dim, heads };
            let n = batch * len * s.dim;
            let np = s.positions() * s.dim;
            let data: Vec<Vec<f32>> = (0..5).map(|i| noise(if i < 3 { n } else { np }, (seed * 10 + i) as u64)).collect();
            let p = Projections { q: &data[0], k: &data[1], v: &data[2], q_r: &data[3], k_r: &data[4] };
            for mask in [Mask::None, Mask::FutureKeys] {
                let (want_out, want_logits) = reference(s, &p, mask);
                let got_logits = summed_logits(s, &p, mask);
                for (g, w) in got_logits.iter().zip(&want_logits) {
                    assert!(g == w || (g - w).abs() < 1e-4, "{s:?} {mask:?}: logit {g} vs {w}");
                }
                if mask == Mask::None {
                    let got_out = attend(s, &p);
                    for (g, w) in got_out.iter().zip(&want_out) {
                        assert!((g - w).abs() < 1e-5, "{s:?}: output {g} vs {w}");
                    }
                }
            }
        }
    }
}
