//! Fused host kernel for relative-position attention over one sequence: for one head at a time,
//! content and positional logits, the skew, the mask, the softmax and the product with the
//! values, all in scratch buffers that stay in cache. Callers run sequences in parallel.
//!
//! Inputs are the projections of `MultiheadAttentionRelative` (see `attention.rs`): `q`, `k`,
//! `v` as `[L, C]` rows with a common row stride (q already scaled), and the projected
//! encodings `q_r`, `k_r` channel-major, `[C, 2L−1]` (q_r scaled), position `(L−1−i)+j`
//! belonging to query i and key j. Every right-hand GEMM operand is laid out with its columns
//! contiguous (the keys are transposed per head into scratch), which the `gemm` crate packs
//! with vector copies rather than scalar gathers. `reference` is the naive twin the tests
//! compare against.
//!
//! Heads of 32 channels at a SIMD level (avx2, avx512, neon) run the register-blocked kernel
//! instead (`attention/blocked.rs`: one driver for every level, each level contributing its
//! vector, its `e^x` steps, its register blocking and its CPU-feature entry point, in
//! `x86_64/<level>/attention.rs` and `aarch64/neon/attention.rs`); `blocked_kernel` picks the
//! level, in this one place. With bf16 at the `amx` level they run the AMX tile kernel
//! (`x86_64::amx::attention`).

pub(crate) mod blocked;

use self::blocked::{Buffers, Head, Kernel, PairDot};
use crate::fast_math::{multiversion, softmax_numerators};
use crate::gemm::{Accumulate, Operand, matmul};
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use crate::isa::Level;
use crate::isa::{BF16_DOT_NEEDS, Bf16Dot, Isa};

/// Whether key positions after the query position are masked out (`−inf`), as the official last
/// cross-attention layer does (right index > left index cannot be a match).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mask {
    None,
    FutureKeys,
}

/// One sequence of `len` tokens of `dim = heads · head_dim` channels.
#[derive(Debug, Clone, Copy)]
pub struct Shape {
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

/// The projected inputs of one sequence: token rows of `q`, `k`, `v` at `stride` elements
/// apart (channels contiguous), and the encodings `q_r`, `k_r` channel-major: channel ch of
/// position t at `ch·(2L−1) + t`.
#[derive(Debug, Clone, Copy)]
pub struct Projections<'a> {
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub stride: usize,
    pub q_r: &'a [f32],
    pub k_r: &'a [f32],
}

impl Projections<'_> {
    /// Panics unless every row the kernel reads lies inside the slices.
    pub(crate) fn check(&self, s: Shape) {
        let tokens = (s.len - 1) * self.stride + s.dim;
        let positions = s.dim * s.positions();
        assert!(self.stride >= s.dim, "attention stride");
        assert!(self.q.len() >= tokens && self.k.len() >= tokens && self.v.len() >= tokens, "attention token rows");
        assert!(self.q_r.len() >= positions && self.k_r.len() >= positions, "attention encoding rows");
    }
}

/// Rows per block of the positional products. Row i only needs the `L` encodings
/// `(L−1−i)..(2L−1−i)`, so a block of R rows needs `L+R−1` of them rather than all `2L−1`.
const BLOCK: usize = 32;

/// Per-thread buffers of the kernel, grown to the longest sequence seen.
#[derive(Debug, Default)]
pub struct Scratch {
    /// `[BLOCK, L+BLOCK−1]`: a block of q_i · k_r[t] or k_j · q_r[t]
    positional: Vec<f32>,
    /// `[L, L]`: logits, then softmax numerators
    logits: Vec<f32>,
    /// `[D, L]`: the keys of one head, transposed
    keys_t: Vec<f32>,
    /// `[L]`: 1 / softmax denominator of each row
    inv_sums: Vec<f32>,
    /// The blocked kernel's (any level)
    blocked: Buffers,
    #[cfg(amx)]
    amx: crate::x86_64::amx::attention::HeadBuffers,
}

impl Scratch {
    /// Tells the next [`attend`] with this scratch that its `q_r` and `k_r` hold the same values
    /// at the same addresses as the previous call's: the next sequence of the same layer, whose
    /// encodings depend only on the positions. The bf16 kernel then keeps the pairs it rounded
    /// them into instead of rounding them again for every sequence (the same bits). Where the
    /// addresses or the length differ it rounds them anyway; values changed in place would give
    /// wrong outputs (never unsound ones), so only a caller that knows says it. The word holds for
    /// one call.
    pub fn reuse_positions(&mut self) {
        self.blocked.reuse_encodings();
    }

    fn fit(&mut self, s: Shape) {
        let len = s.len;
        let grow = |v: &mut Vec<f32>, n: usize| {
            if v.len() < n {
                v.resize(n, 0.0);
            }
        };
        grow(&mut self.positional, BLOCK * (len + BLOCK - 1));
        grow(&mut self.logits, len * len);
        grow(&mut self.inv_sums, len);
        grow(&mut self.keys_t, s.head_dim() * len);
    }
}

multiversion! {
/// Masked logits of head `e` into `scratch.logits[..L·L]` (checked inputs, fitted scratch).
fn head_logits(isa: Isa, s: Shape, p: &Projections, e: usize, mask: Mask, scratch: &mut Scratch) {
    let (l, d, rs, np) = (s.len, s.head_dim(), p.stride, s.positions());
    let (q, k) = (&p.q[e * d..], &p.k[e * d..]);
    let (q_r, k_r) = (&p.q_r[e * d * np..], &p.k_r[e * d * np..]);
    let keys_t = &mut scratch.keys_t[..d * l];
    for (j, key) in k.chunks(rs).take(l).enumerate() {
        for (ch, &x) in key[..d].iter().enumerate() {
            keys_t[ch * l + j] = x;
        }
    }
    let logits = &mut scratch.logits[..l * l];
    // Content: [L, D] · [D, L].
    matmul(isa, l, l, d, logits, l, Operand::rows(q, rs), Operand::rows(keys_t, l), Accumulate::Overwrite);
    for start in (0..l).step_by(BLOCK) {
        let rows = BLOCK.min(l - start);
        let width = l + rows - 1;
        // Queries start..start+rows against encodings from t0 = L − (start+rows).
        let t0 = l - start - rows;
        let (lhs, rhs) = (Operand::rows(&q[start * rs..], rs), Operand::rows(&k_r[t0..], np));
        matmul(isa, rows, width, d, &mut scratch.positional[..rows * width], width, lhs, rhs, Accumulate::Overwrite);
        for r in 0..rows {
            let i = start + r;
            let pos = &scratch.positional[r * width + (l - 1 - i - t0)..][..l];
            logits[i * l..(i + 1) * l].iter_mut().zip(pos).for_each(|(x, v)| *x += v);
        }
        // Keys start..start+rows against encodings from t0 = start: key j, query i reads t = L−1−i+j.
        let (lhs, rhs) = (Operand::rows(&k[start * rs..], rs), Operand::rows(&q_r[start..], np));
        matmul(isa, rows, width, d, &mut scratch.positional[..rows * width], width, lhs, rhs, Accumulate::Overwrite);
        for i in 0..l {
            let row = &mut logits[i * l + start..i * l + start + rows];
            for (r, x) in row.iter_mut().enumerate() {
                *x += scratch.positional[r * width + (l - 1 - i) + r];
            }
        }
    }
    if mask == Mask::FutureKeys {
        mask_future_keys(logits, l);
    }
}
}

/// One head's attention output: `(head, buffers, out, out_stride)`.
type AttendHead = fn(&Head, &mut Buffers, &mut [f32], usize);

/// The blocked kernel's entry points at one level: f32, and bf16 where the level has a
/// [`PairDot`].
#[derive(Clone, Copy)]
struct BlockedKernel {
    attend_head: AttendHead,
    attend_head_bf16: Option<AttendHead>,
    add_head_logits: fn(&Head, &mut Buffers, &mut [f32]),
}

impl BlockedKernel {
    fn of<K: Kernel>() -> Option<Self> {
        Some(Self {
            attend_head: blocked::attend_head::<K>,
            attend_head_bf16: None,
            add_head_logits: blocked::add_head_logits::<K>,
        })
    }

    /// [`Self::of`] with the level's bf16 form.
    fn with_bf16<K: PairDot>() -> Option<Self> {
        Self::of::<K>().map(|k| Self { attend_head_bf16: Some(blocked::attend_head_bf16::<K>), ..k })
    }
}

/// Which kernel runs heads of this shape at this level: the blocked kernel of the highest SIMD
/// level `isa` has, for heads of [`blocked::HEAD_DIM`]; `None` for the portable GEMM path.
fn blocked_kernel(isa: Isa, s: Shape) -> Option<BlockedKernel> {
    if s.head_dim() != blocked::HEAD_DIM {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    {
        use crate::x86_64::{avx2::attention::Avx2, avx512::attention::Avx512};
        if isa.has(Level::Avx512) {
            return BlockedKernel::with_bf16::<Avx512>();
        }
        if isa.has(Level::Avx2) {
            return BlockedKernel::of::<Avx2>();
        }
    }
    #[cfg(target_arch = "aarch64")]
    if isa.has(Level::Neon) {
        return BlockedKernel::with_bf16::<crate::aarch64::neon::attention::Neon>();
    }
    None
}

/// Head `e` of one sequence as the blocked and AMX kernels take it.
fn head<'a>(s: Shape, p: &Projections<'a>, e: usize) -> Head<'a> {
    let (d, np) = (s.head_dim(), s.positions());
    let p = Projections {
        q: &p.q[e * d..],
        k: &p.k[e * d..],
        v: &p.v[e * d..],
        stride: p.stride,
        q_r: &p.q_r[e * d * np..],
        k_r: &p.k_r[e * d * np..],
    };
    Head { len: s.len, p }
}

/// Attention output of one sequence before `out_proj`: `out` `[L, C]` (row stride C), heads
/// side by side on channels. With `bf16` (which needs a level with a bf16 dot product,
/// [`Isa::bf16_dot`]) the logits and the value product take bf16 inputs, rounded to nearest
/// even, and sum their products in f32 (`crate::bf16` states the contract), for heads of 32 at
/// the levels with a bf16 attention kernel ([`has_bf16_attention`]): AVX512-BF16 and NEON-BF16
/// run the blocked kernel's bf16 form ([`blocked::Bf16`]), AMX its tile kernel
/// (`x86_64::amx::attention`). The softmax stays f32, and so does the rest: heads of other
/// sizes (the portable path) and levels whose bf16 dot product has no attention kernel yet.
pub fn attend(isa: Isa, s: Shape, p: &Projections, bf16: bool, scratch: &mut Scratch, out: &mut [f32]) {
    let dot = bf16.then(|| isa.bf16_dot().unwrap_or_else(|| panic!("bf16 attention at {isa} needs {BF16_DOT_NEEDS}")));
    let reuse = scratch.blocked.take_reuse();
    let Some(kernel) = blocked_kernel(isa, s) else {
        return attend_portable(isa, s, p, scratch, out);
    };
    p.check(s);
    let d = s.head_dim();
    #[cfg(amx)]
    if dot == Some(Bf16Dot::Amx) {
        for e in 0..s.heads {
            crate::x86_64::amx::attention::attend_head(&head(s, p, e), &mut scratch.amx, &mut out[e * d..], s.dim);
        }
        return;
    }
    let attend_head = match (dot, kernel.attend_head_bf16) {
        (Some(_), Some(bf16_head)) => bf16_head,
        _ => kernel.attend_head,
    };
    for e in 0..s.heads {
        scratch.blocked.select_head(e, reuse);
        attend_head(&head(s, p, e), &mut scratch.blocked, &mut out[e * d..], s.dim);
    }
    scratch.blocked.select_head(0, false);
}

/// Whether [`attend`] with `bf16` runs a bf16 kernel for this shape at this level (heads of
/// 32 at AVX512-BF16, NEON-BF16 or AMX), rather than staying f32.
pub fn has_bf16_attention(isa: Isa, s: Shape) -> bool {
    let blocked = blocked_kernel(isa, s);
    match isa.bf16_dot() {
        Some(Bf16Dot::Amx) => cfg!(amx) && blocked.is_some(),
        Some(_) => blocked.is_some_and(|k| k.attend_head_bf16.is_some()),
        None => false,
    }
}

/// [`attend`] on the portable GEMM path (any CPU, any head size).
pub fn attend_portable(isa: Isa, s: Shape, p: &Projections, scratch: &mut Scratch, out: &mut [f32]) {
    let (l, c, d) = (s.len, s.dim, s.head_dim());
    p.check(s);
    assert!(out.len() >= l * c, "attention output rows");
    scratch.fit(s);
    for e in 0..s.heads {
        head_logits(isa, s, p, e, Mask::None, scratch);
        softmax_numerators(isa, &mut scratch.logits[..l * l], l, &mut scratch.inv_sums);
        // Head e writes columns e·d..(e+1)·d of the [L, C] output.
        let (lhs, rhs) = (Operand::rows(&scratch.logits, l), Operand::rows(&p.v[e * d..], p.stride));
        matmul(isa, l, d, l, &mut out[e * d..], c, lhs, rhs, Accumulate::Overwrite);
        // The softmax denominators, applied to the [L, D] output rather than the [L, L] weights.
        for (row, &inv) in out.chunks_mut(c).take(l).zip(&scratch.inv_sums) {
            row[e * d..(e + 1) * d].iter_mut().for_each(|x| *x *= inv);
        }
    }
}

/// The masked logits of one sequence summed over heads, `[L, L]`, into `summed`.
pub fn summed_logits(isa: Isa, s: Shape, p: &Projections, mask: Mask, scratch: &mut Scratch, summed: &mut [f32]) {
    let Some(kernel) = blocked_kernel(isa, s) else {
        return summed_logits_portable(isa, s, p, mask, scratch, summed);
    };
    let l = s.len;
    p.check(s);
    let summed = &mut summed[..l * l];
    summed.fill(0.0);
    for e in 0..s.heads {
        (kernel.add_head_logits)(&head(s, p, e), &mut scratch.blocked, summed);
    }
    if mask == Mask::FutureKeys {
        mask_future_keys(summed, l);
    }
}

/// `−inf` where the key (column) is after the query (row) in an `[l, l]` block of logits.
pub fn mask_future_keys(logits: &mut [f32], l: usize) {
    for i in 0..l {
        logits[i * l + i + 1..(i + 1) * l].fill(f32::NEG_INFINITY);
    }
}

/// [`summed_logits`] on the portable GEMM path.
pub fn summed_logits_portable(
    isa: Isa,
    s: Shape,
    p: &Projections,
    mask: Mask,
    scratch: &mut Scratch,
    summed: &mut [f32],
) {
    let l = s.len;
    p.check(s);
    scratch.fit(s);
    let summed = &mut summed[..l * l];
    for e in 0..s.heads {
        head_logits(isa, s, p, e, mask, scratch);
        let logits = &scratch.logits[..l * l];
        if e == 0 {
            summed.copy_from_slice(logits);
        } else {
            summed.iter_mut().zip(logits).for_each(|(o, x)| *o += x);
        }
    }
}

/// Naive twin of [`attend`] / [`summed_logits`], straight from the official formula with f64
/// sums: returns (outputs `[L, C]`, summed logits `[L, L]`).
#[cfg(any(test, feature = "reference"))]
pub fn reference(s: Shape, p: &Projections, mask: Mask) -> (Vec<f32>, Vec<f32>) {
    let (l, c, d) = (s.len, s.dim, s.head_dim());
    let mut out = vec![0f32; l * c];
    let mut summed = vec![0f32; l * l];
    for e in 0..s.heads {
        let tok = |m: &[f32], row: usize, ch: usize| m[row * p.stride + e * d + ch] as f64;
        let enc = |m: &[f32], t: usize, ch: usize| m[(e * d + ch) * s.positions() + t] as f64;
        let mut logits = vec![0f64; l * l];
        for i in 0..l {
            for j in 0..l {
                let t = l - 1 - i + j;
                let x: f64 = (0..d)
                    .map(|ch| {
                        tok(p.q, i, ch) * tok(p.k, j, ch)
                            + tok(p.q, i, ch) * enc(p.k_r, t, ch)
                            + tok(p.k, j, ch) * enc(p.q_r, t, ch)
                    })
                    .sum();
                logits[i * l + j] = if mask == Mask::FutureKeys && j > i { f64::NEG_INFINITY } else { x };
                summed[i * l + j] += logits[i * l + j] as f32;
            }
        }
        for i in 0..l {
            let row = &logits[i * l..(i + 1) * l];
            let max = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let total: f64 = row.iter().map(|x| (x - max).exp()).sum();
            for ch in 0..d {
                let value: f64 = (0..l).map(|j| (row[j] - max).exp() / total * tok(p.v, j, ch)).sum();
                out[i * c + e * d + ch] = value as f32;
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
        // (len, heads, head_dim, extra row stride): strided rows as in a fused q|k|v buffer,
        // lengths below, at and across the positional block size.
        // Heads of 32 also run the blocked kernel of every SIMD level (AVX-512: 16 queries ×
        // 16 keys, 8 shifts, values 8 rows; AVX2: 8 × 8, 8 shifts, values 4 rows; NEON: 16 × 4,
        // 4 shifts, values 4 rows), with lengths around their lane widths, shifts and query
        // blocks (1–9, 12, 13, 15–17, 20, 23, 31, 33, 35) and several blocks long.
        let shapes = [
            (1, 1, 4, 0),
            (5, 2, 3, 7),
            (17, 4, 8, 0),
            (9, 1, 16, 16),
            (70, 2, 8, 5),
            (33, 4, 32, 256),
            (1, 1, 32, 0),
            (2, 1, 32, 0),
            (3, 2, 32, 5),
            (4, 1, 32, 0),
            (5, 1, 32, 1),
            (6, 1, 32, 0),
            (7, 1, 32, 0),
            (8, 1, 32, 0),
            (9, 2, 32, 3),
            (12, 1, 32, 0),
            (13, 1, 32, 2),
            (15, 1, 32, 32),
            (16, 1, 32, 0),
            (17, 1, 32, 0),
            (20, 1, 32, 0),
            (23, 2, 32, 3),
            (31, 1, 32, 0),
            (35, 1, 32, 0),
            (47, 2, 32, 1),
            (64, 4, 32, 0),
            (100, 1, 32, 7),
            (157, 4, 32, 256),
        ];
        for (seed, (len, heads, head_dim, extra)) in shapes.into_iter().enumerate() {
            let s = Shape { len, dim: heads * head_dim, heads };
            let stride = s.dim + extra;
            let data: Vec<Vec<f32>> = (0..5)
                .map(|i| noise(if i < 3 { len * stride } else { s.positions() * s.dim }, (seed * 10 + i) as u64))
                .collect();
            let p = Projections { q: &data[0], k: &data[1], v: &data[2], stride, q_r: &data[3], k_r: &data[4] };
            let mut scratch = Scratch::default();
            type Logits = fn(Isa, Shape, &Projections, Mask, &mut Scratch, &mut [f32]);
            type Attend = fn(Isa, Shape, &Projections, &mut Scratch, &mut [f32]);
            let f32_dispatch: Attend = |isa, s, p, scratch, out| attend(isa, s, p, false, scratch, out);
            let paths: [(&str, Logits, Attend); 2] =
                [("dispatch", summed_logits, f32_dispatch), ("portable", summed_logits_portable, attend_portable)];
            for ((path, logits_fn, attend_fn), isa) in
                paths.into_iter().flat_map(|p| Isa::available().into_iter().map(move |i| (p, i)))
            {
                for mask in [Mask::None, Mask::FutureKeys] {
                    let (want_out, want_logits) = reference(s, &p, mask);
                    let mut got_logits = vec![0f32; len * len];
                    logits_fn(isa, s, &p, mask, &mut scratch, &mut got_logits);
                    for (g, w) in got_logits.iter().zip(&want_logits) {
                        assert!(g == w || (g - w).abs() < 1e-4, "{path} {isa} {s:?} {mask:?}: logit {g} vs {w}");
                    }
                    if mask == Mask::None {
                        let mut got_out = vec![0f32; len * s.dim];
                        attend_fn(isa, s, &p, &mut scratch, &mut got_out);
                        for (g, w) in got_out.iter().zip(&want_out) {
                            assert!((g - w).abs() < 1e-5, "{path} {isa} {s:?}: output {g} vs {w}");
                        }
                    }
                }
            }
        }
    }

    /// The inputs of a test sequence: `q`, `k`, `v` rows at `stride`, then the encodings.
    fn inputs(s: Shape, stride: usize, seed: u64) -> Vec<Vec<f32>> {
        (0..5).map(|i| noise(if i < 3 { s.len * stride } else { s.positions() * s.dim }, seed * 10 + i)).collect()
    }

    fn projections(data: &[Vec<f32>], stride: usize) -> Projections<'_> {
        Projections { q: &data[0], k: &data[1], v: &data[2], stride, q_r: &data[3], k_r: &data[4] }
    }

    /// The largest sum of magnitudes of a logit's 3·D products, per head and query row
    /// (`[heads, L]`), for the bound on its f32 sum.
    fn logit_magnitudes(s: Shape, p: &Projections) -> Vec<f64> {
        let (l, d) = (s.len, s.head_dim());
        let mut out = vec![0f64; s.heads * l];
        for e in 0..s.heads {
            let tok = |m: &[f32], row: usize, ch: usize| m[row * p.stride + e * d + ch].abs() as f64;
            let enc = |m: &[f32], t: usize, ch: usize| m[(e * d + ch) * s.positions() + t].abs() as f64;
            for i in 0..l {
                for j in 0..l {
                    let t = l - 1 - i + j;
                    let a: f64 = (0..d)
                        .map(|ch| {
                            tok(p.q, i, ch) * (tok(p.k, j, ch) + enc(p.k_r, t, ch))
                                + tok(p.k, j, ch) * enc(p.q_r, t, ch)
                        })
                        .sum();
                    out[e * l + i] = out[e * l + i].max(a);
                }
            }
        }
        out
    }

    /// bf16 attention at every level with a bf16 attention kernel, against the naive twin on the
    /// inputs rounded to bf16 as the kernels round them (f64 sums), on odd and tiny lengths and
    /// the model's heads of 32 (KITTI's 311 among them). What separates the two, per output:
    /// - the softmax numerators, rounded to bf16 for the value product: at most 2⁻⁸ of each,
    ///   so at most 2⁻⁸ of the largest |value| in the weighted mean;
    /// - each logit's f32 sum of its 3·D = 96 products, within `bf16::sum_tolerance(96, ·)` of
    ///   the exact sum (δ), which moves the normalised weights by at most a factor e^(±4δ);
    /// - the value product's f32 sum over L products and the denominators' over L numerators,
    ///   (2L + 20)·2⁻²⁴ relative, and `e^x`'s 3·10⁻⁷.
    #[test]
    fn bf16_attention_matches_its_twin_within_the_rounding_bound() {
        let model = Shape { len: 1, dim: 128, heads: 4 };
        let levels: Vec<Isa> = Isa::available().into_iter().filter(|&isa| has_bf16_attention(isa, model)).collect();
        if levels.is_empty() {
            eprintln!("skipped: no level of this CPU has a bf16 attention kernel (AVX512-BF16, FEAT_BF16 or AMX)");
        }
        // (len, heads, extra row stride)
        let shapes =
            [(1, 4, 0), (2, 4, 3), (3, 1, 0), (5, 2, 1), (16, 1, 0), (17, 4, 5), (33, 2, 0), (100, 1, 7), (311, 4, 0)];
        for (seed, (len, heads, extra)) in shapes.into_iter().enumerate() {
            let s = Shape { len, dim: heads * blocked::HEAD_DIM, heads };
            let stride = s.dim + extra;
            let data = inputs(s, stride, seed as u64 + 100);
            let rounded: Vec<Vec<f32>> =
                data.iter().map(|d| d.iter().map(|&x| crate::bf16::round(x)).collect()).collect();
            let twin = projections(&rounded, stride);
            let want = reference(s, &twin, Mask::None).0;
            let magnitudes = logit_magnitudes(s, &twin);
            let v_max: Vec<f64> = (0..heads)
                .map(|e| {
                    let head =
                        (0..len).flat_map(|j| &twin.v[j * stride + e * blocked::HEAD_DIM..][..blocked::HEAD_DIM]);
                    head.fold(0f32, |m, x| m.max(x.abs())) as f64
                })
                .collect();
            for &isa in &levels {
                let mut got = vec![0f32; len * s.dim];
                attend(isa, s, &projections(&data, stride), true, &mut Scratch::default(), &mut got);
                for (n, (g, w)) in got.iter().zip(&want).enumerate() {
                    let (i, e) = (n / s.dim, n % s.dim / blocked::HEAD_DIM);
                    let logit = crate::bf16::sum_tolerance(3 * blocked::HEAD_DIM, magnitudes[e * len + i]);
                    let bound = (f64::powi(2.0, -8) + 4.0 * logit + (2 * len + 20) as f64 * f64::powi(2.0, -24) + 3e-7)
                        * v_max[e];
                    assert!(
                        ((g - w) as f64).abs() <= bound,
                        "{isa} bf16 {s:?}: output {n} {g} vs {w} (bound {bound:.2e})"
                    );
                }
            }
        }
    }

    /// [`Scratch::reuse_positions`] between sequences that share their encodings (as a layer's
    /// do) gives each sequence the bits of a fresh scratch; told so but handed other encodings or
    /// another length, the kernel rounds them again (the bits of a fresh scratch still). And the
    /// pairs are really kept: encodings changed in place after the word are not read again.
    #[test]
    fn bf16_reused_positions_give_the_bits_of_a_fresh_scratch() {
        let shape = |len| Shape { len, dim: 2 * blocked::HEAD_DIM, heads: 2 };
        let blocked_bf16 = |isa: Isa| has_bf16_attention(isa, shape(1)) && isa.bf16_dot() != Some(Bf16Dot::Amx);
        let levels: Vec<Isa> = Isa::available().into_iter().filter(|&isa| blocked_bf16(isa)).collect();
        if levels.is_empty() {
            eprintln!("skipped: no level of this CPU has the blocked kernel's bf16 form (AVX512-BF16 or FEAT_BF16)");
        }
        let encodings: Vec<(usize, Vec<Vec<f32>>)> = [(17, 900), (17, 901), (5, 902)]
            .into_iter()
            .map(|(len, seed)| (len, inputs(shape(len), 64, seed)))
            .collect();
        let run = |isa, len, data: &[Vec<f32>], enc: &[Vec<f32>], scratch: &mut Scratch| {
            let p = Projections { q: &data[0], k: &data[1], v: &data[2], stride: 64, q_r: &enc[3], k_r: &enc[4] };
            let mut out = vec![0f32; len * 64];
            attend(isa, shape(len), &p, true, scratch, &mut out);
            out.iter().map(|x| x.to_bits()).collect::<Vec<u32>>()
        };
        for &isa in &levels {
            let mut scratch = Scratch::default();
            for (n, which) in [0, 0, 1, 0, 2, 2, 0].into_iter().enumerate() {
                let (len, enc) = &encodings[which];
                let data = inputs(shape(*len), 64, 1000 + n as u64);
                let fresh = run(isa, *len, &data, enc, &mut Scratch::default());
                if n > 0 {
                    scratch.reuse_positions();
                }
                assert_eq!(run(isa, *len, &data, enc, &mut scratch), fresh, "{isa}: sequence {n}");
            }
            let (len, mut enc) = (17, encodings[0].1.clone());
            let data = inputs(shape(len), 64, 2000);
            let before = run(isa, len, &data, &enc, &mut scratch);
            enc[3..].iter_mut().flatten().for_each(|x| *x = -*x);
            scratch.reuse_positions();
            assert_eq!(run(isa, len, &data, &enc, &mut scratch), before, "{isa}: the kept pairs");
            assert_ne!(run(isa, len, &data, &enc, &mut scratch), before, "{isa}: the word holds for one call");
        }
    }

    #[test]
    fn bf16_without_a_bf16_dot_product_is_refused_naming_what_it_needs() {
        let s = Shape { len: 3, dim: 64, heads: 2 };
        let data = inputs(s, s.dim, 3);
        for isa in Isa::available().into_iter().filter(|isa| isa.bf16_dot().is_none()) {
            let run =
                || attend(isa, s, &projections(&data, s.dim), true, &mut Scratch::default(), &mut vec![0.0; 3 * 64]);
            let err =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)).expect_err("bf16 without a dot product");
            let message = err.downcast_ref::<String>().expect("a formatted panic message");
            assert!(message.contains(isa.name()) && message.contains(BF16_DOT_NEEDS), "{message}");
            assert!(!has_bf16_attention(isa, s));
        }
    }
}
