//! AVX2+FMA twin of the AVX-512 attention kernel (`x86_64/avx512/attention.rs`), with the same entry
//! points, for CPUs without AVX-512: heads of 32 channels, one sequence and head at a time.
//!
//! The same diagonal scheme on 8 lanes and 16 registers: blocks of `QUERIES` = 8 queries × 8
//! keys keep their logits in 8 accumulators; row r reads the keys shifted by r, so the 8 rows
//! share one load of each encoding and the skew costs nothing. The block's softmax runs on its
//! `[QUERIES, L]` rows in L1, then the value product accumulates `4 × 16` outputs at a time in
//! registers. Nothing of size `L × L` is written. Each logit is summed over the channels in
//! the AVX-512 kernel's order; the softmax sums 8 lanes instead of 16. Only compiled for
//! x86-64; callers check [`available`] first.

use std::arch::x86_64::*;

use crate::fast_math::{EXP_LN2_HI, EXP_LN2_LO, EXP_POLY};
pub use crate::x86_64::avx512::attention::{HEAD_DIM, Head};

/// Queries per block of logits (8 accumulators), each with its own key shift.
const QUERIES: usize = 8;
/// Queries per value block (8 accumulators of 16 channels).
const VALUE_ROWS: usize = 4;
/// Channel vectors per value block.
const VALUE_VECS: usize = 2;
const LANES: usize = 8;

pub use super::available;

/// Per-thread buffers: the transposed keys of one head and the rows of one query block.
#[derive(Debug, Default)]
pub struct Buffers {
    /// `[32, L]`
    keys_t: Vec<f32>,
    /// `[QUERIES, L]`
    rows: Vec<f32>,
}

impl Buffers {
    fn prepare(&mut self, h: &Head) {
        let l = h.len;
        self.keys_t.resize(HEAD_DIM * l, 0.0);
        self.rows.resize(QUERIES * l, 0.0);
        for (j, key) in h.k.chunks(h.stride).take(l).enumerate() {
            for (ch, &x) in key[..HEAD_DIM].iter().enumerate() {
                self.keys_t[ch * l + j] = x;
            }
        }
    }
}

/// Attention output of one head: `out[i·out_stride + ch]` for query i and ch < 32 (`out`
/// starts at the head's first output channel). `bf16` must be false (AMX only).
pub fn attend_head(h: &Head, bufs: &mut Buffers, out: &mut [f32], out_stride: usize, bf16: bool) {
    assert!(available(), "AVX2 kernel on a CPU without AVX2 and FMA");
    assert!(!bf16, "bf16 attention needs the AMX kernel");
    h.check();
    assert!(out_stride >= HEAD_DIM && out.len() >= (h.len - 1) * out_stride + HEAD_DIM, "attention output rows");
    bufs.prepare(h);
    // SAFETY: AVX2 and FMA were checked above; every pointer offset is bounded by the checks
    // on `h` and `out` (see the block functions).
    unsafe { attend_head_avx2(h, bufs, out, out_stride) }
}

/// Adds the logits of one head into `summed` (`[L, L]`).
pub fn add_head_logits(h: &Head, bufs: &mut Buffers, summed: &mut [f32]) {
    assert!(available(), "AVX2 kernel on a CPU without AVX2 and FMA");
    h.check();
    assert!(summed.len() >= h.len * h.len, "summed logits size");
    bufs.prepare(h);
    // SAFETY: as in `attend_head`.
    unsafe { add_logits_avx2(h, bufs, summed) }
}

#[target_feature(enable = "avx2,fma")]
fn attend_head_avx2(h: &Head, bufs: &mut Buffers, out: &mut [f32], out_stride: usize) {
    let l = h.len;
    for i0 in (0..l).step_by(QUERIES) {
        let valid = QUERIES.min(l - i0);
        // SAFETY: see `logits_block`.
        unsafe { logits_block(h, &bufs.keys_t, i0, &mut bufs.rows) };
        let mut inv = [0f32; QUERIES];
        for (r, inv) in inv.iter_mut().enumerate().take(valid) {
            // SAFETY: AVX2 and FMA are enabled in this function.
            *inv = 1.0 / unsafe { softmax_numerators(&mut bufs.rows[r * l..(r + 1) * l]) };
        }
        for r0 in (0..valid).step_by(VALUE_ROWS) {
            let rows = &bufs.rows[r0 * l..(r0 + VALUE_ROWS) * l];
            let inv: &[f32; VALUE_ROWS] = inv[r0..r0 + VALUE_ROWS].try_into().expect("value block rows");
            for c0 in (0..HEAD_DIM).step_by(VALUE_VECS * LANES) {
                // SAFETY: see `value_block`.
                unsafe { value_block(h, rows, inv, i0 + r0, VALUE_ROWS.min(valid - r0), c0, out, out_stride) };
            }
        }
    }
}

#[target_feature(enable = "avx2,fma")]
fn add_logits_avx2(h: &Head, bufs: &mut Buffers, summed: &mut [f32]) {
    let l = h.len;
    for i0 in (0..l).step_by(QUERIES) {
        // SAFETY: see `logits_block`.
        unsafe { logits_block(h, &bufs.keys_t, i0, &mut bufs.rows) };
        for r in 0..QUERIES.min(l - i0) {
            let dst = &mut summed[(i0 + r) * l..(i0 + r + 1) * l];
            dst.iter_mut().zip(&bufs.rows[r * l..(r + 1) * l]).for_each(|(o, x)| *o += x);
        }
    }
}

/// `e^x` on 8 lanes for x ≤ 0: the reduction and polynomial of [`crate::fast_math::exp`], the
/// `2^n` built in the exponent bits; below −87.34 (where `2^n` would leave f32's normal range)
/// the result is 0.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn exp8(x: __m256) -> __m256 {
    const LO: f32 = -87.336_55;
    let underflow = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(LO));
    let x = _mm256_max_ps(x, _mm256_set1_ps(LO));
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_HI), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_LO), r);
    let mut p = _mm256_set1_ps(EXP_POLY[0]);
    for &c in &EXP_POLY[1..] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let p = _mm256_fmadd_ps(p, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.0)));
    let scale =
        _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127))));
    _mm256_andnot_ps(underflow, _mm256_mul_ps(p, scale))
}

/// Lanes `lane` with `0 ≤ start + lane < end`, as a `vmaskmovps` mask (all bits set in a lane).
#[inline]
#[target_feature(enable = "avx2")]
fn range_mask(start: isize, end: isize) -> __m256i {
    let lo = (-start).clamp(0, LANES as isize) as i32;
    let hi = (end - start).clamp(0, LANES as isize) as i32;
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let from_lo = _mm256_cmpgt_epi32(lane, _mm256_set1_epi32(lo - 1));
    let below_hi = _mm256_cmpgt_epi32(_mm256_set1_epi32(hi), lane);
    _mm256_and_si256(from_lo, below_hi)
}

/// Sum of the 8 lanes (pairs, then pairs of pairs).
#[inline]
#[target_feature(enable = "avx2")]
fn reduce_add(x: __m256) -> f32 {
    let half = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps::<1>(x));
    let pairs = _mm_add_ps(half, _mm_movehl_ps(half, half));
    _mm_cvtss_f32(_mm_add_ss(pairs, _mm_movehdup_ps(pairs)))
}

#[inline]
#[target_feature(enable = "avx2")]
fn reduce_max(x: __m256) -> f32 {
    let half = _mm_max_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps::<1>(x));
    let pairs = _mm_max_ps(half, _mm_movehl_ps(half, half));
    _mm_cvtss_f32(_mm_max_ss(pairs, _mm_movehdup_ps(pairs)))
}

/// Softmax numerators of one row in place (`e^(x − max)`); returns their sum.
///
/// # Safety
/// AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_numerators(row: &mut [f32]) -> f32 {
    let n = row.len();
    let full = n / LANES * LANES;
    let ptr = row.as_mut_ptr();
    let mut max = _mm256_set1_ps(f32::NEG_INFINITY);
    for j0 in (0..full).step_by(LANES) {
        // SAFETY: j0 + 8 ≤ full ≤ n.
        max = _mm256_max_ps(max, unsafe { _mm256_loadu_ps(ptr.add(j0)) });
    }
    let max = row[full..].iter().copied().fold(reduce_max(max), f32::max);
    let max = _mm256_set1_ps(max);
    let mut sum = _mm256_setzero_ps();
    for j0 in (0..full).step_by(LANES) {
        // SAFETY: j0 + 8 ≤ full ≤ n.
        unsafe {
            let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(ptr.add(j0)), max));
            _mm256_storeu_ps(ptr.add(j0), e);
            sum = _mm256_add_ps(sum, e);
        }
    }
    if full < n {
        let m = range_mask(full as isize, n as isize);
        // SAFETY: lanes masked to j < n.
        unsafe {
            let e = exp8(_mm256_sub_ps(_mm256_maskload_ps(ptr.add(full), m), max));
            let e = _mm256_and_ps(e, _mm256_castsi256_ps(m));
            _mm256_maskstore_ps(ptr.add(full), m, e);
            sum = _mm256_add_ps(sum, e);
        }
    }
    reduce_add(sum)
}

/// Logits of queries `i0..i0+QUERIES` against every key, into `rows` (`[QUERIES, L]`), by
/// diagonals: row r takes the keys `j0+r .. j0+r+8`, so that every row reads the encodings
/// `t = L−1−i0+j0+lane` (one load of k_r and one of q_r per channel). Blocks inside the
/// sequence run unmasked; those at its ends, and the last block of queries, mask their lanes.
/// Rows past the sequence are left as they were; the callers ignore them.
///
/// # Safety
/// AVX2 and FMA; `h` checked, `keys_t` `[32, L]`, `rows` `[QUERIES, L]`.
#[target_feature(enable = "avx2,fma")]
unsafe fn logits_block(h: &Head, keys_t: &[f32], i0: usize, rows: &mut [f32]) {
    let l = h.len as isize;
    let valid = QUERIES.min(h.len - i0);
    let mut queries = [0f32; HEAD_DIM * QUERIES];
    for r in 0..valid {
        for ch in 0..HEAD_DIM {
            queries[ch * QUERIES + r] = h.q[(i0 + r) * h.stride + ch];
        }
    }
    let lanes = LANES as isize;
    let last_shift = QUERIES as isize - 1;
    let mut j0 = -last_shift;
    while j0 < l {
        // SAFETY: the contract of `diagonal_block`, with the unmasked form only where it holds.
        unsafe {
            if valid == QUERIES && j0 >= 0 && j0 + last_shift + lanes <= l {
                diagonal_block::<false>(h, keys_t, &queries, i0, valid, j0, rows);
            } else {
                diagonal_block::<true>(h, keys_t, &queries, i0, valid, j0, rows);
            }
        }
        j0 += lanes;
    }
}

/// One diagonal block of [`logits_block`]: row r, lane λ is query i0+r and key j0 + r + λ,
/// for the `valid` rows that are queries. `MASKED` when some lane or row lies outside the
/// sequence.
///
/// # Safety
/// As [`logits_block`]. Every load and store of a lane outside the sequence (key < 0 or ≥ L,
/// position outside 0..2L−1, row ≥ valid) is masked off; unmasked only when all rows are valid,
/// `0 ≤ j0` and `j0+QUERIES−1+8 ≤ L`.
#[target_feature(enable = "avx2,fma")]
// The row r also places the loads and the accumulators: indices read clearer.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
unsafe fn diagonal_block<const MASKED: bool>(
    h: &Head,
    keys_t: &[f32],
    queries: &[f32; HEAD_DIM * QUERIES],
    i0: usize,
    valid: usize,
    j0: isize,
    rows: &mut [f32],
) {
    let (l, np) = (h.len as isize, 2 * h.len as isize - 1);
    let t0 = l - 1 - i0 as isize + j0;
    let pos_mask = range_mask(t0, np);
    let window_masks: [__m256i; QUERIES] = std::array::from_fn(|r| range_mask(j0 + r as isize, l));
    let mut acc = [_mm256_setzero_ps(); QUERIES];
    for ch in 0..HEAD_DIM {
        // SAFETY: pointers may start before their row (masked lanes only, never read):
        // wrapping arithmetic; unmasked loads are inside the rows by the contract.
        unsafe {
            let k_r = h.k_r.as_ptr().wrapping_offset(ch as isize * np + t0);
            let q_r = h.q_r.as_ptr().wrapping_offset(ch as isize * np + t0);
            let (kr, qr) = if MASKED {
                (_mm256_maskload_ps(k_r, pos_mask), _mm256_maskload_ps(q_r, pos_mask))
            } else {
                (_mm256_loadu_ps(k_r), _mm256_loadu_ps(q_r))
            };
            let keys = keys_t.as_ptr().wrapping_offset(ch as isize * l + j0);
            let q = queries.as_ptr().add(ch * QUERIES);
            for r in 0..QUERIES {
                let key = if MASKED {
                    _mm256_maskload_ps(keys.wrapping_add(r), window_masks[r])
                } else {
                    _mm256_loadu_ps(keys.add(r))
                };
                let qi = _mm256_set1_ps(*q.add(r));
                acc[r] = _mm256_fmadd_ps(qi, _mm256_add_ps(key, kr), acc[r]);
                acc[r] = _mm256_fmadd_ps(key, qr, acc[r]);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate().take(valid) {
        let dst = rows.as_mut_ptr().wrapping_offset(r as isize * l + j0 + r as isize);
        // SAFETY: row r < valid of `rows`; masked lanes are keys outside the sequence.
        unsafe {
            if MASKED {
                _mm256_maskstore_ps(dst, window_masks[r], *acc);
            } else {
                _mm256_storeu_ps(dst, *acc);
            }
        }
    }
}

/// `out[i, c0..c0+16] = inv[r] · Σ_j rows[r, j] · v[j, c0..c0+16]` for the `valid` queries
/// i = i0 + r.
///
/// # Safety
/// AVX2 and FMA; `h` checked, `rows` `[VALUE_ROWS, L]`, `c0 + 16 ≤ 32`, `out` checked for L
/// rows at `out_stride`.
#[target_feature(enable = "avx2,fma")]
// Row r also offsets the probabilities it reads.
#[allow(clippy::needless_range_loop, clippy::too_many_arguments)]
unsafe fn value_block(
    h: &Head,
    rows: &[f32],
    inv: &[f32; VALUE_ROWS],
    i0: usize,
    valid: usize,
    c0: usize,
    out: &mut [f32],
    out_stride: usize,
) {
    let l = h.len;
    let mut acc = [[_mm256_setzero_ps(); VALUE_VECS]; VALUE_ROWS];
    for j in 0..l {
        // SAFETY: value row j < L, channels c0..c0+16 < 32 (checked head); rows[r·L + j] with
        // r < VALUE_ROWS is inside `rows`.
        unsafe {
            let v = h.v.as_ptr().add(j * h.stride + c0);
            let vs: [__m256; VALUE_VECS] = std::array::from_fn(|k| _mm256_loadu_ps(v.add(k * LANES)));
            for r in 0..VALUE_ROWS {
                let p = _mm256_set1_ps(*rows.get_unchecked(r * l + j));
                for k in 0..VALUE_VECS {
                    acc[r][k] = _mm256_fmadd_ps(p, vs[k], acc[r][k]);
                }
            }
        }
    }
    for r in 0..valid {
        let scale = _mm256_set1_ps(inv[r]);
        // SAFETY: query i0 + r < L and channels c0..c0+16 of its output row (checked `out`).
        unsafe {
            let dst = out.as_mut_ptr().add((i0 + r) * out_stride + c0);
            for k in 0..VALUE_VECS {
                _mm256_storeu_ps(dst.add(k * LANES), _mm256_mul_ps(acc[r][k], scale));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::{Mask, Projections, Shape, reference};
    use crate::testing::noise;

    #[test]
    fn matches_naive_reference_on_random_shapes() {
        if !available() {
            eprintln!("skipped: no AVX2+FMA");
            return;
        }
        // (len, heads, extra row stride): tiny lengths, lengths below, at and across the 8-query
        // and 8-key blocks and the 4-row value blocks, strided rows as in a fused q|k|v buffer.
        let shapes = [
            (1, 1, 0),
            (2, 1, 0),
            (3, 2, 5),
            (7, 1, 0),
            (8, 1, 0),
            (9, 2, 3),
            (15, 1, 32),
            (16, 4, 0),
            (23, 2, 1),
            (47, 2, 0),
            (100, 1, 7),
            (157, 4, 256),
        ];
        for (seed, (len, heads, extra)) in shapes.into_iter().enumerate() {
            let s = Shape { len, dim: heads * HEAD_DIM, heads };
            let (stride, np) = (s.dim + extra, 2 * len - 1);
            let data: Vec<Vec<f32>> = (0..5)
                .map(|i| noise(if i < 3 { len * stride } else { np * s.dim }, (seed * 10 + i) as u64 + 7))
                .collect();
            let p = Projections { q: &data[0], k: &data[1], v: &data[2], stride, q_r: &data[3], k_r: &data[4] };
            let (want_out, want_logits) = reference(s, &p, Mask::None);
            let mut bufs = Buffers::default();
            let mut got_out = vec![0f32; len * s.dim];
            let mut got_logits = vec![0f32; len * len];
            for e in 0..heads {
                let d = e * HEAD_DIM;
                let h = Head {
                    len,
                    q: &p.q[d..],
                    k: &p.k[d..],
                    v: &p.v[d..],
                    stride,
                    q_r: &p.q_r[d * np..],
                    k_r: &p.k_r[d * np..],
                };
                attend_head(&h, &mut bufs, &mut got_out[d..], s.dim, false);
                add_head_logits(&h, &mut bufs, &mut got_logits);
            }
            for (g, w) in got_logits.iter().zip(&want_logits) {
                assert!((g - w).abs() < 1e-4, "{s:?}: logit {g} vs {w}");
            }
            for (g, w) in got_out.iter().zip(&want_out) {
                assert!((g - w).abs() < 1e-5, "{s:?}: output {g} vs {w}");
            }
        }
    }

    #[test]
    fn exp_matches_f64_and_underflows_to_zero() {
        if !available() {
            eprintln!("skipped: no AVX2+FMA");
            return;
        }
        let mut x = -90.0f32;
        while x <= 0.0 {
            let lanes: [f32; LANES] = std::array::from_fn(|i| x - i as f32 * 0.013);
            let mut got = [0f32; LANES];
            // SAFETY: AVX2 and FMA checked above; both arrays hold 8 lanes.
            unsafe { _mm256_storeu_ps(got.as_mut_ptr(), exp8(_mm256_loadu_ps(lanes.as_ptr()))) };
            for (&g, &x) in got.iter().zip(&lanes) {
                let want = (x as f64).exp();
                if x < -87.336_55 {
                    assert_eq!(g, 0.0, "e^{x}");
                } else {
                    assert!((g as f64 - want).abs() <= 3e-7 * want, "e^{x}: {g} vs {want}");
                }
            }
            x += 0.0371;
        }
    }
}
