//! AVX-512 register-blocked twin of the fused attention kernel (`attention_kernel.rs`) for
//! heads of 32 channels (CSTR's 128 channels over 4 heads), one sequence and head at a time.
//!
//! Blocks of `QUERIES` queries × 16 keys keep their logits in registers: for each channel,
//! `q_i·(k_j + k_r[t]) + k_j·q_r[t]` with `t = L−1−i+j` reads 16 consecutive keys (transposed
//! keys) and 16 consecutive encodings (channel-major encodings), so the skew costs nothing and
//! no `[L, 2L−1]` product is formed. Rows r and r + `SHIFTS` of a block read the same keys,
//! which halves the key loads (unaligned, so mostly cache-line splits: the loads, not the
//! FMAs, bound this loop). The block's softmax runs on its `[QUERIES, L]` rows in L1, then the
//! value product accumulates `8 × 32` outputs at a time in registers. Nothing of size `L × L`
//! is ever written. Only compiled for x86-64; callers check [`available`] first.
//!
//! Inputs (slices start at the head's first channel): `q`, `k`, `v` rows at `stride` apart
//! (q scaled); `q_r`, `k_r` channel-major with rows of `2L−1` positions.

use std::arch::x86_64::*;

use crate::fast_math::{EXP_LN2_HI, EXP_LN2_LO, EXP_POLY};
#[cfg(amx)]
use crate::x86_64::amx;
#[cfg(amx)]
use crate::x86_64::amx::attention as attention_amx;

/// Channels per head this kernel is written for.
pub const HEAD_DIM: usize = 32;
/// Queries per block of logits (16 accumulators): two groups of [`SHIFTS`] rows that share
/// their key loads.
const QUERIES: usize = 16;
/// Distinct key shifts of a block: rows r and r + SHIFTS read the same keys.
const SHIFTS: usize = 8;
const GROUPS: usize = QUERIES / SHIFTS;
/// Queries per value block (16 accumulators).
const VALUE_ROWS: usize = 8;
const LANES: usize = 16;

pub use super::available;

/// Per-thread buffers: the transposed keys of one head and the rows of one query block.
#[derive(Debug, Default)]
pub struct Buffers {
    /// `[32, L]`
    keys_t: Vec<f32>,
    /// `[2·QUERIES, L]`
    rows: Vec<f32>,
    /// The head's values in bf16 tiles, for the AMX value product
    #[cfg(amx)]
    values: amx::PackedValues,
    #[cfg(amx)]
    value_scratch: amx::ValueScratch,
    /// The head's queries, keys and encodings in bf16 tiles, for the AMX logits
    #[cfg(amx)]
    head: attention_amx::PackedHead,
}

/// One head of one sequence, as slices starting at the head's first channel.
#[derive(Debug, Clone, Copy)]
pub struct Head<'a> {
    pub len: usize,
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub stride: usize,
    pub q_r: &'a [f32],
    pub k_r: &'a [f32],
}

impl Head<'_> {
    pub(crate) fn check(&self) {
        let (l, np) = (self.len, 2 * self.len - 1);
        let tokens = (l - 1) * self.stride + HEAD_DIM;
        assert!(l > 0 && self.stride >= HEAD_DIM, "attention head shape");
        assert!(self.q.len() >= tokens && self.k.len() >= tokens && self.v.len() >= tokens, "attention head rows");
        // channel-major encodings: the head's 32 rows of np positions
        assert!(self.q_r.len() >= HEAD_DIM * np && self.k_r.len() >= HEAD_DIM * np, "attention head encodings");
    }
}

impl Buffers {
    fn prepare(&mut self, h: &Head) {
        let l = h.len;
        self.keys_t.resize(HEAD_DIM * l, 0.0);
        // two blocks of queries: the AMX value product takes 32 rows at a time
        self.rows.resize(2 * QUERIES * l, 0.0);
        let full = l / LANES * LANES;
        // SAFETY: AVX-512F is checked by the callers; keys j < full are inside `h.k` (checked).
        unsafe { transpose_keys(h, full, &mut self.keys_t) };
        for (j, key) in h.k.chunks(h.stride).take(l).enumerate().skip(full) {
            for (ch, &x) in key[..HEAD_DIM].iter().enumerate() {
                self.keys_t[ch * l + j] = x;
            }
        }
    }
}

/// `keys_t[ch·L + j] = k[j·stride + ch]` for keys `j < full` (a multiple of 16), 16 keys of
/// one channel per gather.
///
/// # Safety
/// AVX-512F must be available, `h` checked, and `full ≤ h.len`.
#[target_feature(enable = "avx512f")]
unsafe fn transpose_keys(h: &Head, full: usize, keys_t: &mut [f32]) {
    let l = h.len;
    assert!(full <= l && keys_t.len() >= HEAD_DIM * l && full.is_multiple_of(LANES), "key transpose bounds");
    let stride = i32::try_from(h.stride).expect("attention stride fits i32");
    let offsets = _mm512_mullo_epi32(
        _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
        _mm512_set1_epi32(stride),
    );
    for j0 in (0..full).step_by(LANES) {
        for ch in 0..HEAD_DIM {
            // SAFETY: the gather reads k[(j0 + lane)·stride + ch] for keys < full ≤ L, inside
            // `h.k` by `Head::check`; the store writes keys_t[ch·L + j0..+16] < 32·L.
            unsafe {
                let column = _mm512_i32gather_ps::<4>(offsets, h.k.as_ptr().add(j0 * h.stride + ch).cast());
                _mm512_storeu_ps(keys_t.as_mut_ptr().add(ch * l + j0), column);
            }
        }
    }
}

/// Attention output of one head: `out[i·out_stride + ch]` for query i and ch < 32 (`out`
/// starts at the head's first output channel). With `bf16` (on AMX CPUs only), the logits'
/// and the value product's inputs are rounded to bf16 (`attention_amx.rs`).
pub fn attend_head(h: &Head, bufs: &mut Buffers, out: &mut [f32], out_stride: usize, bf16: bool) {
    assert!(available(), "AVX-512 kernel on a CPU without AVX-512");
    h.check();
    assert!(out_stride >= HEAD_DIM && out.len() >= (h.len - 1) * out_stride + HEAD_DIM, "attention output rows");
    #[cfg(amx)]
    if bf16 {
        // SAFETY: as below.
        return unsafe { attend_head_amx(h, bufs, out, out_stride) };
    }
    assert!(!bf16, "bf16 attention needs the AMX kernel");
    bufs.prepare(h);
    // SAFETY: AVX-512F was checked above; every pointer offset is bounded by the checks on
    // `h` and `out` (see the block functions).
    unsafe { attend_head_avx512(h, bufs, out, out_stride) }
}

/// [`attend_head_avx512`] on AMX tiles: logits of 16 queries at a time (`attention_amx`),
/// the softmax in f32, then 32 rows of numerators, rounded to bf16, times the head's values.
#[cfg(amx)]
#[target_feature(enable = "avx512f")]
fn attend_head_amx(h: &Head, bufs: &mut Buffers, out: &mut [f32], out_stride: usize) {
    const ROWS: usize = amx::VALUE_ROWS;
    const { assert!(ROWS == 2 * attention_amx::BLOCK && HEAD_DIM == amx::HEAD_DIM && HEAD_DIM == attention_amx::HEAD_DIM) };
    let l = h.len;
    bufs.values.pack(h.v, h.stride, l);
    bufs.head.pack(l, h.q, h.k, h.stride, h.q_r, h.k_r);
    bufs.rows.resize(ROWS * l, 0.0);
    let tiles = amx::TileScope::new();
    for i0 in (0..l).step_by(ROWS) {
        let valid = ROWS.min(l - i0);
        for q0 in (0..valid).step_by(attention_amx::BLOCK) {
            bufs.head.logits(&tiles, i0 + q0, &mut bufs.rows[q0 * l..]);
        }
        let mut inv = [0f32; ROWS];
        for (r, inv) in inv.iter_mut().enumerate().take(valid) {
            // SAFETY: AVX-512F is enabled in this function.
            *inv = 1.0 / unsafe { softmax_numerators(&mut bufs.rows[r * l..(r + 1) * l]) };
        }
        let sums = amx::weighted_values(&tiles, &bufs.rows, valid, &bufs.values, &mut bufs.value_scratch);
        for (r, (row, &inv)) in sums.chunks(HEAD_DIM).zip(&inv).enumerate().take(valid) {
            let dst = &mut out[(i0 + r) * out_stride..][..HEAD_DIM];
            dst.iter_mut().zip(row).for_each(|(o, &x)| *o = x * inv);
        }
    }
}

/// Adds the logits of one head into `summed` (`[L, L]`).
pub fn add_head_logits(h: &Head, bufs: &mut Buffers, summed: &mut [f32]) {
    assert!(available(), "AVX-512 kernel on a CPU without AVX-512");
    h.check();
    assert!(summed.len() >= h.len * h.len, "summed logits size");
    bufs.prepare(h);
    // SAFETY: as in `attend_head`.
    unsafe { add_logits_avx512(h, bufs, summed) }
}

#[target_feature(enable = "avx512f")]
fn attend_head_avx512(h: &Head, bufs: &mut Buffers, out: &mut [f32], out_stride: usize) {
    let l = h.len;
    for i0 in (0..l).step_by(QUERIES) {
        let valid = QUERIES.min(l - i0);
        // SAFETY: see `logits_block`.
        unsafe { logits_block(h, &bufs.keys_t, i0, &mut bufs.rows) };
        let mut inv = [0f32; QUERIES];
        for (r, inv) in inv.iter_mut().enumerate().take(valid) {
            // SAFETY: AVX-512F is enabled in this function.
            *inv = 1.0 / unsafe { softmax_numerators(&mut bufs.rows[r * l..(r + 1) * l]) };
        }
        for r0 in (0..valid).step_by(VALUE_ROWS) {
            let rows = &bufs.rows[r0 * l..(r0 + VALUE_ROWS) * l];
            let inv: &[f32; VALUE_ROWS] = inv[r0..r0 + VALUE_ROWS].try_into().expect("value block rows");
            // SAFETY: see `value_block`.
            unsafe { value_block(h, rows, inv, i0 + r0, VALUE_ROWS.min(valid - r0), out, out_stride) };
        }
    }
}

#[target_feature(enable = "avx512f")]
fn add_logits_avx512(h: &Head, bufs: &mut Buffers, summed: &mut [f32]) {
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

/// `e^x` on 16 lanes for x ≤ 0 (below −104 the result underflows to 0, as in f32): Cody–Waite
/// reduction `x = n·ln2 + r`, the degree-7 polynomial of [`crate::fast_math::exp`], and
/// `vscalefps` for the `2^n` (which also handles the underflow).
#[inline]
#[target_feature(enable = "avx512f")]
fn exp16(x: __m512) -> __m512 {
    let x = _mm512_max_ps(x, _mm512_set1_ps(-104.0));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
        x,
        _mm512_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(EXP_LN2_HI), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(EXP_LN2_LO), r);
    let mut p = _mm512_set1_ps(EXP_POLY[0]);
    for &c in &EXP_POLY[1..] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let p = _mm512_fmadd_ps(p, _mm512_mul_ps(r, r), _mm512_add_ps(r, _mm512_set1_ps(1.0)));
    _mm512_scalef_ps(p, n)
}

/// Softmax numerators of one row in place (`e^(x − max)`); returns their sum.
///
/// # Safety
/// AVX-512F.
#[target_feature(enable = "avx512f")]
unsafe fn softmax_numerators(row: &mut [f32]) -> f32 {
    let n = row.len();
    let ptr = row.as_mut_ptr();
    let mut max = _mm512_set1_ps(f32::NEG_INFINITY);
    for j0 in (0..n).step_by(LANES) {
        let m = range_mask(j0 as isize, n as isize);
        // SAFETY: lanes masked to j < n.
        max = _mm512_mask_max_ps(max, m, max, unsafe { _mm512_maskz_loadu_ps(m, ptr.add(j0)) });
    }
    let max = _mm512_set1_ps(_mm512_reduce_max_ps(max));
    let mut sum = _mm512_setzero_ps();
    for j0 in (0..n).step_by(LANES) {
        let m = range_mask(j0 as isize, n as isize);
        // SAFETY: lanes masked to j < n, inside the row; AVX-512F is enabled in this function.
        unsafe {
            let e = exp16(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, ptr.add(j0)), max));
            _mm512_mask_storeu_ps(ptr.add(j0), m, e);
            sum = _mm512_mask_add_ps(sum, m, sum, e);
        }
    }
    _mm512_reduce_add_ps(sum)
}

/// Logits of queries `i0..i0+QUERIES` against every key, into `rows` (`[QUERIES, L]`), by
/// diagonals: row r = g·SHIFTS + s takes the keys `j0+s .. j0+s+16`, so that the rows of group g
/// all read the encodings `t = L−1−i0−g·SHIFTS+j0+lane` (one load of k_r and one of q_r per
/// channel and group) and both groups share each key window. Blocks inside the sequence run unmasked; those at its
/// ends, and the last block of queries, mask their lanes. Rows past the sequence are left
/// as they were; the callers ignore them.
///
/// # Safety
/// AVX-512F; `h` checked, `keys_t` `[32, L]`, `rows` `[QUERIES, L]`.
#[target_feature(enable = "avx512f")]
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
    let last_shift = SHIFTS as isize - 1;
    let mut j0 = -last_shift;
    while j0 < l {
        if valid == QUERIES && j0 >= 0 && j0 + last_shift + lanes <= l {
            // SAFETY: the unmasked form's condition (all rows valid, the window inside 0..L)
            // holds, and `h`, `keys_t` and `rows` are as `diagonal_block` needs (this contract).
            unsafe { diagonal_block::<false>(h, keys_t, &queries, i0, valid, j0, rows) };
        } else {
            // SAFETY: the masked form needs only this function's contract.
            unsafe { diagonal_block::<true>(h, keys_t, &queries, i0, valid, j0, rows) };
        }
        j0 += lanes;
    }
}

/// Lanes `lane` with `0 ≤ start + lane < end`.
#[inline(always)]
fn range_mask(start: isize, end: isize) -> __mmask16 {
    let lo = (-start).clamp(0, LANES as isize);
    let hi = (end - start).clamp(0, LANES as isize);
    if hi <= lo { 0 } else { ((((1u32 << hi) - 1) >> lo) << lo) as __mmask16 }
}

/// One diagonal block of [`logits_block`]: row r, lane λ is query i0+r and key
/// j0 + (r mod SHIFTS) + λ, for the `valid` rows that are queries. `MASKED` when some lane or
/// row lies outside the sequence.
///
/// # Safety
/// As [`logits_block`]. Every load and store of a lane outside the sequence (key < 0 or ≥ L,
/// position outside 0..2L−1, row ≥ valid) is masked off; unmasked only when all rows are valid,
/// `0 ≤ j0` and `j0+SHIFTS−1+16 ≤ L`.
#[target_feature(enable = "avx512f")]
// The shift s and the row r also place the loads and the accumulators: indices read clearer.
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
    // Group g's queries are SHIFTS·g further on, so its positions start SHIFTS·g lower.
    let t0: [isize; GROUPS] = std::array::from_fn(|g| l - 1 - i0 as isize + j0 - (g * SHIFTS) as isize);
    let pos_masks: [__mmask16; GROUPS] = std::array::from_fn(|g| range_mask(t0[g], np));
    let window_masks: [__mmask16; SHIFTS] = std::array::from_fn(|s| range_mask(j0 + s as isize, l));
    let store_masks: [__mmask16; QUERIES] =
        std::array::from_fn(|r| if r < valid { window_masks[r % SHIFTS] } else { 0 });
    let mut acc = [_mm512_setzero_ps(); QUERIES];
    for ch in 0..HEAD_DIM {
        // SAFETY: every lane outside the positions 0..2L−1 or the keys 0..L is masked off in the
        // masked form, and the unmasked form runs only where none is (this function's
        // contract); `queries` holds HEAD_DIM × QUERIES values, so q + r is inside it.
        unsafe {
            // Pointers may start before their row (masked lanes only): wrapping arithmetic.
            let pos: [(__m512, __m512); GROUPS] = std::array::from_fn(|g| {
                let k_r = h.k_r.as_ptr().wrapping_offset(ch as isize * np + t0[g]);
                let q_r = h.q_r.as_ptr().wrapping_offset(ch as isize * np + t0[g]);
                if MASKED {
                    (_mm512_maskz_loadu_ps(pos_masks[g], k_r), _mm512_maskz_loadu_ps(pos_masks[g], q_r))
                } else {
                    (_mm512_loadu_ps(k_r), _mm512_loadu_ps(q_r))
                }
            });
            let keys = keys_t.as_ptr().wrapping_offset(ch as isize * l + j0);
            let q = queries.as_ptr().add(ch * QUERIES);
            for s in 0..SHIFTS {
                let key = if MASKED {
                    _mm512_maskz_loadu_ps(window_masks[s], keys.wrapping_add(s))
                } else {
                    _mm512_loadu_ps(keys.add(s))
                };
                for (g, &(kr, qr)) in pos.iter().enumerate() {
                    let r = g * SHIFTS + s;
                    let qi = _mm512_set1_ps(*q.add(r));
                    acc[r] = _mm512_fmadd_ps(qi, _mm512_add_ps(key, kr), acc[r]);
                    acc[r] = _mm512_fmadd_ps(key, qr, acc[r]);
                }
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        let dst = rows.as_mut_ptr().wrapping_offset(r as isize * l + j0 + (r % SHIFTS) as isize);
        // SAFETY: row r < QUERIES of `rows` (`[QUERIES, L]`); lanes outside the row's keys, and
        // rows ≥ valid, are masked off unless the unmasked form's condition holds.
        unsafe {
            if MASKED {
                _mm512_mask_storeu_ps(dst, store_masks[r], *acc);
            } else {
                _mm512_storeu_ps(dst, *acc);
            }
        }
    }
}

/// `out[i] = inv[r] · Σ_j rows[r, j] · v[j]` for the `valid` queries i = i0 + r, 32 channels.
///
/// # Safety
/// AVX-512F; `h` checked, `rows` `[QUERIES, L]`, `out` checked for L rows at `out_stride`.
#[target_feature(enable = "avx512f")]
// Row r also offsets the probabilities it reads.
#[allow(clippy::needless_range_loop)]
unsafe fn value_block(
    h: &Head,
    rows: &[f32],
    inv: &[f32; VALUE_ROWS],
    i0: usize,
    valid: usize,
    out: &mut [f32],
    out_stride: usize,
) {
    let l = h.len;
    let mut acc = [[_mm512_setzero_ps(); 2]; VALUE_ROWS];
    for j in 0..l {
        // SAFETY: key j < L of the checked head (32 values at row j of `v`), and probability
        // r·L + j < VALUE_ROWS·L ≤ QUERIES·L, inside `rows`.
        unsafe {
            let v = h.v.as_ptr().add(j * h.stride);
            let (v0, v1) = (_mm512_loadu_ps(v), _mm512_loadu_ps(v.add(LANES)));
            for r in 0..VALUE_ROWS {
                let p = _mm512_set1_ps(*rows.get_unchecked(r * l + j));
                acc[r][0] = _mm512_fmadd_ps(p, v0, acc[r][0]);
                acc[r][1] = _mm512_fmadd_ps(p, v1, acc[r][1]);
            }
        }
    }
    for r in 0..valid {
        let scale = _mm512_set1_ps(inv[r]);
        // SAFETY: query i0 + r < L, and `out` is checked for L rows of 32 channels at `out_stride`.
        unsafe {
            let dst = out.as_mut_ptr().add((i0 + r) * out_stride);
            _mm512_storeu_ps(dst, _mm512_mul_ps(acc[r][0], scale));
            _mm512_storeu_ps(dst.add(LANES), _mm512_mul_ps(acc[r][1], scale));
        }
    }
}
