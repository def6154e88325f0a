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
//! scaling by `2^n`, with its underflow), optionally its transpose of the keys
//! ([`Kernel::transpose`]; AVX-512 gathers), and its entry point [`Kernel::run`], which
//! compiles [`Blocking::run`] with the level's CPU features and its register blocking (the
//! [`Blocking`] type's constants), and optionally its own instruction stream for a block's
//! products ([`Kernel::own_diagonal`]; AVX2 has one in assembly, tested bit for bit against the
//! driver's loop). The levels:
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

/// Per-thread buffers: the head's operands as the products read them ([`Packed`]), the rows of
/// one query block with margins of [`Blocking::PAD`] lanes on both sides, and (for a level with
/// [`Kernel::SPLAT_QUERIES`]) the block's query values repeated over a vector each.
#[derive(Debug, Default)]
pub struct Buffers {
    packed: Packed,
    /// `[QUERIES, PAD + L + PAD]`
    rows: Vec<f32>,
    /// `[32, QUERIES, LANES]`, empty unless the level asks for it
    splats: Vec<f32>,
    /// bf16: `[QUERIES, ⌈L/2⌉]` pairs of softmax numerators (keys 2m, 2m + 1) of one block of
    /// queries, as its softmax writes them
    probs: Vec<f32>,
    /// The caller's word for the next call ([`Buffers::reuse_encodings`]).
    reuse_next: bool,
}

/// One head's operands laid out for the products. The bf16 ones hold pairs: each f32 slot is
/// the bit pattern of two bf16 values, the first in its low half, as [`PairDot`] multiplies
/// them (never read as f32).
#[derive(Debug, Default)]
pub(crate) struct Packed {
    /// `[32, PAD + L + PAD]` f32 keys, transposed
    keys_t: Vec<f32>,
    /// bf16: `[L, 16]` the channel pairs of each key, before they are transposed into `key_pairs`
    key_rows: Vec<f32>,
    /// bf16: `[16, PAD + L + PAD]`, channel pairs (2p, 2p + 1) of the transposed keys
    key_pairs: Vec<f32>,
    /// bf16: the encodings' pairs of each head of the call ([`Packed::encodings`] the current
    /// one's), kept for the next call where its caller says that the encodings are the same
    encodings: Vec<EncodingPairs>,
    /// The head of the call whose encodings the products read.
    slot: usize,
    /// Whether the current head's encodings hold what the previous call's head `slot`'s did
    /// (the caller's word, [`Buffers::reuse_encodings`]): its pairs are then kept where they
    /// came from the same addresses and length.
    reuse: bool,
    /// bf16: `[⌈L/2⌉, 32]` values of keys 2m and 2m + 1 per channel (zero past L)
    value_pairs: Vec<f32>,
}

/// One head's encodings in bf16: `[16, BEFORE + 2L−1 + AFTER]` channel pairs of `k_r` and `q_r`
/// by position, zero margins on both sides ([`Bf16::BEFORE`], [`Bf16::AFTER`]), and where they
/// were rounded from.
#[derive(Debug, Default)]
struct EncodingPairs {
    k_r: Vec<f32>,
    q_r: Vec<f32>,
    from: Option<EncodingSource>,
}

/// The addresses and length of the f32 encodings a head's pairs were rounded from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct EncodingSource {
    k_r: usize,
    q_r: usize,
    len: usize,
}

impl Buffers {
    /// The next call's encodings hold the same values at the same addresses as the previous
    /// call's (the caller's word: a layer's encodings depend only on the positions, so every
    /// sequence of a layer shares them). Returns the word for this call and forgets it for the
    /// next one.
    pub(crate) fn take_reuse(&mut self) -> bool {
        std::mem::take(&mut self.reuse_next)
    }

    /// See [`Self::take_reuse`].
    pub(crate) fn reuse_encodings(&mut self) {
        self.reuse_next = true;
    }

    /// Head `slot` of the call is next, its encodings the same as the previous call's head
    /// `slot`'s where `reuse` (the default: head 0, packed afresh).
    pub(crate) fn select_head(&mut self, slot: usize, reuse: bool) {
        self.packed.slot = slot;
        self.packed.reuse = reuse;
    }
}

impl Packed {
    /// The current head's bf16 encodings.
    fn encodings(&self) -> &EncodingPairs {
        &self.encodings[self.slot]
    }
}

/// Where the products of one head read their operands ([`Products::operands`]): `depth` rows
/// (channels, or channel pairs) of keys at `key_row` apart, with margins of [`Blocking::PAD`]
/// lanes; of each encoding at `enc_row` apart, position 0 at `enc_start` of the slice; values
/// (steps of one key, or one pair of keys) at `value_row` apart, starting at the head's first
/// channel.
pub(crate) struct Operands<'a> {
    keys: &'a [f32],
    k_r: &'a [f32],
    q_r: &'a [f32],
    enc_row: usize,
    enc_start: usize,
    values: &'a [f32],
    value_row: usize,
}

/// A row-major matrix that [`Kernel::transpose`] reads: `len` rows of `columns` values, `stride`
/// apart, in `data`.
pub(crate) struct Rows<'a> {
    pub data: &'a [f32],
    pub stride: usize,
    pub len: usize,
    pub columns: usize,
}

impl Rows<'_> {
    /// Panics unless every value of the rows lies inside `data`.
    fn check(&self) {
        assert!(
            self.stride >= self.columns
                && (self.len == 0 || self.data.len() >= (self.len - 1) * self.stride + self.columns),
            "transposed rows"
        );
    }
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

    /// `dst[c·row + j] = src[j·stride + c]` for the rows `j < len` and columns `c < columns` of
    /// `src` ([`Rows`], checked), `row ≥ len`, `dst` holding `(columns − 1)·row + len` values:
    /// the keys' channels (f32), or their channel pairs (bf16), by key.
    ///
    /// # Safety
    /// The level's CPU features.
    unsafe fn transpose(src: &Rows, dst: &mut [f32], row: usize) {
        copy_columns(src, 0, dst, row);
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

/// A level's bf16 pair dot product, for the bf16 form of the kernel ([`Bf16`]): each lane of
/// its vector holds the bit pattern of two bf16 values, the first in its low half.
pub(crate) trait PairDot: Kernel {
    /// Whether this CPU has the level and its bf16 dot product: the soundness check of
    /// [`attend_head_bf16`].
    fn pair_dot_available() -> bool;

    /// Lane-wise `acc + a₀·b₀ + a₁·b₁` of the lanes' bf16 pairs: exact products, f32 sums.
    ///
    /// # Safety
    /// The level's CPU features and its bf16 dot product.
    unsafe fn dot_pairs(acc: Self::V, a: Self::V, b: Self::V) -> Self::V;

    /// Lane-wise pairs `bf16(lo) | bf16(hi) << 16`, each rounded as the level's conversion
    /// rounds (`crate::bf16`: to nearest even, subnormal inputs to zero).
    ///
    /// # Safety
    /// The level's CPU features and its bf16 dot product.
    unsafe fn round_pairs(lo: Self::V, hi: Self::V) -> Self::V;

    /// The `2·LANES` consecutive values `a` then `b` as `LANES` pairs of neighbours
    /// (`(a₀, a₁), (a₂, a₃), …, (b₋₂, b₋₁)`), rounded as [`PairDot::round_pairs`] rounds.
    ///
    /// # Safety
    /// As [`PairDot::round_pairs`].
    unsafe fn round_consecutive(a: Self::V, b: Self::V) -> Self::V;

    /// [`Blocking::run`] in bf16 ([`Bf16`]) with the level's CPU features, its bf16 dot
    /// product's included, and blocking.
    ///
    /// # Safety
    /// As [`Kernel::run`], and the bf16 dot product.
    unsafe fn run_bf16(h: &Head, bufs: &mut Buffers, task: Task<'_>);
}

/// The arithmetic of the kernel's products, written once per precision: [`F32`] (FMAs on the
/// caller's f32 operands) or [`Bf16`] (a level's [`PairDot`] on operands rounded to bf16 pairs
/// once per head). The driver's loops and blocking are the same for both; what differs is the
/// depth of a logit's sum (32 channels, or 16 channel pairs), the value product's step (one
/// key, or a pair of keys), where the operands lie, and the step of each sum.
pub(crate) trait Products<K: Kernel> {
    /// Rows along a logit's sum: channels, or pairs of channels.
    const DEPTH: usize;
    /// Whether every encoding lane a block reads lies inside the packed encodings (zero
    /// margins), so that no block needs the masked form.
    const PADDED_ENCODINGS: bool;

    /// Lays out the head's operands in `packed`: the keys transposed into rows of `key_row`
    /// from `pad` (and in bf16 every operand rounded into pairs).
    ///
    /// # Safety
    /// The CPU features of `K` (and of its [`PairDot`] for bf16); `h` checked, `key_row` ≥
    /// `pad + L + pad`.
    unsafe fn prepare(h: &Head, packed: &mut Packed, key_row: usize, pad: usize);

    /// Where the products read the operands [`Products::prepare`] laid out.
    fn operands<'a>(h: &Head<'a>, packed: &'a Packed) -> Operands<'a>;

    /// The values of queries `i0..` (those below L; zero for the rest) by depth:
    /// `queries[d][r]` for depth row d < DEPTH (in bf16 a pair of channels).
    ///
    /// # Safety
    /// As [`Products::prepare`].
    unsafe fn queries<const QUERIES: usize>(h: &Head, i0: usize) -> [[f32; QUERIES]; HEAD_DIM];

    /// One depth row's step of a logit: `acc + q·key + q·k_r + key·q_r`.
    ///
    /// # Safety
    /// As [`Products::prepare`].
    unsafe fn logit_step(acc: K::V, q: K::V, key: K::V, k_r: K::V, q_r: K::V) -> K::V;

    /// One step of the value product: `acc + p·v` (in bf16 over a pair of keys).
    ///
    /// # Safety
    /// As [`Products::prepare`].
    unsafe fn value_step(acc: K::V, p: K::V, v: K::V) -> K::V;

    /// The level's own instruction stream for a diagonal block ([`Kernel::own_diagonal`]), or
    /// `None` for the driver's loop (the default).
    ///
    /// # Safety
    /// As [`Kernel::own_diagonal`].
    #[inline(always)]
    unsafe fn own_diagonal<const QUERIES: usize, const SHIFTS: usize, const GROUPS: usize>(
        d: &Diagonal<'_, QUERIES>,
    ) -> Option<[K::V; QUERIES]> {
        let _ = d;
        None
    }

    /// The softmax of a block's first `valid` rows of logits (`row_len_valid = (row, len,
    /// valid)`: row r's `len` logits at `rows[r·row..]`): `inv[r]` = 1 / the sum of its numerators, and the numerators as the
    /// value product reads them, `(slice, row stride, steps)` from the block's first row,
    /// `QUERIES` rows of it. In f32 the numerators overwrite the logits; in bf16 they are
    /// rounded into pairs of keys in `pairs` as they are computed, in the same pass (the f32
    /// numerators are never stored).
    ///
    /// # Safety
    /// As [`Products::prepare`]; `rows` holds `(QUERIES − 1)·row + len` values, `valid ≤ QUERIES`.
    unsafe fn softmax<'a, const QUERIES: usize>(
        rows: &'a mut [f32],
        row_len_valid: (usize, usize, usize),
        inv: &mut [f32; QUERIES],
        pairs: &'a mut Vec<f32>,
    ) -> (&'a [f32], usize, usize);
}

/// The f32 products: FMAs on the caller's operands (the keys transposed), the positional terms
/// as `q·(key + k_r) + key·q_r`.
pub(crate) struct F32;

impl<K: Kernel> Products<K> for F32 {
    const DEPTH: usize = HEAD_DIM;
    const PADDED_ENCODINGS: bool = false;

    #[inline(always)]
    unsafe fn prepare(h: &Head, packed: &mut Packed, key_row: usize, pad: usize) {
        packed.keys_t.resize(HEAD_DIM * key_row, 0.0);
        let keys = Rows { data: h.p.k, stride: h.p.stride, len: h.len, columns: HEAD_DIM };
        // SAFETY: the level's features (this function's contract); from the first margin on,
        // `keys_t` holds 31·row + L values.
        unsafe { transpose_checked::<K>(&keys, &mut packed.keys_t[pad..], key_row) };
    }

    fn operands<'a>(h: &Head<'a>, packed: &'a Packed) -> Operands<'a> {
        let np = 2 * h.len - 1;
        Operands {
            keys: &packed.keys_t,
            k_r: h.p.k_r,
            q_r: h.p.q_r,
            enc_row: np,
            enc_start: 0,
            values: h.p.v,
            value_row: h.p.stride,
        }
    }

    #[inline(always)]
    unsafe fn queries<const QUERIES: usize>(h: &Head, i0: usize) -> [[f32; QUERIES]; HEAD_DIM] {
        let mut queries = [[0f32; QUERIES]; HEAD_DIM];
        for r in 0..QUERIES.min(h.len - i0) {
            for (ch, q) in queries.iter_mut().enumerate() {
                q[r] = h.p.q[(i0 + r) * h.p.stride + ch];
            }
        }
        queries
    }

    #[inline(always)]
    unsafe fn logit_step(acc: K::V, q: K::V, key: K::V, k_r: K::V, q_r: K::V) -> K::V {
        // SAFETY: the level's features (this function's contract).
        unsafe { K::V::mul_add(key, q_r, K::V::mul_add(q, key.add(k_r), acc)) }
    }

    #[inline(always)]
    unsafe fn value_step(acc: K::V, p: K::V, v: K::V) -> K::V {
        // SAFETY: the level's features (this function's contract).
        unsafe { K::V::mul_add(p, v, acc) }
    }

    #[inline(always)]
    unsafe fn own_diagonal<const QUERIES: usize, const SHIFTS: usize, const GROUPS: usize>(
        d: &Diagonal<'_, QUERIES>,
    ) -> Option<[K::V; QUERIES]> {
        // SAFETY: this function's contract is the level's.
        unsafe { K::own_diagonal::<QUERIES, SHIFTS, GROUPS>(d) }
    }

    #[inline(always)]
    unsafe fn softmax<'a, const QUERIES: usize>(
        rows: &'a mut [f32],
        (row, len, valid): (usize, usize, usize),
        inv: &mut [f32; QUERIES],
        _pairs: &'a mut Vec<f32>,
    ) -> (&'a [f32], usize, usize) {
        for (r, inv) in inv.iter_mut().enumerate().take(valid) {
            // SAFETY: the level's features (this function's contract).
            *inv = 1.0 / unsafe { softmax_numerators::<K>(&mut rows[r * row..][..len]) };
        }
        (&rows[..(QUERIES - 1) * row + len], row, len)
    }
}

/// The bf16 products: q, k, v and the encodings rounded to bf16 (to nearest even) once per
/// head, the softmax numerators as the softmax computes them, and every product a [`PairDot`] of two
/// exact products summed in f32. A logit sums 16 channel pairs, `q·key + q·k_r + key·q_r` each
/// (three dot products: `key + k_r` would be a second rounding); the value product sums pairs
/// of keys. Everything else (the softmax, its denominators) stays f32.
pub(crate) struct Bf16;

impl Bf16 {
    /// Zero positions before each row of the packed encodings, and [`Bf16::encoding_row`]
    /// leaves `LANES` after it: a block's lanes reach from position `1 − QUERIES` (its last
    /// group, its first keys) to `2L − 3 + LANES` (its first group, its last keys), and every
    /// level's `QUERIES` is at most this (`Blocking::SHAPE_OK`).
    pub(crate) const BEFORE: usize = 32;

    /// The length of a row of the packed encodings: the margins and 2L − 1 positions.
    fn encoding_row(len: usize, lanes: usize) -> usize {
        Self::BEFORE + 2 * len - 1 + lanes
    }

    /// `dst[i] = pair(lo[i], hi[i])` for `i < dst.len()` (`lo`, `hi` at least as long).
    ///
    /// # Safety
    /// The features of `K` and its [`PairDot`].
    #[inline(always)]
    unsafe fn pack_pairs<K: PairDot>(lo: &[f32], hi: &[f32], dst: &mut [f32]) {
        let (n, lanes) = (dst.len(), K::V::LANES);
        assert!(lo.len() >= n && hi.len() >= n, "bf16 pair rows");
        let full = n / lanes * lanes;
        // SAFETY: the features (this function's contract); the unmasked lanes lie below
        // `full` ≤ n, inside the three slices, and the mask keeps the tail's below n.
        unsafe {
            for i in (0..full).step_by(lanes) {
                let pairs = K::round_pairs(K::V::load(lo.as_ptr().add(i)), K::V::load(hi.as_ptr().add(i)));
                pairs.store(dst.as_mut_ptr().add(i));
            }
            if full < n {
                let m = K::V::range_mask(full as isize, n as isize);
                let (lo, hi) =
                    (K::V::load_masked(m, lo.as_ptr().add(full)), K::V::load_masked(m, hi.as_ptr().add(full)));
                K::round_pairs(lo, hi).store_masked(m, dst.as_mut_ptr().add(full));
            }
        }
    }

    /// `dst[m] = pair(src[2m], src[2m + 1])` for `m < dst.len()`, the values past `src` zero.
    ///
    /// # Safety
    /// As [`Self::pack_pairs`].
    #[inline(always)]
    unsafe fn pack_consecutive<K: PairDot>(src: &[f32], dst: &mut [f32]) {
        let (n, lanes) = (src.len(), K::V::LANES);
        assert!(dst.len() <= n.div_ceil(2), "bf16 consecutive pairs");
        // Whole vectors of pairs while both of their source vectors lie inside `src`.
        let full = (n / (2 * lanes) * lanes).min(dst.len() / lanes * lanes);
        // SAFETY: the features (this function's contract); the unmasked loads read below
        // 2·full ≤ n and store below full ≤ dst.len(); the masks keep the tail's loads below n
        // and its stores below dst.len().
        unsafe {
            for m in (0..full).step_by(lanes) {
                let (a, b) = (K::V::load(src.as_ptr().add(2 * m)), K::V::load(src.as_ptr().add(2 * m + lanes)));
                K::round_consecutive(a, b).store(dst.as_mut_ptr().add(m));
            }
            for m in (full..dst.len()).step_by(lanes) {
                let (j, k) = (2 * m, 2 * m + lanes);
                let a = K::V::load_masked(K::V::range_mask(j as isize, n as isize), src.as_ptr().wrapping_add(j));
                let b = K::V::load_masked(K::V::range_mask(k as isize, n as isize), src.as_ptr().wrapping_add(k));
                let stored = K::V::range_mask(m as isize, dst.len() as isize);
                K::round_consecutive(a, b).store_masked(stored, dst.as_mut_ptr().wrapping_add(m));
            }
        }
    }
}

impl Bf16 {
    /// The values' pairs of keys: `[⌈L/2⌉, 32]`, zero past L.
    ///
    /// # Safety
    /// As [`Self::pack_pairs`]; `h` checked.
    #[inline(always)]
    unsafe fn pack_values<K: PairDot>(h: &Head, packed: &mut Packed) {
        let steps = h.len.div_ceil(2);
        packed.value_pairs.resize(steps * HEAD_DIM, 0.0);
        let zeros = [0f32; HEAD_DIM];
        for (m, dst) in packed.value_pairs.chunks_mut(HEAD_DIM).enumerate() {
            let lo = &h.p.v[2 * m * h.p.stride..][..HEAD_DIM];
            let hi = if 2 * m + 1 < h.len { &h.p.v[(2 * m + 1) * h.p.stride..][..HEAD_DIM] } else { &zeros };
            // SAFETY: the features (this function's contract).
            unsafe { Self::pack_pairs::<K>(lo, hi, dst) };
        }
    }
}

impl<K: PairDot> Products<K> for Bf16 {
    const DEPTH: usize = HEAD_DIM / 2;
    const PADDED_ENCODINGS: bool = true;

    #[inline(always)]
    unsafe fn prepare(h: &Head, packed: &mut Packed, key_row: usize, pad: usize) {
        let pairs = HEAD_DIM / 2;
        // Each key's channels rounded into their pairs (one conversion per key), then those rows
        // transposed: half the values of transposing the f32 keys, and no second pass over them.
        packed.key_rows.resize(h.len * pairs, 0.0);
        for (key, dst) in h.p.k.chunks(h.p.stride).zip(packed.key_rows.chunks_mut(pairs)) {
            // SAFETY: the features (this function's contract); each of the L keys (checked `h`)
            // has 32 channels.
            unsafe { Self::pack_consecutive::<K>(&key[..HEAD_DIM], dst) };
        }
        packed.key_pairs.resize(pairs * key_row, 0.0);
        let key_rows = Rows { data: &packed.key_rows, stride: pairs, len: h.len, columns: pairs };
        // SAFETY: the features (this function's contract); from the first margin on,
        // `key_pairs` holds 15·row + L values.
        unsafe { transpose_checked::<K>(&key_rows, &mut packed.key_pairs[pad..], key_row) };
        let from = EncodingSource { k_r: h.p.k_r.as_ptr() as usize, q_r: h.p.q_r.as_ptr() as usize, len: h.len };
        if packed.encodings.len() <= packed.slot {
            packed.encodings.resize_with(packed.slot + 1, Default::default);
        }
        let reuse = packed.reuse;
        let encodings = &mut packed.encodings[packed.slot];
        if reuse && encodings.from == Some(from) {
            // SAFETY: the features (this function's contract).
            return unsafe { Self::pack_values::<K>(h, packed) };
        }
        encodings.from = Some(from);
        let (np, before, enc_row) = (2 * h.len - 1, Self::BEFORE, Self::encoding_row(h.len, K::V::LANES));
        for (dst, src) in [(&mut encodings.k_r, h.p.k_r), (&mut encodings.q_r, h.p.q_r)] {
            dst.resize(pairs * enc_row, 0.0);
            for (p, dst) in dst[..pairs * enc_row].chunks_mut(enc_row).enumerate() {
                let (lo, hi) = (&src[2 * p * np..][..np], &src[(2 * p + 1) * np..][..np]);
                let (margin, row) = dst.split_at_mut(before);
                let (row, after) = row.split_at_mut(np);
                margin.fill(0.0);
                after.fill(0.0);
                // SAFETY: the features (this function's contract).
                unsafe { Self::pack_pairs::<K>(lo, hi, row) };
            }
        }
        // SAFETY: the features (this function's contract).
        unsafe { Self::pack_values::<K>(h, packed) }
    }

    fn operands<'a>(h: &Head<'a>, packed: &'a Packed) -> Operands<'a> {
        Operands {
            keys: &packed.key_pairs,
            k_r: &packed.encodings().k_r,
            q_r: &packed.encodings().q_r,
            enc_row: Self::encoding_row(h.len, K::V::LANES),
            enc_start: Self::BEFORE,
            values: &packed.value_pairs,
            value_row: HEAD_DIM,
        }
    }

    #[inline(always)]
    unsafe fn queries<const QUERIES: usize>(h: &Head, i0: usize) -> [[f32; QUERIES]; HEAD_DIM] {
        let mut queries = [[0f32; QUERIES]; HEAD_DIM];
        let mut pairs = [0f32; HEAD_DIM / 2];
        for r in 0..QUERIES.min(h.len - i0) {
            // SAFETY: the features (this function's contract); query i0 + r < L has 32 channels.
            unsafe { Self::pack_consecutive::<K>(&h.p.q[(i0 + r) * h.p.stride..][..HEAD_DIM], &mut pairs) };
            for (q, &pair) in queries.iter_mut().zip(&pairs) {
                q[r] = pair;
            }
        }
        queries
    }

    #[inline(always)]
    unsafe fn logit_step(acc: K::V, q: K::V, key: K::V, k_r: K::V, q_r: K::V) -> K::V {
        // SAFETY: the features (this function's contract).
        unsafe { K::dot_pairs(K::dot_pairs(K::dot_pairs(acc, q, key), q, k_r), key, q_r) }
    }

    #[inline(always)]
    unsafe fn value_step(acc: K::V, p: K::V, v: K::V) -> K::V {
        // SAFETY: the features (this function's contract).
        unsafe { K::dot_pairs(acc, p, v) }
    }

    #[inline(always)]
    unsafe fn softmax<'a, const QUERIES: usize>(
        rows: &'a mut [f32],
        (row, len, valid): (usize, usize, usize),
        inv: &mut [f32; QUERIES],
        pairs: &'a mut Vec<f32>,
    ) -> (&'a [f32], usize, usize) {
        let steps = len.div_ceil(2);
        pairs.resize(QUERIES * steps, 0.0);
        for (r, (inv, dst)) in inv.iter_mut().zip(pairs.chunks_mut(steps)).enumerate().take(valid) {
            // SAFETY: the features (this function's contract); row r < valid holds len logits.
            *inv = 1.0 / unsafe { softmax_pairs::<K>(&mut rows[r * row..][..len], dst) };
        }
        (&pairs[..], steps, steps)
    }
}

/// What one diagonal block's products read ([`Blocking::diagonal_block`], and a level's
/// [`Kernel::own_diagonal`]), for a blocking of `QUERIES = GROUPS · SHIFTS`: depth row ch's key
/// window of shift s at `keys + ch·key_row + s` (s < SHIFTS); group g's encodings at
/// `k_r`/`q_r` `+ ch·enc_row + t0 − g·SHIFTS`
/// (`k_r`, `q_r` at the head's first depth row and position 0; `t0` may be negative, in the
/// masked form or inside the packed margins only); query row r's value of depth row ch at
/// `queries[ch][r]`, and, for a level with [`Kernel::SPLAT_QUERIES`], repeated over the `LANES`
/// values from `splats[(ch·QUERIES + r)·LANES]`. A depth row is a channel (f32) or a pair of
/// channels (bf16).
pub(crate) struct Diagonal<'a, const QUERIES: usize> {
    pub keys: *const f32,
    pub key_row: usize,
    pub k_r: *const f32,
    pub q_r: *const f32,
    /// Positions per channel, 2L − 1: the masked form's bound.
    pub positions: usize,
    /// Between the depth rows of an encoding: `positions` (f32), or a packed row (bf16).
    pub enc_row: usize,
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

/// [`attend_head`] in bf16 ([`Bf16`]) at level `K`.
pub(crate) fn attend_head_bf16<K: PairDot>(h: &Head, bufs: &mut Buffers, out: &mut [f32], out_stride: usize) {
    assert!(K::pair_dot_available(), "bf16 attention kernel on a CPU without its dot product");
    h.check();
    assert!(out_stride >= HEAD_DIM && out.len() >= (h.len - 1) * out_stride + HEAD_DIM, "attention output rows");
    // SAFETY: the level's features and its dot product were checked above, `h` and `out`
    // against each other.
    unsafe { K::run_bf16(h, bufs, Task::Attend { out, out_stride }) }
}

/// [`add_head_logits`] in bf16: the logits the bf16 [`attend_head_bf16`] takes the softmax of
/// (the tests check them against their twin's f64 sums).
#[cfg(test)]
pub(crate) fn add_head_logits_bf16<K: PairDot>(h: &Head, bufs: &mut Buffers, summed: &mut [f32]) {
    assert!(K::pair_dot_available(), "bf16 attention kernel on a CPU without its dot product");
    h.check();
    assert!(summed.len() >= h.len * h.len, "summed logits size");
    // SAFETY: as in `attend_head_bf16`.
    unsafe { K::run_bf16(h, bufs, Task::AddLogits { summed }) }
}

/// [`Kernel::transpose`] after checking `src` and `dst` against each other.
///
/// # Safety
/// The level's CPU features.
#[inline(always)]
unsafe fn transpose_checked<K: Kernel>(src: &Rows, dst: &mut [f32], row: usize) {
    src.check();
    assert!(
        src.len == 0 || row >= src.len && dst.len() >= (src.columns - 1) * row + src.len,
        "transposed rows' destination"
    );
    // SAFETY: the features (this function's contract); `src` and `dst` checked.
    unsafe { K::transpose(src, dst, row) }
}

/// `dst[c·row + j] = src[j·stride + c]` for the rows `j ≥ from` ([`Kernel::transpose`]'s
/// bounds; out-of-bounds indices panic).
#[inline(always)]
pub(crate) fn copy_columns(src: &Rows, from: usize, dst: &mut [f32], row: usize) {
    for (j, values) in src.data.chunks(src.stride).take(src.len).enumerate().skip(from) {
        for (c, &x) in values[..src.columns].iter().enumerate() {
            dst[c * row + j] = x;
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
    // the tail's touch only lanes below n.
    unsafe {
        let max = row_max::<K>(row);
        let ptr = row.as_mut_ptr();
        let mut sum = K::V::zero();
        for j0 in (0..full).step_by(lanes) {
            let e = exp::<K>(K::V::load(ptr.add(j0)).sub(max));
            e.store(ptr.add(j0));
            sum = sum.add(e);
        }
        if full < n {
            sum = sum.add(tail_numerators::<K>(ptr.add(full), n - full, max));
        }
        sum.reduce_add()
    }
}

/// The maximum of a row, as a vector of copies (exact in any order, so every softmax below
/// shares it).
///
/// # Safety
/// The level's CPU features.
#[inline(always)]
unsafe fn row_max<K: Kernel>(row: &[f32]) -> K::V {
    let (n, lanes) = (row.len(), K::V::LANES);
    let full = n / lanes * lanes;
    // SAFETY: the level's features; every load is inside `j0 + LANES ≤ full ≤ n`.
    unsafe {
        let mut max = K::V::splat(f32::NEG_INFINITY);
        for j0 in (0..full).step_by(lanes) {
            max = max.max(K::V::load(row.as_ptr().add(j0)));
        }
        // The tail may join as scalars.
        K::V::splat(row[full..].iter().copied().fold(max.reduce_max(), f32::max))
    }
}

/// [`row_max`] with a partial last vector taken as one more whole vector that ends with the row
/// (overlapping the one before: the maximum does not mind) rather than value by value: the
/// same maximum for rows of at least `LANES` values that are not NaN.
///
/// # Safety
/// The level's CPU features.
#[inline(always)]
unsafe fn row_max_overlapping<K: Kernel>(row: &[f32]) -> K::V {
    let (n, lanes) = (row.len(), K::V::LANES);
    if n < lanes || n.is_multiple_of(lanes) {
        // SAFETY: the level's features (this function's contract).
        return unsafe { row_max::<K>(row) };
    }
    // SAFETY: the level's features; every load is inside `j0 + LANES ≤ n`.
    unsafe {
        let mut max = K::V::load(row.as_ptr().add(n - lanes));
        for j0 in (0..n - lanes).step_by(lanes) {
            max = max.max(K::V::load(row.as_ptr().add(j0)));
        }
        K::V::splat(max.reduce_max())
    }
}

/// The numerators `e^(x − max)` of the `lanes` values from `p` (the first `count` of them, the
/// rest zero), with `p` valid for those `count` and writable there: a masked tail is stored and
/// read back, so that its other lanes are zeros as the full vectors' sums and pairs expect.
///
/// # Safety
/// The level's CPU features; `p` valid for `count ≤ LANES` values.
#[inline(always)]
unsafe fn tail_numerators<K: Kernel>(p: *mut f32, count: usize, max: K::V) -> K::V {
    // SAFETY: the level's features; the mask keeps every access below `count`.
    unsafe {
        let m = K::V::range_mask(0, count as isize);
        let e = exp::<K>(K::V::load_masked(m, p).sub(max));
        e.store_masked(m, p);
        K::V::load_masked(m, p)
    }
}

/// [`softmax_numerators`] of one row, rounded into pairs of neighbours
/// (`pairs[m] = pair(e_2m, e_2m+1)`, the value past an odd row's end zero) as they are
/// computed, for the bf16 value product: the same numerators, sum and rounding as
/// [`softmax_numerators`] then [`PairDot::round_consecutive`] of its output (the same bits for
/// logits that are not NaN), in one pass. The row is overwritten where its last vector is partial (the numerators of that
/// tail); the rest keeps its logits. Returns the sum.
///
/// # Safety
/// The level's CPU features and its bf16 dot product; `pairs` holds `⌈len / 2⌉` values.
#[inline(always)]
pub(crate) unsafe fn softmax_pairs<K: PairDot>(row: &mut [f32], pairs: &mut [f32]) -> f32 {
    let (n, lanes) = (row.len(), K::V::LANES);
    assert_eq!(pairs.len(), n.div_ceil(2), "bf16 softmax pairs");
    // SAFETY: the level's features; the unmasked loads read below `j0 + 2·LANES ≤ n` and store
    // pairs below `j0/2 + LANES ≤ n/2`; the tail's accesses are masked to `n` and `⌈n/2⌉`.
    unsafe {
        let max = row_max_overlapping::<K>(row);
        let (src, dst) = (row.as_mut_ptr(), pairs.as_mut_ptr());
        let mut sum = K::V::zero();
        let mut j0 = 0;
        // The sum adds the vectors in the row's order, as `softmax_numerators` does.
        while j0 + 2 * lanes <= n {
            let a = exp::<K>(K::V::load(src.add(j0)).sub(max));
            let b = exp::<K>(K::V::load(src.add(j0 + lanes)).sub(max));
            sum = sum.add(a).add(b);
            K::round_consecutive(a, b).store(dst.add(j0 / 2));
            j0 += 2 * lanes;
        }
        if j0 < n {
            let rest = n - j0;
            let a = if rest >= lanes {
                exp::<K>(K::V::load(src.add(j0)).sub(max))
            } else {
                tail_numerators::<K>(src.add(j0), rest, max)
            };
            sum = sum.add(a);
            let b = if rest > lanes {
                let b = tail_numerators::<K>(src.add(j0 + lanes), rest - lanes, max);
                sum = sum.add(b);
                b
            } else {
                K::V::zero()
            };
            let stored = K::V::range_mask(0, rest.div_ceil(2) as isize);
            K::round_consecutive(a, b).store_masked(stored, dst.add(j0 / 2));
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
            && HEAD_DIM.is_multiple_of(VALUE_VECS * K::V::LANES)
            && QUERIES <= Bf16::BEFORE,
        "attention blocking: QUERIES = GROUPS·SHIFTS ≤ Bf16::BEFORE, VALUE_ROWS divides QUERIES, VALUE_VECS·LANES divides 32"
    );

    /// The task for one head with the products `P`: the operands laid out, then per block of
    /// queries its logits and either the softmax and value product or the sum into the summed
    /// logits.
    ///
    /// # Safety
    /// As [`Kernel::run`]; `K`'s CPU features (and those `P` needs) are enabled in the caller.
    #[inline(always)]
    pub(crate) unsafe fn run<P: Products<K>>(h: &Head, bufs: &mut Buffers, task: Task<'_>) {
        let () = Self::SHAPE_OK;
        let row = Self::row(h.len);
        bufs.rows.resize(QUERIES * row, 0.0);
        // SAFETY: the features, `h` checked (this function's contract); rows of PAD + L + PAD.
        unsafe { P::prepare(h, &mut bufs.packed, row, Self::PAD) };
        match task {
            // SAFETY: `out` checked for `h` (this function's contract).
            Task::Attend { out, out_stride } => unsafe { Self::attend::<P>(h, bufs, out, out_stride) },
            // SAFETY: as above.
            Task::AddLogits { summed } => unsafe { Self::add_logits::<P>(h, bufs, summed) },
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
    /// As [`Self::run`], with the operands laid out and `rows` `[QUERIES, PAD + L + PAD]`.
    #[inline(always)]
    unsafe fn attend<P: Products<K>>(h: &Head, bufs: &mut Buffers, out: &mut [f32], out_stride: usize) {
        let (l, row) = (h.len, Self::row(h.len));
        let ops = P::operands(h, &bufs.packed);
        for i0 in (0..l).step_by(QUERIES) {
            let valid = QUERIES.min(l - i0);
            // SAFETY: see `logits_block`.
            unsafe { Self::logits_block::<P>(h, &ops, &mut bufs.splats, i0, &mut bufs.rows) };
            let mut inv = [0f32; QUERIES];
            let rows = &mut bufs.rows[Self::PAD..][..(QUERIES - 1) * row + l];
            // SAFETY: the features (this function's contract); `rows` as asked.
            let (probs, prob_row, steps) = unsafe { P::softmax(rows, (row, l, valid), &mut inv, &mut bufs.probs) };
            for r0 in (0..valid).step_by(VALUE_ROWS) {
                let probs = (&probs[r0 * prob_row..], prob_row, steps);
                let inv: &[f32; VALUE_ROWS] = inv[r0..r0 + VALUE_ROWS].try_into().expect("value block rows");
                for c0 in (0..HEAD_DIM).step_by(VALUE_VECS * Self::LANES) {
                    let block = ValueBlock { i0: i0 + r0, valid: VALUE_ROWS.min(valid - r0), c0 };
                    // SAFETY: see `value_block`.
                    unsafe { Self::value_block::<P>(&ops, probs, inv, block, out, out_stride) };
                }
            }
        }
    }

    /// # Safety
    /// As [`Self::attend`], with `summed` `[L, L]`.
    #[inline(always)]
    unsafe fn add_logits<P: Products<K>>(h: &Head, bufs: &mut Buffers, summed: &mut [f32]) {
        let l = h.len;
        let ops = P::operands(h, &bufs.packed);
        for i0 in (0..l).step_by(QUERIES) {
            // SAFETY: see `logits_block`.
            unsafe { Self::logits_block::<P>(h, &ops, &mut bufs.splats, i0, &mut bufs.rows) };
            for r in 0..QUERIES.min(l - i0) {
                let dst = &mut summed[(i0 + r) * l..(i0 + r + 1) * l];
                dst.iter_mut().zip(Self::logits_row(&mut bufs.rows, l, r)).for_each(|(o, x)| *o += *x);
            }
        }
    }

    /// Logits of queries `i0..i0+QUERIES` against every key, into `rows`
    /// (`[QUERIES, PAD + L + PAD]`, from lane PAD), by diagonals: row r = g·SHIFTS + s takes the keys `j0+s ..
    /// j0+s+LANES`, so that the rows of group g all read the encodings `t =
    /// L−1−i0−g·SHIFTS+j0+lane` (one load of k_r and one of q_r per depth row and group) and the
    /// groups share each key window. Keys and logits are never masked (the margins take the
    /// lanes outside the sequence); the caller's f32 encodings are, in the blocks whose
    /// positions leave `0..2L−1` (the packed bf16 ones have zero margins instead). Rows past the
    /// sequence (zero queries) are written too; the callers ignore them.
    ///
    /// # Safety
    /// The features of `K` and `P`; `h` checked, `ops` laid out for it by `P`.
    #[inline(always)]
    unsafe fn logits_block<P: Products<K>>(
        h: &Head,
        ops: &Operands,
        splats: &mut Vec<f32>,
        i0: usize,
        rows: &mut [f32],
    ) {
        let row = Self::row(h.len);
        assert!(ops.keys.len() >= P::DEPTH * row && rows.len() >= QUERIES * row, "logits block buffers");
        let (l, np) = (h.len as isize, 2 * h.len as isize - 1);
        if P::PADDED_ENCODINGS {
            let end = ops.enc_start + h.len * 2 - 1 + Self::LANES;
            assert!(
                ops.enc_start >= QUERIES && ops.k_r.len().min(ops.q_r.len()) >= (P::DEPTH - 1) * ops.enc_row + end,
                "packed encoding margins"
            );
        }
        // SAFETY: the features, `h` checked (this function's contract).
        let queries = unsafe { P::queries::<QUERIES>(h, i0) };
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
            if P::PADDED_ENCODINGS || first >= 0 && last < np {
                // SAFETY: every position the block reads lies inside 0..2L−1 or the packed
                // margins (from 1 − QUERIES to 2L − 3 + LANES, asserted above), and `h`, `ops`
                // and `rows` are as `diagonal_block` needs (this function's contract).
                unsafe { Self::diagonal_block::<P, false>(h, ops, (&queries, splats), block, rows) };
            } else {
                // SAFETY: the masked form needs only this function's contract.
                unsafe { Self::diagonal_block::<P, true>(h, ops, (&queries, splats), block, rows) };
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
    /// 0..2L−1 of the caller's encodings; otherwise the level's own form of the products runs
    /// where it has one.
    ///
    /// # Safety
    /// As [`Self::logits_block`], with the keys `[DEPTH, PAD + L + PAD]` and `rows`
    /// `[QUERIES, PAD + L + PAD]` (checked there) and `1 − SHIFTS ≤ j0 < L`, so that every key
    /// and logit lane lies in its row or its margins. Every encoding load of a position outside
    /// the encodings (0..2L−1, or the packed margins) is masked off; unmasked only when there
    /// is none.
    #[inline(always)]
    unsafe fn diagonal_block<P: Products<K>, const MASKED_POSITIONS: bool>(
        h: &Head,
        ops: &Operands,
        (queries, splats): (&[[f32; QUERIES]; HEAD_DIM], &[f32]),
        DiagonalBlock { i0, j0 }: DiagonalBlock,
        rows: &mut [f32],
    ) {
        let (l, row, pad) = (h.len as isize, Self::row(h.len), Self::PAD as isize);
        let d = Diagonal {
            keys: ops.keys.as_ptr().wrapping_offset(pad + j0),
            key_row: row,
            k_r: ops.k_r.as_ptr().wrapping_add(ops.enc_start),
            q_r: ops.q_r.as_ptr().wrapping_add(ops.enc_start),
            positions: 2 * h.len - 1,
            enc_row: ops.enc_row,
            t0: l - 1 - i0 as isize + j0,
            queries,
            splats,
        };
        // SAFETY: the form's loads lie inside their buffers (this function's contract); the
        // features.
        let acc = unsafe {
            match if MASKED_POSITIONS { None } else { P::own_diagonal::<QUERIES, SHIFTS, GROUPS>(&d) } {
                Some(acc) => acc,
                None => Self::diagonal_products::<P, MASKED_POSITIONS>(&d),
            }
        };
        for (r, acc) in acc.iter().enumerate() {
            let dst = rows.as_mut_ptr().wrapping_offset(r as isize * row as isize + pad + j0 + (r % SHIFTS) as isize);
            // SAFETY: lanes j0 + (r mod SHIFTS) .. + LANES of row r < QUERIES of `rows` lie in
            // the row or its margins (as the keys).
            unsafe { acc.store(dst) };
        }
    }

    /// The products of [`Self::diagonal_block`] by the driver's loop: per depth row, the
    /// groups' encodings (masked to 0..2L−1 in the `MASKED_POSITIONS` form), then per shift
    /// one key window shared by the groups, each row's [`Products::logit_step`].
    ///
    /// # Safety
    /// As [`Self::diagonal_block`], whose block `d` describes.
    #[inline(always)]
    // The shift s and the row r also place the loads and the accumulators: indices read clearer.
    #[allow(clippy::needless_range_loop)]
    pub(crate) unsafe fn diagonal_products<P: Products<K>, const MASKED_POSITIONS: bool>(
        d: &Diagonal<'_, QUERIES>,
    ) -> [K::V; QUERIES] {
        let (np, enc_row) = (d.positions as isize, d.enc_row as isize);
        // Group g's queries are SHIFTS·g further on, so its positions start SHIFTS·g lower.
        let t0: [isize; GROUPS] = std::array::from_fn(|g| d.t0 - (g * SHIFTS) as isize);
        // SAFETY: the level's features (this function's contract).
        let (pos_masks, mut acc) = unsafe {
            let pos: [_; GROUPS] = std::array::from_fn(|g| K::V::range_mask(t0[g], np));
            (pos, [K::V::zero(); QUERIES])
        };
        for (ch, q) in d.queries.iter().take(P::DEPTH).enumerate() {
            // SAFETY: every encoding lane outside the positions 0..2L−1 is masked off in the
            // masked form, and the unmasked form runs only where none is or where the packed
            // margins hold them; key lanes j0+s .. j0+s+LANES lie in the keys' row ch or its
            // margins (this function's contract).
            unsafe {
                // Pointers may start before their row (masked lanes only): wrapping arithmetic.
                // (A loop rather than `array::from_fn`: NEON's masked loads are long enough
                // that LLVM would call the closure.)
                let mut pos = [(K::V::zero(), K::V::zero()); GROUPS];
                for (g, pos) in pos.iter_mut().enumerate() {
                    let k_r = d.k_r.wrapping_offset(ch as isize * enc_row + t0[g]);
                    let q_r = d.q_r.wrapping_offset(ch as isize * enc_row + t0[g]);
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
                        acc[r] = P::logit_step(acc[r], K::V::splat(q[r]), key, kr, qr);
                    }
                }
            }
        }
        acc
    }

    /// `out[i, c0..] = inv[r] · Σ_j probs[r·prob_row + j] · values[j, c0..]` over the value
    /// product's steps j (keys, or pairs of keys) for the `valid` queries i = i0 + r,
    /// `VALUE_VECS` vectors of channels from c0; `probs` as [`Products::softmax`] gives
    /// them.
    ///
    /// # Safety
    /// The features of `K` and `P`; `ops` laid out by `P` for a checked head, `c0 +
    /// VALUE_VECS·LANES ≤ 32`, `out` checked for L rows at `out_stride`.
    #[inline(always)]
    // Row r also offsets the probabilities it reads.
    #[allow(clippy::needless_range_loop)]
    unsafe fn value_block<P: Products<K>>(
        ops: &Operands,
        (probs, prob_row, steps): (&[f32], usize, usize),
        inv: &[f32; VALUE_ROWS],
        ValueBlock { i0, valid, c0 }: ValueBlock,
        out: &mut [f32],
        out_stride: usize,
    ) {
        let lanes = Self::LANES;
        assert!(probs.len() >= (VALUE_ROWS - 1) * prob_row + steps, "value block rows");
        assert!(ops.values.len() >= (steps - 1) * ops.value_row + HEAD_DIM, "value block values");
        // SAFETY: the level's features (this function's contract).
        let mut acc = [[unsafe { K::V::zero() }; VALUE_VECS]; VALUE_ROWS];
        for j in 0..steps {
            // SAFETY: value step j < steps, channels c0..c0+VALUE_VECS·LANES ≤ 32 (asserted);
            // probs[r·prob_row + j] with r < VALUE_ROWS is inside `probs` (asserted above).
            unsafe {
                let v = ops.values.as_ptr().add(j * ops.value_row + c0);
                let vs: [K::V; VALUE_VECS] = std::array::from_fn(|k| K::V::load(v.add(k * lanes)));
                for r in 0..VALUE_ROWS {
                    let p = K::V::splat(*probs.get_unchecked(r * prob_row + j));
                    for k in 0..VALUE_VECS {
                        acc[r][k] = P::value_step(acc[r][k], p, vs[k]);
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
        /// [`Kernel::transpose`], checked: `(src, dst, row)`
        pub transpose: fn(&Rows, &mut [f32], usize),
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
        fn transpose<K: Kernel>(src: &Rows, dst: &mut [f32], row: usize) {
            // SAFETY: the level was checked when `Level` was made.
            unsafe { transpose_checked::<K>(src, dst, row) }
        }
        K::available().then_some(Level {
            name,
            lanes: K::V::LANES,
            exp: exp_lanes::<K>,
            softmax: softmax::<K>,
            transpose: transpose::<K>,
        })
    }

    /// One level's bf16 form under test: its name, its summed logits, and its rounding into
    /// pairs of `LANES` values each.
    pub(crate) struct Bf16Level {
        pub name: &'static str,
        pub lanes: usize,
        pub add_logits: fn(&Head, &mut Buffers, &mut [f32]),
        /// `(lo, hi) → pairs` of `LANES` values
        pub round_pairs: fn(&[f32], &[f32], &mut [u32]),
        /// `(a, b) → pairs of neighbours` of `LANES` values each
        pub round_consecutive: fn(&[f32], &[f32], &mut [u32]),
        /// [`softmax_pairs`]: `(row, pairs) → sum`
        pub softmax_pairs: fn(&mut [f32], &mut [u32]) -> f32,
    }

    fn bf16_level<K: PairDot>(name: &'static str) -> Option<Bf16Level> {
        fn round<K: PairDot, const CONSECUTIVE: bool>(a: &[f32], b: &[f32], out: &mut [u32]) {
            let lanes = K::V::LANES;
            assert!(a.len() >= lanes && b.len() >= lanes && out.len() >= lanes);
            // SAFETY: the level and its dot product were checked when `Bf16Level` was made;
            // each slice holds LANES values.
            unsafe { rounded::<K, CONSECUTIVE>(a, b, out) }
        }
        K::pair_dot_available().then_some(Bf16Level {
            name,
            lanes: K::V::LANES,
            add_logits: add_head_logits_bf16::<K>,
            round_pairs: round::<K, false>,
            round_consecutive: round::<K, true>,
            softmax_pairs: |row, pairs| {
                // SAFETY: the level and its dot product were checked when `Bf16Level` was made.
                unsafe { bf16_softmax::<K>(row, pairs) }
            },
        })
    }

    /// [`softmax_pairs`] with the x86 bf16 levels' features, as [`rounded`].
    ///
    /// # Safety
    /// The level's features and its dot product.
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,avx512bw,avx512bf16"))]
    #[cfg_attr(target_arch = "aarch64", target_feature(enable = "bf16"))]
    unsafe fn bf16_softmax<K: PairDot>(row: &mut [f32], pairs: &mut [u32]) -> f32 {
        // SAFETY: this function's contract; u32 and f32 have the same size and alignment.
        unsafe { softmax_pairs::<K>(row, std::slice::from_raw_parts_mut(pairs.as_mut_ptr().cast(), pairs.len())) }
    }

    /// The level's [`PairDot::round_consecutive`] or [`PairDot::round_pairs`] of one vector
    /// each, with the x86 bf16 levels' features (AVX-512 F, BW and BF16).
    ///
    /// # Safety
    /// The level's features and its dot product; LANES values in each slice.
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f,avx512bw,avx512bf16"))]
    #[cfg_attr(target_arch = "aarch64", target_feature(enable = "bf16"))]
    unsafe fn rounded<K: PairDot, const CONSECUTIVE: bool>(a: &[f32], b: &[f32], out: &mut [u32]) {
        // SAFETY: this function's contract.
        unsafe {
            let (a, b) = (K::V::load(a.as_ptr()), K::V::load(b.as_ptr()));
            let pairs = if CONSECUTIVE { K::round_consecutive(a, b) } else { K::round_pairs(a, b) };
            pairs.store(out.as_mut_ptr().cast());
        }
    }

    /// Each level's bf16 form that this CPU runs.
    pub(crate) fn bf16() -> Vec<Bf16Level> {
        [
            #[cfg(target_arch = "x86_64")]
            bf16_level::<crate::x86_64::avx512::attention::Avx512>("avx512"),
            #[cfg(target_arch = "aarch64")]
            bf16_level::<crate::aarch64::neon::attention::Neon>("neon"),
        ]
        .into_iter()
        .flatten()
        .collect()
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
    use super::{HEAD_DIM, Head, Rows};
    use crate::attention::Projections;
    use crate::bf16;
    use crate::testing::noise;

    /// What the vector conversions give (`crate::bf16`): `bf16::to_bf16`, with subnormal
    /// inputs as zeros of their sign.
    fn converted(x: f32) -> u32 {
        bf16::to_bf16(if x.is_subnormal() { 0f32.copysign(x) } else { x }) as u32
    }

    #[test]
    fn bf16_pairs_round_as_the_vector_conversions_do() {
        for level in levels::bf16() {
            // Random values of every magnitude (subnormals included), and halfway cases of both
            // parities on either side of zero.
            let mut values: Vec<f32> = noise(4096, 7).iter().map(|&x| x * f32::powi(2.0, (x * 126.0) as i32)).collect();
            for (i, &x) in noise(1024, 8).iter().enumerate() {
                let even_or_odd = (x.to_bits() & !0x1_ffff) | ((i as u32 & 1) << 16);
                values.push(f32::from_bits(even_or_odd | 0x8000));
                values.push(f32::from_bits(even_or_odd | 0x7fff));
            }
            values.extend([0.0, -0.0, f32::MAX, f32::MIN, f32::MIN_POSITIVE, 1e-40, -1e-45]);
            let (lo, hi): (Vec<f32>, Vec<f32>) = (values.iter().rev().copied().collect(), values.clone());
            let (mut pairs, mut neighbours) = (vec![0u32; level.lanes], vec![0u32; level.lanes]);
            for (lo, hi) in lo.chunks_exact(level.lanes).zip(hi.chunks_exact(level.lanes)) {
                (level.round_pairs)(lo, hi, &mut pairs);
                (level.round_consecutive)(lo, hi, &mut neighbours);
                for ((&g, &a), &b) in pairs.iter().zip(lo).zip(hi) {
                    assert_eq!(g, converted(a) | converted(b) << 16, "{}: pair ({a:e}, {b:e})", level.name);
                }
                let both: Vec<f32> = lo.iter().chain(hi).copied().collect();
                for (m, &g) in neighbours.iter().enumerate() {
                    let (a, b) = (both[2 * m], both[2 * m + 1]);
                    assert_eq!(g, converted(a) | converted(b) << 16, "{}: neighbours ({a:e}, {b:e})", level.name);
                }
            }
        }
    }

    /// The bf16 logits of one head against their twin (the inputs rounded by `bf16::round`,
    /// f64 sums): each is a sum of 3·32 exact products in f32, within
    /// `bf16::sum_tolerance(96, Σ|products|)`.
    #[test]
    fn bf16_logits_match_their_twin_within_the_f32_sum_bound() {
        let levels = levels::bf16();
        if levels.is_empty() {
            eprintln!("skipped: this CPU has no bf16 form of the blocked attention kernel");
        }
        for (seed, (len, extra)) in
            [(1, 0), (2, 3), (3, 0), (9, 1), (16, 0), (17, 0), (33, 32), (47, 0), (311, 5)].into_iter().enumerate()
        {
            let (stride, np) = (HEAD_DIM + extra, 2 * len - 1);
            let data: Vec<Vec<f32>> = (0..5)
                .map(|i| noise(if i < 3 { len * stride } else { HEAD_DIM * np }, (seed * 10 + i) as u64))
                .collect();
            let p = Projections { q: &data[0], k: &data[1], v: &data[2], stride, q_r: &data[3], k_r: &data[4] };
            let h = Head { len, p };
            let r: Vec<Vec<f64>> = data.iter().map(|d| d.iter().map(|&x| bf16::round(x) as f64).collect()).collect();
            for level in &levels {
                let mut got = vec![0f32; len * len];
                (level.add_logits)(&h, &mut Default::default(), &mut got);
                for i in 0..len {
                    for j in 0..len {
                        let t = len - 1 - i + j;
                        let (q, k) = (&r[0][i * stride..][..HEAD_DIM], &r[1][j * stride..][..HEAD_DIM]);
                        let terms =
                            (0..HEAD_DIM).flat_map(|c| [q[c] * k[c], q[c] * r[4][c * np + t], k[c] * r[3][c * np + t]]);
                        let (want, magnitude) = terms.fold((0f64, 0f64), |(s, a), x| (s + x, a + x.abs()));
                        let g = got[i * len + j] as f64;
                        let bound = bf16::sum_tolerance(3 * HEAD_DIM, magnitude);
                        assert!(
                            (g - want).abs() <= bound,
                            "{} L {len}: logit ({i}, {j}) {g} vs {want} (bound {bound:.1e})",
                            level.name
                        );
                    }
                }
            }
        }
    }

    /// The bf16 softmax's pairs are the f32 softmax's numerators rounded as the vector
    /// conversions round them, and its sum is the f32 softmax's, bit for bit, on lengths
    /// around every multiple of the lane width (odd ones: the last pair's second value is
    /// zero) and on rows whose numerators reach the subnormals and zero.
    #[test]
    fn bf16_softmax_pairs_are_the_f32_softmax_rounded() {
        let f32_levels = levels::available();
        for level in levels::bf16() {
            let f32_softmax =
                f32_levels.iter().find(|l| l.name == level.name).expect("the bf16 level's f32 form").softmax;
            for (seed, len) in
                [1, 2, 3, 5, 15, 16, 17, 31, 32, 33, 47, 48, 63, 64, 65, 100, 311].into_iter().enumerate()
            {
                let mut row: Vec<f32> = noise(len, 40 + seed as u64).iter().map(|&x| x * 60.0).collect();
                row[len / 2] = -f32::MAX;
                let mut numerators = row.clone();
                let want_sum = f32_softmax(&mut numerators);
                let mut pairs = vec![0u32; len.div_ceil(2)];
                let sum = (level.softmax_pairs)(&mut row.clone(), &mut pairs);
                assert_eq!(sum.to_bits(), want_sum.to_bits(), "{} len {len}: sum {sum} vs {want_sum}", level.name);
                for (m, &got) in pairs.iter().enumerate() {
                    let (a, b) = (numerators[2 * m], numerators.get(2 * m + 1).copied().unwrap_or(0.0));
                    assert_eq!(
                        got,
                        converted(a) | converted(b) << 16,
                        "{} len {len}: pair {m} ({a:e}, {b:e})",
                        level.name
                    );
                }
                assert!(numerators.iter().any(|&e| e == 0.0 || e.is_subnormal()) || len < 3, "len {len}: no underflow");
            }
        }
    }

    /// Every level's transpose moves each value's bits to its place and writes nothing else,
    /// for the keys' shapes (32 channels at the model's strides, 16 pairs packed tight) at
    /// lengths around the lane widths, tiny and odd ones included.
    #[test]
    fn transpose_moves_every_value_and_nothing_else() {
        let levels = levels::available();
        if levels.is_empty() {
            eprintln!("skipped: this CPU has no level of the blocked attention kernel");
        }
        let shapes = [(1, 16, 16), (1, 32, 35), (3, 16, 16), (15, 16, 17), (16, 32, 32), (17, 16, 16), (33, 32, 96)];
        for level in levels {
            for (seed, (len, columns, stride)) in shapes.into_iter().chain([(311, 16, 16), (311, 32, 384)]).enumerate()
            {
                let data = noise((len - 1) * stride + columns, 60 + seed as u64);
                let src = Rows { data: &data, stride, len, columns };
                let row = len + 3;
                let sentinel = f32::from_bits(0x7fc0_1234);
                let mut dst = vec![sentinel; columns * row];
                (level.transpose)(&src, &mut dst, row);
                for (i, &got) in dst.iter().enumerate() {
                    let (c, j) = (i / row, i % row);
                    let want = if j < len { data[j * stride + c] } else { sentinel };
                    assert_eq!(got.to_bits(), want.to_bits(), "{} {len}×{columns}: column {c}, row {j}", level.name);
                }
            }
        }
    }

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
