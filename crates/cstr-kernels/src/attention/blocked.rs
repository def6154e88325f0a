//! The register-blocked attention kernel for heads of [`HEAD_DIM`] channels, written once for
//! every SIMD level: one sequence and head at a time, nothing of size `L × L` is ever written.
//!
//! # The scheme
//! Blocks of `QUERIES` queries × `LANES` keys keep their logits in registers. For each channel,
//! `q_i·(k_j + k_r[t]) + k_j·q_r[t]` with `t = L−1−i+j` reads `LANES` consecutive keys (the keys
//! are transposed per head) and `LANES` consecutive encodings (they are channel-major), so the
//! skew costs nothing and no `[L, 2L−1]` product is formed: row `r = g·SHIFTS + s` of a block
//! takes the keys shifted by `s`, so that the `SHIFTS` rows of group `g` share one load of each
//! encoding and the `GROUPS` groups share each key load. The transposed keys and the block's
//! rows of logits have margins of [`Blocking::PAD`] lanes on both sides, so that the blocks at
//! the sequence's ends and the last block of queries load keys and store logits unmasked like
//! every other: their lanes outside the sequence read whatever the key margins hold and land
//! in the logits' margins, which nothing reads. Only the encodings are loaded masked, in the
//! corner blocks whose positions leave `0..2L−1`. (Masked loads and stores were what the ends
//! cost: on a Zen 3 core, by `perf` samples, a masked block took about twice an inner one's
//! time.) The block's softmax then runs on its `[QUERIES, L]` rows in L1, and the value
//! product accumulates `VALUE_ROWS × VALUE_VECS` vectors of outputs at a time in registers.
//!
//! # The interface a level implements
//! A level contributes only its half, the [`Kernel`] trait: its vector type ([`F32Vector`]),
//! the two steps of `e^x` that differ between instruction sets (rounding to an integer and
//! scaling by `2^n`, with its underflow), optionally its key transpose (AVX-512 gathers), and
//! its entry point [`Kernel::run`], which compiles [`Blocking::run`] with the level's CPU
//! features and its register blocking (the [`Blocking`] type's constants), and optionally its
//! own instruction stream for a block's products ([`Kernel::own_diagonal`]; AVX2 has one in
//! assembly, tested bit for bit against the driver's loop). The levels:
//! `x86_64::avx512::attention` (16 lanes, 16 queries = 2 groups × 8 shifts, values 8 rows × 2
//! vectors), `x86_64::avx2::attention` (8 lanes, 8 queries = 2 groups × 4 shifts, values 4 × 2) and
//! `aarch64::neon::attention` (4 lanes, 16 queries = 4 × 4, values 4 × 4). A new level is one
//! such file and one arm in `attention::blocked_kernel`.
//!
//! Every level sums each logit over the channels in the same order, so the logits are the same
//! bits at every level that rounds its FMAs once; the softmax sums `LANES` partial sums, so its
//! last bits depend on the lane width. The x86 levels' operations are, one for one, those of
//! the kernels they replaced (the same bits).
//!
//! Inputs (slices start at the head's first channel): `q`, `k`, `v` rows at `stride` apart
//! (q scaled); `q_r`, `k_r` channel-major with rows of `2L−1` positions.

use std::marker::PhantomData;

use super::{Projections, Shape};
use crate::fast_math::{EXP_LN2_HI, EXP_LN2_LO, EXP_POLY};
use crate::isa::{Isa, Level};
use crate::simd::F32Vector;

/// Channels per head the blocked kernel is written for (CSTR's 128 channels over 4 heads).
pub const HEAD_DIM: usize = 32;

/// One head of one sequence of `len` tokens: its projections as slices that start at the
/// head's first channel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Head<'a> {
    pub len: usize,
    pub p: Projections<'a>,
}

impl Head<'_> {
    /// Panics unless every row the kernels read lies inside the slices.
    pub(crate) fn check(&self) {
        assert!(self.len > 0, "attention head of no tokens");
        self.p.check(Shape { len: self.len, dim: HEAD_DIM, heads: 1 });
    }
}

/// Per-thread buffers: the transposed keys of one head and the rows of one query block, each
/// row with margins of [`Blocking::PAD`] lanes on both sides, and (for a level with
/// [`Kernel::SPLAT_QUERIES`]) the block's query values repeated over a vector each.
#[derive(Debug, Default)]
pub struct Buffers {
    /// `[32, PAD + L + PAD]`
    keys_t: Vec<f32>,
    /// `[QUERIES, PAD + L + PAD]`
    rows: Vec<f32>,
    /// `[32, QUERIES, LANES]`, empty unless the level asks for it
    splats: Vec<f32>,
}

/// What [`Kernel::run`] computes for one head.
pub(crate) enum Task<'a> {
    /// The attention output: `out[i·out_stride + ch]` for query i and ch < 32 (`out` starts at
    /// the head's first output channel).
    Attend { out: &'a mut [f32], out_stride: usize },
    /// The head's logits added into `summed` (`[L, L]`).
    AddLogits { summed: &'a mut [f32] },
}

/// One level's half of the blocked kernel. Its methods other than [`Kernel::run`] are
/// `#[inline(always)]` without CPU features of their own, like [`F32Vector`]'s: they are
/// compiled into `run`.
pub(crate) trait Kernel {
    /// The level's f32 vector; its lanes run along the keys (logits) and channels (values).
    type V: F32Vector;
    /// The level this kernel needs.
    const LEVEL: Level;
    /// Where `e^x` clamps its argument from below, so that `2^n` stays in the level's range.
    const EXP_FLOOR: f32;
    /// Whether the level's [`Kernel::own_diagonal`] reads each query value as a vector of
    /// copies ([`Diagonal::splats`], made once per block of queries) rather than broadcasting
    /// it in every block.
    const SPLAT_QUERIES: bool = false;

    /// Whether this CPU has the level: the soundness check of [`attend_head`] and
    /// [`add_head_logits`].
    fn available() -> bool {
        Isa::detected().has(Self::LEVEL)
    }

    /// Lane-wise rounding to the nearest integer, ties to even.
    ///
    /// # Safety
    /// The level's CPU features.
    unsafe fn round(x: Self::V) -> Self::V;

    /// `p·2^n` for integral `n`, and 0 where the level's `e^x` underflows (`x` is the argument
    /// before the clamp).
    ///
    /// # Safety
    /// The level's CPU features.
    unsafe fn scale(p: Self::V, n: Self::V, x: Self::V) -> Self::V;

    /// `keys_t[ch·row + j] = k[j·stride + ch]` for `j < L`, `row ≥ L`, `keys_t` holding
    /// `31·row + L` values.
    ///
    /// # Safety
    /// The level's CPU features; `h` checked.
    unsafe fn transpose_keys(h: &Head, keys_t: &mut [f32], row: usize) {
        copy_keys(h, 0, keys_t, row);
    }

    /// [`Blocking::run`] with the level's CPU features and blocking.
    ///
    /// # Safety
    /// The level's CPU features; `h` checked, the task's output checked for `h` (as
    /// [`attend_head`] and [`add_head_logits`] do).
    unsafe fn run(h: &Head, bufs: &mut Buffers, task: Task<'_>);

    /// The logits of one diagonal block in the unmasked form, by the level's own instruction
    /// stream for the driver's operations (the same FMAs in the same order: the same bits), or
    /// `None` where it has none for this blocking and [`Blocking`]'s loop runs (the default).
    ///
    /// # Safety
    /// The level's CPU features; every load `d` describes inside its buffer.
    #[inline(always)]
    unsafe fn own_diagonal<const QUERIES: usize, const SHIFTS: usize, const GROUPS: usize>(
        d: &Diagonal<'_, QUERIES>,
    ) -> Option<[Self::V; QUERIES]> {
        let _ = d;
        None
    }
}

/// What one diagonal block's products read ([`Blocking::diagonal_block`], and a level's
/// [`Kernel::own_diagonal`]), for a blocking of `QUERIES = GROUPS · SHIFTS`: channel ch's key
/// window of shift s at `keys + ch·key_row + s` (s < SHIFTS); group g's encodings at
/// `k_r`/`q_r` `+ ch·positions + t0 − g·SHIFTS`
/// (`k_r`, `q_r` at the head's first channel and position 0; `t0` may be negative, in the
/// masked form only); query row r's value of channel ch at `queries[ch][r]`, and, for a level
/// with [`Kernel::SPLAT_QUERIES`], repeated over the `LANES` values from
/// `splats[(ch·QUERIES + r)·LANES]`.
pub(crate) struct Diagonal<'a, const QUERIES: usize> {
    pub keys: *const f32,
    pub key_row: usize,
    pub k_r: *const f32,
    pub q_r: *const f32,
    /// Positions per channel, 2L − 1.
    pub positions: usize,
    pub t0: isize,
    pub queries: &'a [[f32; QUERIES]; HEAD_DIM],
    /// `[32, QUERIES, LANES]`; empty unless the level has [`Kernel::SPLAT_QUERIES`].
    #[cfg_attr(not(target_arch = "x86_64"), expect(dead_code, reason = "only the AVX2 assembly reads it"))]
    pub splats: &'a [f32],
}

/// Attention output of one head at level `K`: `out[i·out_stride + ch]` for query i and ch < 32.
pub(crate) fn attend_head<K: Kernel>(h: &Head, bufs: &mut Buffers, out: &mut [f32], out_stride: usize) {
    assert!(K::available(), "attention kernel on a CPU without its level");
    h.check();
    assert!(out_stride >= HEAD_DIM && out.len() >= (h.len - 1) * out_stride + HEAD_DIM, "attention output rows");
    // SAFETY: the level's features were checked above, and `h` and `out` against each other.
    unsafe { K::run(h, bufs, Task::Attend { out, out_stride }) }
}

/// Adds the logits of one head, at level `K`, into `summed` (`[L, L]`).
pub(crate) fn add_head_logits<K: Kernel>(h: &Head, bufs: &mut Buffers, summed: &mut [f32]) {
    assert!(K::available(), "attention kernel on a CPU without its level");
    h.check();
    assert!(summed.len() >= h.len * h.len, "summed logits size");
    // SAFETY: as in `attend_head`.
    unsafe { K::run(h, bufs, Task::AddLogits { summed }) }
}

/// `keys_t[ch·row + j] = k[j·stride + ch]` for the keys `j ≥ from` (`h` checked, `keys_t`
/// holding `31·row + L` values).
#[inline(always)]
pub(crate) fn copy_keys(h: &Head, from: usize, keys_t: &mut [f32], row: usize) {
    for (j, key) in h.p.k.chunks(h.p.stride).take(h.len).enumerate().skip(from) {
        for (ch, &x) in key[..HEAD_DIM].iter().enumerate() {
            keys_t[ch * row + j] = x;
        }
    }
}

/// `e^x` on the lanes of level `K`'s vector for x ≤ 0: the Cody–Waite reduction
/// `x = n·ln2 + r` and the degree-7 polynomial of [`crate::fast_math::exp`] with fused
/// multiply-adds, then the level's `2^n`. Below [`Kernel::EXP_FLOOR`] (or the level's
/// underflow) the result is 0 or a subnormal.
///
/// # Safety
/// The level's CPU features.
#[inline(always)]
pub(crate) unsafe fn exp<K: Kernel>(x: K::V) -> K::V {
    // SAFETY: the level's features (this function's contract).
    unsafe {
        let clamped = x.max(K::V::splat(K::EXP_FLOOR));
        let n = K::round(clamped.mul(K::V::splat(std::f32::consts::LOG2_E)));
        let r = K::V::neg_mul_add(n, K::V::splat(EXP_LN2_HI), clamped);
        let r = K::V::neg_mul_add(n, K::V::splat(EXP_LN2_LO), r);
        let mut p = K::V::splat(EXP_POLY[0]);
        for &c in &EXP_POLY[1..] {
            p = K::V::mul_add(p, r, K::V::splat(c));
        }
        let p = K::V::mul_add(p, r.mul(r), r.add(K::V::splat(1.0)));
        K::scale(p, n, x)
    }
}

/// Softmax numerators of one row in place (`e^(x − max)`); returns their sum. The sum runs in
/// `LANES` partial sums, which the level's [`F32Vector::reduce_add`] adds up.
///
/// # Safety
/// The level's CPU features.
#[inline(always)]
pub(crate) unsafe fn softmax_numerators<K: Kernel>(row: &mut [f32]) -> f32 {
    let (n, lanes) = (row.len(), K::V::LANES);
    let full = n / lanes * lanes;
    // SAFETY: the level's features; every unmasked access is inside `j0 + LANES ≤ full ≤ n`,
    // the masked ones touch only lanes below n.
    unsafe {
        let mut max = K::V::splat(f32::NEG_INFINITY);
        for j0 in (0..full).step_by(lanes) {
            max = max.max(K::V::load(row.as_ptr().add(j0)));
        }
        // The maximum is exact in any order: the tail may join it as scalars.
        let max = K::V::splat(row[full..].iter().copied().fold(max.reduce_max(), f32::max));
        let ptr = row.as_mut_ptr();
        let mut sum = K::V::zero();
        for j0 in (0..full).step_by(lanes) {
            let e = exp::<K>(K::V::load(ptr.add(j0)).sub(max));
            e.store(ptr.add(j0));
            sum = sum.add(e);
        }
        if full < n {
            let m = K::V::range_mask(full as isize, n as isize);
            let e = exp::<K>(K::V::load_masked(m, ptr.add(full)).sub(max));
            e.store_masked(m, ptr.add(full));
            // Read back: the tail's numerators and zeros, so the other lanes' sums stay as they were.
            sum = sum.add(K::V::load_masked(m, ptr.add(full)));
        }
        sum.reduce_add()
    }
}

/// A level's register blocking of the kernel: `QUERIES = GROUPS · SHIFTS` queries per block of
/// logits, `VALUE_ROWS` queries × `VALUE_VECS` vectors of channels per block of the value
/// product. Its [`Blocking::run`] is the whole driver; a level's [`Kernel::run`] instantiates
/// it.
pub(crate) struct Blocking<
    K,
    const QUERIES: usize,
    const SHIFTS: usize,
    const GROUPS: usize,
    const VALUE_ROWS: usize,
    const VALUE_VECS: usize,
>(PhantomData<K>);

impl<
    K: Kernel,
    const QUERIES: usize,
    const SHIFTS: usize,
    const GROUPS: usize,
    const VALUE_ROWS: usize,
    const VALUE_VECS: usize,
> Blocking<K, QUERIES, SHIFTS, GROUPS, VALUE_ROWS, VALUE_VECS>
{
    const LANES: usize = K::V::LANES;
    /// The margin before and after each row of the transposed keys and of the logits: a
    /// block's lanes reach from `SHIFTS − 1` keys before the sequence to `SHIFTS + LANES − 2`
    /// after it.
    pub(crate) const PAD: usize = SHIFTS + K::V::LANES;
    const SHAPE_OK: () = assert!(
        QUERIES == GROUPS * SHIFTS
            && QUERIES.is_multiple_of(VALUE_ROWS)
            && HEAD_DIM.is_multiple_of(VALUE_VECS * K::V::LANES),
        "attention blocking: QUERIES = GROUPS·SHIFTS, VALUE_ROWS divides QUERIES, VALUE_VECS·LANES divides 32"
    );

    /// The task for one head: the keys transposed, then per block of queries its logits and
    /// either the softmax and value product or the sum into the summed logits.
    ///
    /// # Safety
    /// As [`Kernel::run`]; `K`'s CPU features are enabled in the caller.
    #[inline(always)]
    pub(crate) unsafe fn run(h: &Head, bufs: &mut Buffers, task: Task<'_>) {
        let () = Self::SHAPE_OK;
        let row = Self::row(h.len);
        bufs.keys_t.resize(HEAD_DIM * row, 0.0);
        bufs.rows.resize(QUERIES * row, 0.0);
        // SAFETY: the level's features, `h` checked (this function's contract); from the first
        // margin on, `keys_t` holds 31·row + L values.
        unsafe { K::transpose_keys(h, &mut bufs.keys_t[Self::PAD..], row) };
        match task {
            // SAFETY: `out` checked for `h` (this function's contract).
            Task::Attend { out, out_stride } => unsafe { Self::attend(h, bufs, out, out_stride) },
            // SAFETY: as above.
            Task::AddLogits { summed } => unsafe { Self::add_logits(h, bufs, summed) },
        }
    }

    /// The length of a row of the transposed keys and of the logits: the sequence and its
    /// margins.
    fn row(len: usize) -> usize {
        Self::PAD + len + Self::PAD
    }

    /// Row r's logits of the block in `rows`.
    fn logits_row(rows: &mut [f32], len: usize, r: usize) -> &mut [f32] {
        &mut rows[r * Self::row(len) + Self::PAD..][..len]
    }

    /// # Safety
    /// As [`Self::run`], with the keys transposed and `rows` `[QUERIES, PAD + L + PAD]`.
    #[inline(always)]
    unsafe fn attend(h: &Head, bufs: &mut Buffers, out: &mut [f32], out_stride: usize) {
        let (l, row) = (h.len, Self::row(h.len));
        for i0 in (0..l).step_by(QUERIES) {
            let valid = QUERIES.min(l - i0);
            // SAFETY: see `logits_block`.
            unsafe { Self::logits_block(h, &bufs.keys_t, &mut bufs.splats, i0, &mut bufs.rows) };
            let mut inv = [0f32; QUERIES];
            for (r, inv) in inv.iter_mut().enumerate().take(valid) {
                // SAFETY: the level's features (this function's contract).
                *inv = 1.0 / unsafe { softmax_numerators::<K>(Self::logits_row(&mut bufs.rows, l, r)) };
            }
            for r0 in (0..valid).step_by(VALUE_ROWS) {
                let rows = &bufs.rows[r0 * row + Self::PAD..][..(VALUE_ROWS - 1) * row + l];
                let inv: &[f32; VALUE_ROWS] = inv[r0..r0 + VALUE_ROWS].try_into().expect("value block rows");
                for c0 in (0..HEAD_DIM).step_by(VALUE_VECS * Self::LANES) {
                    let block = ValueBlock { i0: i0 + r0, valid: VALUE_ROWS.min(valid - r0), c0 };
                    // SAFETY: see `value_block`.
                    unsafe { Self::value_block(h, rows, inv, block, out, out_stride) };
                }
            }
        }
    }

    /// # Safety
    /// As [`Self::attend`], with `summed` `[L, L]`.
    #[inline(always)]
    unsafe fn add_logits(h: &Head, bufs: &mut Buffers, summed: &mut [f32]) {
        let l = h.len;
        for i0 in (0..l).step_by(QUERIES) {
            // SAFETY: see `logits_block`.
            unsafe { Self::logits_block(h, &bufs.keys_t, &mut bufs.splats, i0, &mut bufs.rows) };
            for r in 0..QUERIES.min(l - i0) {
                let dst = &mut summed[(i0 + r) * l..(i0 + r + 1) * l];
                dst.iter_mut().zip(Self::logits_row(&mut bufs.rows, l, r)).for_each(|(o, x)| *o += *x);
            }
        }
    }

    /// Logits of queries `i0..i0+QUERIES` against every key, into `rows`
    /// (`[QUERIES, PAD + L + PAD]`, from lane PAD), by diagonals: row r = g·SHIFTS + s takes the keys `j0+s ..
    /// j0+s+LANES`, so that the rows of group g all read the encodings `t =
    /// L−1−i0−g·SHIFTS+j0+lane` (one load of k_r and one of q_r per channel and group) and the
    /// groups share each key window. Keys and logits are never masked (the margins take the
    /// lanes outside the sequence); the encodings are, in the blocks whose positions leave
    /// `0..2L−1`. Rows past the sequence (zero queries) are written too; the callers ignore them.
    ///
    /// # Safety
    /// The level's features; `h` checked.
    #[inline(always)]
    unsafe fn logits_block(h: &Head, keys_t: &[f32], splats: &mut Vec<f32>, i0: usize, rows: &mut [f32]) {
        let row = Self::row(h.len);
        assert!(keys_t.len() >= HEAD_DIM * row && rows.len() >= QUERIES * row, "logits block buffers");
        let (l, np) = (h.len as isize, 2 * h.len as isize - 1);
        let mut queries = [[0f32; QUERIES]; HEAD_DIM];
        for r in 0..QUERIES.min(h.len - i0) {
            for (ch, q) in queries.iter_mut().enumerate() {
                q[r] = h.p.q[(i0 + r) * h.p.stride + ch];
            }
        }
        if K::SPLAT_QUERIES {
            // SAFETY: the level's features (this function's contract).
            unsafe { Self::splat_queries(&queries, splats) };
        }
        let splats = &splats[..];
        let lanes = Self::LANES as isize;
        let mut j0 = 1 - SHIFTS as isize;
        while j0 < l {
            // The positions of the block's groups run from its last group's first lane to its
            // first group's last one.
            let first = l - 1 - i0 as isize + j0 - ((GROUPS - 1) * SHIFTS) as isize;
            let last = l - 1 - i0 as isize + j0 + lanes - 1;
            let block = DiagonalBlock { i0, j0 };
            if first >= 0 && last < np {
                // SAFETY: every position the block reads lies inside 0..2L−1, and `h`, `keys_t`
                // and `rows` are as `diagonal_block` needs (this function's contract).
                unsafe { Self::diagonal_block::<false>(h, keys_t, (&queries, splats), block, rows) };
            } else {
                // SAFETY: the masked form needs only this function's contract.
                unsafe { Self::diagonal_block::<true>(h, keys_t, (&queries, splats), block, rows) };
            }
            j0 += lanes;
        }
    }

    /// `splats[(ch·QUERIES + r)·LANES + λ] = queries[ch][r]` for every lane λ.
    ///
    /// # Safety
    /// The level's features.
    #[inline(always)]
    pub(crate) unsafe fn splat_queries(queries: &[[f32; QUERIES]; HEAD_DIM], splats: &mut Vec<f32>) {
        splats.resize(HEAD_DIM * QUERIES * Self::LANES, 0.0);
        for (i, &q) in queries.iter().flatten().enumerate() {
            // SAFETY: i < 32·QUERIES, so lanes i·LANES .. (i + 1)·LANES lie in `splats`; the
            // level's features (this function's contract).
            unsafe { K::V::splat(q).store(splats.as_mut_ptr().add(i * Self::LANES)) };
        }
    }

    /// One diagonal block of [`Self::logits_block`]: row r, lane λ is query i0+r and key
    /// j0 + (r mod SHIFTS) + λ. `MASKED_POSITIONS` when some lane's position lies outside
    /// 0..2L−1; otherwise the level's own form of the products runs where it has one.
    ///
    /// # Safety
    /// As [`Self::logits_block`], with `keys_t` `[32, PAD + L + PAD]` and `rows`
    /// `[QUERIES, PAD + L + PAD]` (checked there) and `1 − SHIFTS ≤ j0 < L`, so that every key
    /// and logit lane lies in its row or its margins. Every encoding load of a position outside
    /// 0..2L−1 is masked off; unmasked only when there is none.
    #[inline(always)]
    unsafe fn diagonal_block<const MASKED_POSITIONS: bool>(
        h: &Head,
        keys_t: &[f32],
        (queries, splats): (&[[f32; QUERIES]; HEAD_DIM], &[f32]),
        DiagonalBlock { i0, j0 }: DiagonalBlock,
        rows: &mut [f32],
    ) {
        let (l, row, pad) = (h.len as isize, Self::row(h.len), Self::PAD as isize);
        let d = Diagonal {
            keys: keys_t.as_ptr().wrapping_offset(pad + j0),
            key_row: row,
            k_r: h.p.k_r.as_ptr(),
            q_r: h.p.q_r.as_ptr(),
            positions: 2 * h.len - 1,
            t0: l - 1 - i0 as isize + j0,
            queries,
            splats,
        };
        // SAFETY: the form's loads lie inside their buffers (this function's contract); the
        // level's features.
        let acc = unsafe {
            match if MASKED_POSITIONS { None } else { K::own_diagonal::<QUERIES, SHIFTS, GROUPS>(&d) } {
                Some(acc) => acc,
                None => Self::diagonal_products::<MASKED_POSITIONS>(&d),
            }
        };
        for (r, acc) in acc.iter().enumerate() {
            let dst = rows.as_mut_ptr().wrapping_offset(r as isize * row as isize + pad + j0 + (r % SHIFTS) as isize);
            // SAFETY: lanes j0 + (r mod SHIFTS) .. + LANES of row r < QUERIES of `rows` lie in
            // the row or its margins (as the keys).
            unsafe { acc.store(dst) };
        }
    }

    /// The products of [`Self::diagonal_block`] by the driver's loop: per channel, the
    /// groups' encodings (masked to 0..2L−1 in the `MASKED_POSITIONS` form), then per shift
    /// one key window shared by the groups.
    ///
    /// # Safety
    /// As [`Self::diagonal_block`], whose block `d` describes.
    #[inline(always)]
    // The shift s and the row r also place the loads and the accumulators: indices read clearer.
    #[allow(clippy::needless_range_loop)]
    pub(crate) unsafe fn diagonal_products<const MASKED_POSITIONS: bool>(d: &Diagonal<'_, QUERIES>) -> [K::V; QUERIES] {
        let np = d.positions as isize;
        // Group g's queries are SHIFTS·g further on, so its positions start SHIFTS·g lower.
        let t0: [isize; GROUPS] = std::array::from_fn(|g| d.t0 - (g * SHIFTS) as isize);
        // SAFETY: the level's features (this function's contract).
        let (pos_masks, mut acc) = unsafe {
            let pos: [_; GROUPS] = std::array::from_fn(|g| K::V::range_mask(t0[g], np));
            (pos, [K::V::zero(); QUERIES])
        };
        for (ch, q) in d.queries.iter().enumerate() {
            // SAFETY: every encoding lane outside the positions 0..2L−1 is masked off in the
            // masked form, and the unmasked form runs only where none is; key lanes
            // j0+s .. j0+s+LANES lie in keys_t's row ch or its margins (this function's
            // contract).
            unsafe {
                // Pointers may start before their row (masked lanes only): wrapping arithmetic.
                // (A loop rather than `array::from_fn`: NEON's masked loads are long enough
                // that LLVM would call the closure.)
                let mut pos = [(K::V::zero(), K::V::zero()); GROUPS];
                for (g, pos) in pos.iter_mut().enumerate() {
                    let k_r = d.k_r.wrapping_offset(ch as isize * np + t0[g]);
                    let q_r = d.q_r.wrapping_offset(ch as isize * np + t0[g]);
                    *pos = if MASKED_POSITIONS {
                        (K::V::load_masked(pos_masks[g], k_r), K::V::load_masked(pos_masks[g], q_r))
                    } else {
                        (K::V::load(k_r), K::V::load(q_r))
                    };
                }
                let keys = d.keys.wrapping_add(ch * d.key_row);
                for s in 0..SHIFTS {
                    let key = K::V::load(keys.wrapping_add(s));
                    for (g, &(kr, qr)) in pos.iter().enumerate() {
                        let r = g * SHIFTS + s;
                        let qi = K::V::splat(q[r]);
                        acc[r] = K::V::mul_add(qi, key.add(kr), acc[r]);
                        acc[r] = K::V::mul_add(key, qr, acc[r]);
                    }
                }
            }
        }
        acc
    }

    /// `out[i, c0..] = inv[r] · Σ_j rows[r·row + j] · v[j, c0..]` for the `valid` queries
    /// i = i0 + r, `VALUE_VECS` vectors of channels from c0; `rows` starts at the first row's
    /// first logit and `row` is [`Self::row`].
    ///
    /// # Safety
    /// The level's features; `h` checked, `c0 + VALUE_VECS·LANES ≤ 32`, `out` checked for L
    /// rows at `out_stride`.
    #[inline(always)]
    // Row r also offsets the probabilities it reads.
    #[allow(clippy::needless_range_loop)]
    unsafe fn value_block(
        h: &Head,
        rows: &[f32],
        inv: &[f32; VALUE_ROWS],
        ValueBlock { i0, valid, c0 }: ValueBlock,
        out: &mut [f32],
        out_stride: usize,
    ) {
        let (l, row, lanes) = (h.len, Self::row(h.len), Self::LANES);
        assert!(rows.len() >= (VALUE_ROWS - 1) * row + l, "value block rows");
        // SAFETY: the level's features (this function's contract).
        let mut acc = [[unsafe { K::V::zero() }; VALUE_VECS]; VALUE_ROWS];
        for j in 0..l {
            // SAFETY: value row j < L, channels c0..c0+VALUE_VECS·LANES ≤ 32 (checked head);
            // rows[r·row + j] with r < VALUE_ROWS is inside `rows` (asserted above).
            unsafe {
                let v = h.p.v.as_ptr().add(j * h.p.stride + c0);
                let vs: [K::V; VALUE_VECS] = std::array::from_fn(|k| K::V::load(v.add(k * lanes)));
                for r in 0..VALUE_ROWS {
                    let p = K::V::splat(*rows.get_unchecked(r * row + j));
                    for k in 0..VALUE_VECS {
                        acc[r][k] = K::V::mul_add(p, vs[k], acc[r][k]);
                    }
                }
            }
        }
        for r in 0..valid {
            // SAFETY: query i0 + r < L and channels c0..c0+VALUE_VECS·LANES of its output row
            // (checked `out`).
            unsafe {
                let scale = K::V::splat(inv[r]);
                let dst = out.as_mut_ptr().add((i0 + r) * out_stride + c0);
                for k in 0..VALUE_VECS {
                    acc[r][k].mul(scale).store(dst.add(k * lanes));
                }
            }
        }
    }
}

/// Where a diagonal block of logits lies: queries from `i0`, keys from `j0` (may be negative:
/// the first blocks start before the sequence).
#[derive(Clone, Copy)]
struct DiagonalBlock {
    i0: usize,
    j0: isize,
}

/// Where a block of the value product lies: queries from `i0` (`valid` inside the sequence),
/// channels from `c0`.
#[derive(Clone, Copy)]
struct ValueBlock {
    i0: usize,
    valid: usize,
    c0: usize,
}

/// Runs `f` with each level's kernel this CPU has (its name, and a softmax and an `e^x` over
/// slices at that level), for the tests.
#[cfg(test)]
pub(crate) mod levels {
    use super::*;

    /// One level under test: its name, and its `e^x` and softmax on slices.
    pub(crate) struct Level {
        pub name: &'static str,
        pub lanes: usize,
        /// `e^x` of `LANES` values
        pub exp: fn(&[f32], &mut [f32]),
        pub softmax: fn(&mut [f32]) -> f32,
    }

    fn level<K: Kernel>(name: &'static str) -> Option<Level> {
        fn exp_lanes<K: Kernel>(x: &[f32], out: &mut [f32]) {
            assert!(x.len() >= K::V::LANES && out.len() >= K::V::LANES);
            // SAFETY: the level was checked when `Level` was made; both slices hold LANES values.
            unsafe { exp::<K>(K::V::load(x.as_ptr())).store(out.as_mut_ptr()) }
        }
        fn softmax<K: Kernel>(row: &mut [f32]) -> f32 {
            // SAFETY: the level was checked when `Level` was made.
            unsafe { softmax_numerators::<K>(row) }
        }
        K::available().then_some(Level { name, lanes: K::V::LANES, exp: exp_lanes::<K>, softmax: softmax::<K> })
    }

    pub(crate) fn available() -> Vec<Level> {
        [
            #[cfg(target_arch = "x86_64")]
            level::<crate::x86_64::avx512::attention::Avx512>("avx512"),
            #[cfg(target_arch = "x86_64")]
            level::<crate::x86_64::avx2::attention::Avx2>("avx2"),
            #[cfg(target_arch = "aarch64")]
            level::<crate::aarch64::neon::attention::Neon>("neon"),
        ]
        .into_iter()
        .flatten()
        .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::levels;

    #[test]
    fn exp_matches_f64_and_underflows_to_zero_at_every_level() {
        let levels = levels::available();
        if levels.is_empty() {
            eprintln!("skipped: this CPU has no level of the blocked attention kernel");
        }
        for level in levels {
            let mut x = -110.0f32;
            while x <= 0.0 {
                let lanes: Vec<f32> = (0..level.lanes).map(|i| x - i as f32 * 0.013).collect();
                let mut got = vec![0f32; level.lanes];
                (level.exp)(&lanes, &mut got);
                for (&g, &x) in got.iter().zip(&lanes) {
                    let want = (x as f64).exp();
                    if x >= -87.3 {
                        assert!((g as f64 - want).abs() <= 3e-7 * want, "{} e^{x}: {g} vs {want}", level.name);
                    } else {
                        // 0 or the subnormal, never more than f32's smallest normal off
                        assert!(
                            g >= 0.0 && (g as f64 - want).abs() <= f32::MIN_POSITIVE as f64,
                            "{} e^{x}: {g}",
                            level.name
                        );
                    }
                    if x < -104.0 {
                        assert_eq!(g, 0.0, "{} e^{x}", level.name);
                    }
                }
                x += 0.0371;
            }
            let mut got = vec![1f32; level.lanes];
            (level.exp)(&vec![f32::NEG_INFINITY; level.lanes], &mut got);
            assert!(got.iter().all(|&g| g == 0.0), "{} e^-inf: {got:?}", level.name);
        }
    }

    #[test]
    fn softmax_numerators_match_f64_around_every_lane_width() {
        for level in levels::available() {
            for len in [1, 2, 3, 4, 5, 7, 8, 9, 15, 16, 17, 31, 33, 100] {
                let row: Vec<f32> = (0..len).map(|i| ((i * 37 % 11) as f32 - 5.0) * 1.7).collect();
                let mut got = row.clone();
                let sum = (level.softmax)(&mut got);
                let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let want: Vec<f64> = row.iter().map(|&x| ((x - max) as f64).exp()).collect();
                for (g, w) in got.iter().zip(&want) {
                    assert!((*g as f64 - w).abs() <= 3e-7 * w, "{} len {len}: {g} vs {w}", level.name);
                }
                let want_sum: f64 = want.iter().sum();
                assert!(
                    (sum as f64 / want_sum - 1.0).abs() < 1e-6,
                    "{} len {len}: sum {sum} vs {want_sum}",
                    level.name
                );
            }
        }
    }
}
