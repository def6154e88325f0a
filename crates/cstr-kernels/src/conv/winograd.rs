//! Winograd F(2×2, 3×3) convolution of NCHW planes (Lavin & Gray, "Fast Algorithms for
//! Convolutional Neural Networks", CVPR 2016) for the stride-1 3×3 convolutions: the context
//! adjustment's full-resolution residual blocks above all, then the backbone, tokenizer and
//! regression head. The driver is written once here; each SIMD level contributes its half.
//!
//! A 2×2 block of outputs is `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` over the 4×4 input patch d around it:
//! 16 products per input/output channel pair instead of 36, so the per-position channel sums
//! (sixteen `[cout × cin] · [cin × tiles]` products, one per frequency ξ) do 2.25× fewer FLOPs
//! than the direct kernel. The input and output transforms only add and subtract; the filter
//! transform halves, and is done once per convolution in f64. The result differs from a
//! direct convolution by reassociation only: a few ulp of the sums' magnitude, measured in
//! the tests.
//!
//! Input rows come from a four-slot [`RowRing`]: one row-pair step (a [`PairFn`]) turns ring
//! rows `top ..= top + 3` into output rows `top + 1` and `top + 2`; [`conv2d_same_into`] walks bands
//! of rows that way (the context adjustment chains two such walks per residual block,
//! `conv::residual`). Column tiles (output column pairs) run along the vector lanes, in
//! chunks of `CHUNK_TILES` so that the transformed input and the products stay in L1/L2.
//!
//! # A level's half (`PairKernel`)
//! The tiling, bounds checks, transforms (generic over `F32Vector`, whose `deinterleave` and
//! `interleave` are the level's lane shuffles) and the product loops around the register
//! blocks are this module's. A level gives its vector type, its register block (`CO_ROWS`
//! output channels × `TILE_VECS` vectors of tiles), the `#[target_feature]` entry that compiles
//! `pair_body` with its features, and the register-block microkernel: `x86_64::avx512`
//! (16 lanes, 8 × 3 vectors), `x86_64::avx2` (8 lanes, 4 × 3), `aarch64::neon` (4 lanes,
//! 8 × 3, lane-indexed `fmla`). Every level sums each output over the input channels in the
//! same order from zero, and the transforms are the same additions, so the x86 levels give the
//! same bits. To add a level: implement `PairKernel` in its module and add its arm
//! (`conv3x3_pair_on::<Level>`) to [`pair_kernel`].

use rayon::prelude::*;

use crate::par;

use crate::conv::Planes;
use crate::gemm::SharedMut;
use crate::isa::{Isa, Level};
use crate::simd::F32Vector;

/// Output channels per filter block: the filters' layout at every level.
pub(crate) const CO_BLOCK: usize = 8;
/// Column tiles per output-row vector group: every level rounds a row's tiles up to a multiple
/// of this (so every level lays the output out alike).
const TILE_ALIGN: usize = 16;
/// Column tiles per pass through transform, products and inverse transform: one AVX-512
/// register block, so that the transformed input of 17 channels (52 KiB) stays about in L1;
/// with more, its stores missed L1 and cost as much as the products.
pub(crate) const CHUNK_TILES: usize = 48;
/// Frequencies of a 4×4 transformed patch.
pub(crate) const XI: usize = 16;
/// Extra floats between the frequencies' slices of the scratch buffers: unpadded, their
/// strides are multiples of 4 KiB, so the sixteen stores of a transformed tile (and the
/// sixteen loads of an inverse transform) all hit one L1 set.
pub(crate) const XI_PAD: usize = 16;
/// Row stride of a filter block's products: one chunk of tiles.
pub(crate) const M_ROW: usize = CHUNK_TILES;
/// Frequency stride of a filter block's products: 8 × 48 values, 24 KiB in all.
const M_XI_STRIDE: usize = CO_BLOCK * M_ROW;

/// `G g Gᵀ` of every filter of PyTorch `[cout, cin, 3, 3]` weights into a buffer of `len`
/// values (zero elsewhere): frequency ξ of filter (co, ci) at `index(ξ, co, ci)`.
pub(crate) fn transform_filters(
    weight: &[f32],
    cin: usize,
    cout: usize,
    len: usize,
    index: impl Fn(usize, usize, usize) -> usize,
) -> Vec<f32> {
    assert_eq!(weight.len(), cout * cin * 9, "3x3 weight size");
    let mut u = vec![0f32; len];
    for (co, ci) in (0..cout).flat_map(|co| (0..cin).map(move |ci| (co, ci))) {
        for (xi, v) in transform_filter(&weight[(co * cin + ci) * 9..][..9]).into_iter().enumerate() {
            u[index(xi, co, ci)] = v;
        }
    }
    u
}

/// `G g Gᵀ` of one 3×3 filter `g` (row-major), frequency ξ = 4i + j at index ξ.
fn transform_filter(g: &[f32]) -> [f32; XI] {
    const G: [[f64; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];
    // G g (4×3), then (G g) Gᵀ (4×4). G's entries are 0, ±½ and 1, so these f64 sums of at
    // most three f32 terms are exact and any order gives the same f32.
    let gg: [[f64; 3]; 4] =
        std::array::from_fn(|i| std::array::from_fn(|b| (0..3).map(|a| G[i][a] * g[a * 3 + b] as f64).sum()));
    std::array::from_fn(|xi| (0..3).map(|b| gg[xi / 4][b] * G[xi % 4][b]).sum::<f64>() as f32)
}

/// `G g Gᵀ` of every 3×3 filter, laid out `[ξ][cout / 8][cin][8]` (channels past `cout` zero)
/// so that a register block's filter values are consecutive.
#[derive(Debug, Clone)]
pub struct Filters {
    cin: usize,
    cout: usize,
    u: Vec<f32>,
}

impl Filters {
    /// From PyTorch `[cout, cin, 3, 3]` weights.
    pub fn new(weight: &[f32], cin: usize, cout: usize) -> Self {
        let blocks = cout.div_ceil(CO_BLOCK);
        let u = transform_filters(weight, cin, cout, XI * blocks * cin * CO_BLOCK, |xi, co, ci| {
            (xi * blocks + co / CO_BLOCK) * cin * CO_BLOCK + ci * CO_BLOCK + co % CO_BLOCK
        });
        Self { cin, cout, u }
    }

    fn blocks(&self) -> usize {
        self.cout.div_ceil(CO_BLOCK)
    }
}

/// Rows per [`RowRing`]: a step reads four (two output rows' worth of 3×3 taps).
const RING_SLOTS: usize = 4;

/// Four rows of `channels` planes, `len` values each (one column of zero padding on either
/// side of the `len − 2` a convolution emits), kept as a ring: row r lives in slot r mod 4, so
/// stepping down two rows overwrites only the oldest two, and a strip of a few hundred columns
/// of 64 channels stays in L2 where whole padded tiles did not.
#[derive(Debug, Default)]
pub struct RowRing {
    channels: usize,
    len: usize,
    stride: usize,
    data: Vec<f32>,
}

impl RowRing {
    /// Reshapes the ring for rows of `channels` planes of `len ≥ 3` values; old contents stay
    /// as junk.
    pub fn reset(&mut self, channels: usize, len: usize) {
        assert!(len >= 3, "a ring row holds at least one output and its padding");
        // Slack past `len`: a row-pair step reads up to a chunk of column pairs (96 columns)
        // past the last output; junk there reaches only outputs past the row's end. A
        // cache-line multiple keeps every slot equally aligned.
        let stride = (len + 2 * CHUNK_TILES).next_multiple_of(16);
        *self = Self { channels, len, stride, data: std::mem::take(&mut self.data) };
        self.data.resize(channels * RING_SLOTS * stride, 0.0);
    }

    fn offset(&self, c: usize, row: isize) -> usize {
        (c * RING_SLOTS + row.rem_euclid(RING_SLOTS as isize) as usize) * self.stride
    }

    /// The `len` values of row `row` of channel `c`.
    pub fn row_mut(&mut self, c: usize, row: isize) -> &mut [f32] {
        let at = self.offset(c, row);
        &mut self.data[at..at + self.len]
    }

    /// Row `row` of channel `c` with its slack: `len + 96` values or more.
    fn row(&self, c: usize, row: isize) -> &[f32] {
        let at = self.offset(c, row);
        &self.data[at..at + self.stride]
    }

    /// Row `row` of every channel from `planes` (`[h, w]` each), columns `first_col ..` of the
    /// image; columns and rows outside the image are zero.
    pub fn fill_row(&mut self, planes: Planes, h: usize, w: usize, row: isize, first_col: isize) {
        let len = self.len as isize;
        // The image columns of the ring row, as ring positions lo..hi.
        let (lo, hi) = ((-first_col).clamp(0, len), (w as isize - first_col).clamp(0, len));
        for c in 0..self.channels {
            let dst = self.row_mut(c, row);
            if row < 0 || row >= h as isize || lo >= hi {
                dst.fill(0.0);
                continue;
            }
            let (lo, hi) = (lo as usize, hi as usize);
            let src = row as usize * w + (first_col + lo as isize) as usize;
            dst[..lo].fill(0.0);
            dst[lo..hi].copy_from_slice(&planes.plane(c, h * w)[src..src + hi - lo]);
            dst[hi..].fill(0.0);
        }
    }
}

/// Per-thread buffers: transformed input `[ξ][cin][CHUNK_TILES]` (each frequency's slice
/// `XI_PAD` longer) and one filter block's products `[ξ][8][48]`.
#[derive(Debug, Default)]
pub struct Scratch {
    v: Vec<f32>,
    m: Vec<f32>,
}

/// One thread's buffers for a band walk: two input rings (a residual block chains two
/// convolutions), the transform scratch and the output pair.
#[derive(Debug, Default)]
pub struct Workspace {
    pub rings: [RowRing; 2],
    pub scratch: Scratch,
    pub pair: Vec<f32>,
}

thread_local! {
    /// Each thread's workspace, kept from task to task and call to call: `for_each_init` state
    /// is rebuilt for every job rayon splits off, and zeroing fresh rings and scratch there
    /// cost about 1 % of the forward pass.
    static WORKSPACE: std::cell::RefCell<Workspace> = std::cell::RefCell::default();
}

/// Runs `f` with this thread's [`Workspace`] (not re-entrant: `f` must not call it again).
pub fn with_workspace<R>(f: impl FnOnce(&mut Workspace) -> R) -> R {
    WORKSPACE.with(|ws| f(&mut ws.borrow_mut()))
}

/// A row-pair step: output rows `top + 1` and `top + 2` of the 3×3 "same" convolution whose
/// input rows `top ..= top + 3` are in `ring` (zero-padded by one column each side), without
/// bias: the `ring.len − 2` values of output row `r ∈ {0, 1}` of channel co at
/// `out[(2·co + r)·stride..]`; returns `stride`. `conv3x3_pair_on` of each level.
pub type PairFn = fn(&RowRing, isize, &Filters, &mut Scratch, &mut Vec<f32>) -> usize;

/// The row-pair step of `isa`'s level, where it has a Winograd kernel (`avx2` and above on
/// x86-64, `neon` on aarch64): the one dispatch point of this family's NCHW kernels.
#[cfg_attr(not(any(target_arch = "x86_64", target_arch = "aarch64")), allow(unused_variables))]
pub fn pair_kernel(isa: Isa) -> Option<PairFn> {
    #[cfg(target_arch = "x86_64")]
    {
        use crate::x86_64::{avx2, avx512};
        if isa.has(Level::Avx512) {
            return Some(conv3x3_pair_on::<avx512::winograd::Avx512>);
        }
        if isa.has(Level::Avx2) {
            return Some(conv3x3_pair_on::<avx2::winograd::Avx2>);
        }
    }
    #[cfg(target_arch = "aarch64")]
    if isa.has(Level::Neon) {
        return Some(conv3x3_pair_on::<crate::aarch64::neon::winograd::Neon>);
    }
    None
}

/// One level's half of the row-pair step: its vector, register block and microkernel, and the
/// `#[target_feature]` entry under which `pair_body` runs.
pub(crate) trait PairKernel {
    /// The level's f32 vector; its lanes run along the column tiles.
    type V: F32Vector;
    /// Output channels per register block: a divisor of `CO_BLOCK`.
    const CO_ROWS: usize;
    /// Vectors of tiles per full register block, 1 to 3 (a chunk's last block may hold fewer).
    const TILE_VECS: usize;

    /// The level, whose presence on this CPU is the soundness check of `conv3x3_pair_on`.
    const LEVEL: Level;

    /// Whether this CPU has the level's features.
    fn available() -> bool {
        Isa::detected().has(Self::LEVEL)
    }

    /// `pair_body` compiled with the level's CPU features.
    ///
    /// # Safety
    /// The level's CPU features; `pair_body`'s contract.
    unsafe fn pair(step: Pair<'_>);

    /// `m[c][t] = Σ_ci u[ci][c0 + c] · v[ci][t]` for `c < CO_ROWS` and the `LANES·VECS` tiles
    /// of one frequency: `u` is a filter block (`cin` rows of `CO_BLOCK`), input rows
    /// `CHUNK_TILES` apart from `v`, output rows [`M_ROW`] apart from `m`. Sums over `ci`
    /// in order, from zero.
    ///
    /// # Safety
    /// The level's CPU features; `u` holds `cin·CO_BLOCK` values, `v` `cin` rows of
    /// `LANES·VECS`, `m` `CO_ROWS` rows of `LANES·VECS`.
    unsafe fn register_block<const VECS: usize>(u: &[f32], c0: usize, v: *const f32, cin: usize, m: *mut f32);
}

/// One row-pair step's operands, as `conv3x3_pair_on` checked and sized them.
pub(crate) struct Pair<'a> {
    ring: &'a RowRing,
    top: isize,
    filters: &'a Filters,
    tiles: usize,
    stride: usize,
    scratch: &'a mut Scratch,
    out: &'a mut [f32],
}

/// The row-pair step at level `K` (its [`PairFn`]).
pub(crate) fn conv3x3_pair_on<K: PairKernel>(
    ring: &RowRing,
    top: isize,
    filters: &Filters,
    scratch: &mut Scratch,
    out: &mut Vec<f32>,
) -> usize {
    const { assert!(CO_BLOCK.is_multiple_of(K::CO_ROWS) && K::TILE_VECS >= 1 && K::TILE_VECS <= 3) };
    const { assert!(TILE_ALIGN.is_multiple_of(K::V::LANES) && CHUNK_TILES.is_multiple_of(TILE_ALIGN)) };
    assert!(K::available(), "Winograd kernel on a CPU without its level's features");
    assert_eq!(ring.channels, filters.cin, "Winograd input channels");
    let cols = ring.len - 2;
    // Whole groups of 16 tiles at every level (the same output layout).
    let tiles = cols.div_ceil(2).next_multiple_of(TILE_ALIGN);
    let stride = 2 * tiles;
    out.resize(2 * filters.blocks() * CO_BLOCK * stride, 0.0);
    scratch.v.resize(XI * (filters.cin * CHUNK_TILES + XI_PAD), 0.0);
    scratch.m.resize(XI * M_XI_STRIDE, 0.0);
    // SAFETY: the level's features checked above; the operands sized as `pair_body` needs.
    unsafe { K::pair(Pair { ring, top, filters, tiles, stride, scratch, out }) };
    stride
}

/// The body of a row-pair step: per chunk of tiles, the input transform of every channel, then
/// per filter block the products of every frequency and the output transform of its channels.
///
/// # Safety
/// The CPU features of level `K`; the operands as `conv3x3_pair_on` makes them.
#[inline(always)]
pub(crate) unsafe fn pair_body<K: PairKernel>(step: Pair<'_>) {
    let Pair { ring, top, filters, tiles, stride, scratch, out } = step;
    let v_stride = filters.cin * CHUNK_TILES + XI_PAD;
    for t0 in (0..tiles).step_by(CHUNK_TILES) {
        let n = CHUNK_TILES.min(tiles - t0);
        for ci in 0..filters.cin {
            let rows = [ring.row(ci, top), ring.row(ci, top + 1), ring.row(ci, top + 2), ring.row(ci, top + 3)];
            // SAFETY: the level's features (the caller's contract); the ring rows' slack covers
            // reads up to column 2·tiles + 1 (RowRing::reset), and v holds n tiles for (ξ, ci).
            unsafe { transform_input::<K::V>(rows, 2 * t0, n, &mut scratch.v[ci * CHUNK_TILES..], v_stride) };
        }
        for b in 0..filters.blocks() {
            // SAFETY: as above; v holds the chunk's n ≤ 48 tiles and m one block of every
            // frequency.
            unsafe { products::<K>(filters, b, &scratch.v, v_stride, &mut scratch.m, n) };
            for co in b * CO_BLOCK..(b + 1) * CO_BLOCK {
                let (row0, row1) = out[2 * co * stride..][..2 * stride].split_at_mut(stride);
                // SAFETY: as above; m holds n tiles of (ξ, co), the rows 2·(t0 + n) ≤ stride.
                unsafe {
                    transform_output::<K::V>(
                        &scratch.m[(co % CO_BLOCK) * M_ROW..],
                        M_XI_STRIDE,
                        n,
                        &mut row0[2 * t0..],
                        &mut row1[2 * t0..],
                    )
                };
            }
        }
    }
}

/// `Bᵀ d B` for the `n` tiles (a multiple of the lanes) starting at padded column `c0` of four
/// input rows: frequency ξ = 4i + j of tile t goes to `v[ξ·xi_stride + t]`.
///
/// # Safety
/// The CPU features of `V`'s level.
#[inline(always)]
unsafe fn transform_input<V: F32Vector>(rows: [&[f32]; 4], c0: usize, n: usize, v: &mut [f32], xi_stride: usize) {
    assert!(
        rows.iter().all(|r| r.len() >= c0 + 2 * n + 2) && v.len() >= 15 * xi_stride + n && n.is_multiple_of(V::LANES),
        "Winograd input transform bounds"
    );
    for t in (0..n).step_by(V::LANES) {
        let at = c0 + 2 * t;
        // Columns 2t + {0, 1, 2, 3} of each row as four vectors over the tiles.
        // SAFETY: V's level (the caller's contract); at + 2·LANES + 2 ≤ c0 + 2n + 2 ≤ each
        // row's length (checked above).
        let cols = unsafe {
            [
                row_columns::<V>(rows[0], at),
                row_columns(rows[1], at),
                row_columns(rows[2], at),
                row_columns(rows[3], at),
            ]
        };
        // SAFETY: V's level.
        let frequencies = unsafe { input_transform(cols) };
        for (xi, value) in frequencies.into_iter().enumerate() {
            // SAFETY: ξ·xi_stride + t + LANES ≤ v.len() (checked above).
            unsafe { value.store(v.as_mut_ptr().add(xi * xi_stride + t)) };
        }
    }
}

/// Columns `at + 2λ + {0, 1, 2, 3}` of `row` for the lanes λ: the four columns of a vector of
/// tiles' patches.
///
/// # Safety
/// The CPU features of `V`'s level; `row` holds `at + 2·LANES + 2` values.
#[inline(always)]
unsafe fn row_columns<V: F32Vector>(row: &[f32], at: usize) -> [V; 4] {
    // SAFETY: the caller's contract.
    unsafe {
        let p = row.as_ptr().add(at);
        let (a, b, a2, b2) = (V::load(p), V::load(p.add(V::LANES)), V::load(p.add(2)), V::load(p.add(2 + V::LANES)));
        let ((c0, c1), (c2, c3)) = (V::deinterleave(a, b), V::deinterleave(a2, b2));
        [c0, c1, c2, c3]
    }
}

/// `m[ξ][co][t] = Σ_ci u[ξ][co][ci] · v[ξ][ci][t]` for the 8 channels of block `b` and the
/// chunk's `n ≤ 48` tiles (frequency ξ at `v[ξ·v_stride..]`), every ξ, in level `K`'s register
/// blocks: a `[ξ][8][48]` buffer that stays in L1 for the inverse transform.
///
/// # Safety
/// The CPU features of level `K`.
#[inline(always)]
unsafe fn products<K: PairKernel>(filters: &Filters, b: usize, v: &[f32], v_stride: usize, m: &mut [f32], n: usize) {
    let (cin, blocks, lanes) = (filters.cin, filters.blocks(), K::V::LANES);
    assert!(
        v.len() >= 15 * v_stride + (cin - 1) * CHUNK_TILES + n
            && m.len() >= XI * M_XI_STRIDE
            && b < blocks
            && n <= CHUNK_TILES
            && n.is_multiple_of(lanes),
        "Winograd product bounds"
    );
    let block = K::TILE_VECS * lanes;
    for xi in 0..XI {
        let u = &filters.u[(xi * blocks + b) * cin * CO_BLOCK..][..cin * CO_BLOCK];
        for c0 in (0..CO_BLOCK).step_by(K::CO_ROWS) {
            for t in (0..n).step_by(block) {
                let (v, m) = (v[xi * v_stride + t..].as_ptr(), m[xi * M_XI_STRIDE + c0 * M_ROW + t..].as_mut_ptr());
                // SAFETY: the level's features (the caller's contract); v holds cin rows of n − t
                // values CHUNK_TILES apart from ξ·v_stride + t, m CO_ROWS rows of n − t values
                // M_ROW apart (checked above); u holds cin rows of 8 filters.
                unsafe {
                    match (n - t).min(block) / lanes {
                        3 => K::register_block::<3>(u, c0, v, cin, m),
                        2 => K::register_block::<2>(u, c0, v, cin, m),
                        1 => K::register_block::<1>(u, c0, v, cin, m),
                        _ => unreachable!("register blocks hold 1 to 3 vectors of tiles"),
                    }
                }
            }
        }
    }
}

/// `Aᵀ M A` for the `n` tiles of one output channel (frequency ξ at `m[ξ·xi_stride..]`): the
/// two outputs of tile t in each row go to columns 2t and 2t + 1 of `row0` and `row1`.
///
/// # Safety
/// The CPU features of `V`'s level.
#[inline(always)]
unsafe fn transform_output<V: F32Vector>(m: &[f32], xi_stride: usize, n: usize, row0: &mut [f32], row1: &mut [f32]) {
    assert!(
        m.len() >= 15 * xi_stride + n && row0.len() >= 2 * n && row1.len() >= 2 * n && n.is_multiple_of(V::LANES),
        "Winograd output transform bounds"
    );
    // SAFETY: V's level (the caller's contract).
    let zero = unsafe { V::zero() };
    for t in (0..n).step_by(V::LANES) {
        // Loops, not closures, here and below: see `input_transform`.
        let mut f = [zero; XI];
        for (xi, f) in f.iter_mut().enumerate() {
            // SAFETY: V's level; ξ·xi_stride + t + LANES ≤ m.len() (checked above).
            *f = unsafe { V::load(m.as_ptr().add(xi * xi_stride + t)) };
        }
        // SAFETY: V's level.
        let y = unsafe { output_transform(&f) };
        for ([y0, y1], row) in y.into_iter().zip([&mut *row0, &mut *row1]) {
            // SAFETY: V's level; columns 2t .. 2t + 2·LANES ≤ 2n ≤ row.len() (checked above).
            unsafe {
                let (lo, hi) = V::interleave(y0, y1);
                lo.store(row.as_mut_ptr().add(2 * t));
                hi.store(row.as_mut_ptr().add(2 * t + V::LANES));
            }
        }
    }
}

/// The x86 levels' register block: `ROWS` output channels from `c0` × `VECS` vectors of tiles,
/// each filter value broadcast to a vector and multiplied into every tile vector.
///
/// # Safety
/// The CPU features of `V`'s level; [`PairKernel::register_block`]'s contract.
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) unsafe fn broadcast_block<V: F32Vector, const ROWS: usize, const VECS: usize>(
    u: &[f32],
    c0: usize,
    v: *const f32,
    cin: usize,
    m: *mut f32,
) {
    // SAFETY: V's level (the caller's contract).
    let zero = unsafe { V::zero() };
    let mut acc = [[zero; VECS]; ROWS];
    for (ci, u) in u.chunks_exact(CO_BLOCK).take(cin).enumerate() {
        let mut x = [zero; VECS];
        for (k, x) in x.iter_mut().enumerate() {
            // SAFETY: row ci of v, LANES·VECS values (the caller's contract).
            *x = unsafe { V::load(v.add(ci * CHUNK_TILES + k * V::LANES)) };
        }
        for (acc, &w) in acc.iter_mut().zip(&u[c0..c0 + ROWS]) {
            // SAFETY: V's level.
            let w = unsafe { V::splat(w) };
            for (a, &x) in acc.iter_mut().zip(&x) {
                // SAFETY: V's level.
                *a = unsafe { V::mul_add(x, w, *a) };
            }
        }
    }
    for (c, acc) in acc.iter().enumerate() {
        for (k, &a) in acc.iter().enumerate() {
            // SAFETY: row c of the block, LANES·VECS values (the caller's contract).
            unsafe { a.store(m.add(c * M_ROW + k * V::LANES)) };
        }
    }
}

/// Columns per strip of [`conv2d_same_into`]: 2·48·5 − 2, whole chunks of column pairs once the
/// padding is added.
pub const STRIP_COLUMNS: usize = 478;

/// Columns per vector of column pairs at the widest level (16 tiles): narrowed strips are
/// whole numbers of them, so that no vector of a strip runs mostly empty.
const STRIP_STEP: usize = 2 * TILE_ALIGN;

/// Rows per band and columns per strip of a Winograd loop over `images` planes of `h × w`,
/// for [`par::threads`] threads and `tasks_per_thread` tasks each: strips of `widest` columns
/// and bands of at most 32 rows, shortened towards that many tasks; where bands of 2 rows
/// still give too few (small planes, many threads), strips narrowed to `k·STRIP_STEP − margin`
/// columns (`margin`: the columns a strip's first convolution adds around it), no fewer than
/// one such step. Bands and strips are even, so every one starts on an even row and column and
/// pairs rows and columns into tiles as any other grid does: the outputs do not depend on it.
pub(crate) fn grid(
    images: usize,
    h: usize,
    w: usize,
    widest: usize,
    margin: usize,
    tasks_per_thread: usize,
) -> (usize, usize) {
    let wanted = tasks_per_thread * par::threads();
    let strips = w.div_ceil(widest);
    let band = (images * strips * h).div_ceil(wanted).clamp(2, 32).next_multiple_of(2);
    let bands = images * h.div_ceil(band);
    if bands * strips >= wanted {
        return (band, widest);
    }
    let columns = w.div_ceil(wanted.div_ceil(bands));
    let strip = (columns + margin).next_multiple_of(STRIP_STEP).max(STRIP_STEP) - margin;
    (band, strip.min(widest))
}

/// The 3×3 stride-1 "same" convolution of `x` `[batch, cin, h, w]` with `filters`, plus
/// `bias`: `[batch, cout, h, w]`, each row pair computed by `kernel` (a level's row-pair step,
/// [`pair_kernel`]). Tasks are bands of rows × strips of columns (bands short enough for every
/// thread to get several); each walks down its band two output rows at a time over a four-row
/// input ring.
/// The 3×3 stride-1 "same" convolution of `x` `[batch, cin, h, w]` with `filters`, plus
/// `bias`, into `out` (`[batch, cout, h, w]`, every value overwritten), clamped at zero as it
/// is stored where `relu`. Each row pair is computed by `kernel` (a level's row-pair step,
/// [`pair_kernel`]). Tasks are bands of rows × strips of columns (bands short enough for every
/// thread to get several); each walks down its band two output rows at a time over a four-row
/// input ring.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_same_into(
    kernel: PairFn,
    x: &[f32],
    filters: &Filters,
    bias: Option<&[f32]>,
    batch: usize,
    h: usize,
    w: usize,
    relu: bool,
    out: &mut [f32],
) {
    let (cin, cout, hw) = (filters.cin, filters.cout, h * w);
    assert_eq!(x.len(), batch * cin * hw, "conv input size");
    assert_eq!(out.len(), batch * cout * hw, "conv output size");
    assert!(bias.is_none_or(|b| b.len() == cout), "conv bias size");
    let out_ptr = SharedMut(out.as_mut_ptr());
    let (band, strip) = grid(batch, h, w, STRIP_COLUMNS, 0, 8);
    let tasks: Vec<(usize, usize, usize)> = (0..batch)
        .flat_map(|n| (0..h).step_by(band).flat_map(move |y| (0..w).step_by(strip).map(move |x0| (n, y, x0))))
        .collect();
    par::for_each("conv.winograd", tasks.par_iter(), |&(n, y0, x0)| {
        with_workspace(|ws| {
            let Workspace { rings: [ring, _], scratch, pair } = ws;
            let (y1, x1) = ((y0 + band).min(h), (x0 + strip).min(w));
            let cols = x1 - x0;
            let planes = Planes::Image(&x[n * cin * hw..][..cin * hw]);
            // Ring position i is image column x0 − 1 + i.
            ring.reset(cin, cols + 2);
            let first = x0 as isize - 1;
            for r in [y0 as isize - 1, y0 as isize] {
                ring.fill_row(planes, h, w, r, first);
            }
            for q in (y0..y1).step_by(2) {
                // Output rows q, q + 1 read input rows q − 1 ..= q + 2.
                for r in [q as isize + 1, q as isize + 2] {
                    ring.fill_row(planes, h, w, r, first);
                }
                let stride = kernel(ring, q as isize - 1, filters, scratch, pair);
                for (k, row) in [q, q + 1].into_iter().enumerate().filter(|&(_, row)| row < y1) {
                    for co in 0..cout {
                        let at = (n * cout + co) * hw + row * w + x0;
                        // SAFETY: row `row`, columns x0..x1 of plane (n, co) belong to this task only.
                        let dst = unsafe { std::slice::from_raw_parts_mut(out_ptr.get().add(at), cols) };
                        let b = bias.map_or(0.0, |b| b[co]);
                        let values = dst.iter_mut().zip(&pair[(2 * co + k) * stride..]);
                        match relu {
                            false => values.for_each(|(o, v)| *o = v + b),
                            true => values.for_each(|(o, v)| *o = (v + b).max(0.0)),
                        }
                    }
                }
            }
        })
    });
}

/// `Bᵀ d B` of a 4×4 patch `d[row][column]` (one vector per position): frequency ξ = 4i + j
/// at index ξ. Only adds and subtracts, the same at every level's vector width.
///
/// # Safety
/// The CPU features of `V`'s level (`F32Vector`).
#[inline(always)]
pub(crate) unsafe fn input_transform<V: F32Vector>(d: [[V; 4]; 4]) -> [V; XI] {
    // Straight-line code through #[inline(always)] helpers: closures do not get the caller's
    // target features (their intrinsics stayed calls), and loops kept the arrays on the stack.
    let column = |k: usize| [d[0][k], d[1][k], d[2][k], d[3][k]];
    // SAFETY: V's level (the caller's contract).
    let z = unsafe { [bt(column(0)), bt(column(1)), bt(column(2)), bt(column(3))] };
    // · B over columns, the same combination: frequency row i from element i of every z.
    let row = |i: usize| [z[0][i], z[1][i], z[2][i], z[3][i]];
    // SAFETY: as above.
    let [y0, y1, y2, y3] = unsafe { [bt(row(0)), bt(row(1)), bt(row(2)), bt(row(3))] };
    [y0[0], y0[1], y0[2], y0[3], y1[0], y1[1], y1[2], y1[3], y2[0], y2[1], y2[2], y2[3], y3[0], y3[1], y3[2], y3[3]]
}

/// `Bᵀ` along one axis: `(x0 − x2, x1 + x2, x2 − x1, x1 − x3)`.
///
/// # Safety
/// The CPU features of `V`'s level.
#[inline(always)]
unsafe fn bt<V: F32Vector>([x0, x1, x2, x3]: [V; 4]) -> [V; 4] {
    // SAFETY: the caller's contract.
    unsafe { [x0.sub(x2), x1.add(x2), x2.sub(x1), x1.sub(x3)] }
}

/// `Aᵀ M A` of one tile's 16 frequencies: `y[r][k]` is output row r, column k of the tile.
///
/// # Safety
/// The CPU features of `V`'s level (`F32Vector`).
#[inline(always)]
pub(crate) unsafe fn output_transform<V: F32Vector>(f: &[V; XI]) -> [[V; 2]; 2] {
    // Aᵀ over rows, column by column (straight-line, as in `input_transform`).
    let column = |j: usize| [f[j], f[4 + j], f[8 + j], f[12 + j]];
    // SAFETY: V's level (the caller's contract).
    let [a0, a1, a2, a3] = unsafe { [at(column(0)), at(column(1)), at(column(2)), at(column(3))] };
    // Then the same over columns: output row r from element r of every column.
    // SAFETY: as above.
    unsafe { [at([a0[0], a1[0], a2[0], a3[0]]), at([a0[1], a1[1], a2[1], a3[1]])] }
}

/// `Aᵀ` along one axis: `(x0 + x1 + x2, x1 − x2 − x3)`.
///
/// # Safety
/// The CPU features of `V`'s level.
#[inline(always)]
unsafe fn at<V: F32Vector>([x0, x1, x2, x3]: [V; 4]) -> [V; 2] {
    // SAFETY: the caller's contract.
    unsafe { [x0.add(x1).add(x2), x1.sub(x2).sub(x3)] }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::{ConvShape, Planes, reference};
    use crate::testing::noise;

    /// The levels of this machine that have a row-pair step, with it; fails where none has.
    fn kernels() -> Vec<(Isa, PairFn)> {
        let kernels: Vec<_> = Isa::available().into_iter().filter_map(|isa| Some((isa, pair_kernel(isa)?))).collect();
        // Every level above portable (avx2, avx512, amx; neon) has one.
        let fast = Isa::available().into_iter().any(|isa| isa.level() != Level::Portable);
        assert!(!(fast && kernels.is_empty()), "a SIMD level without a Winograd kernel");
        if kernels.is_empty() {
            eprintln!("no Winograd level here (only portable): nothing to compare");
        }
        kernels
    }

    #[test]
    fn same_convolution_matches_the_naive_one_on_random_shapes() {
        // Batch > 1, odd and even heights, one-pixel and one-row images, widths past a strip
        // and past a strip plus one column, channels at and past the 4- and 8-lane edges.
        let shapes = [
            (2, 4, 8, 5, 7),
            (1, 16, 16, 33, 479),
            (1, 3, 9, 1, 1),
            (3, 8, 24, 2, 957),
            (1, 64, 64, 12, 40),
            (1, 5, 12, 3, 25),
            (2, 1, 8, 4, 2),
        ];
        for (isa, kernel) in kernels() {
            for (seed, (batch, cin, cout, h, w)) in shapes.into_iter().enumerate() {
                let seed = 7 + seed as u64 * 10;
                let (x, weight, bias) =
                    (noise(batch * cin * h * w, seed), noise(cout * cin * 9, seed + 1), noise(cout, seed + 2));
                let want = reference(&x, &weight, Some(&bias), ConvShape { batch, cin, cout, h, w, kernel: 3 });
                let filters = Filters::new(&weight, cin, cout);
                let mut got = vec![f32::NAN; want.len()];
                conv2d_same_into(kernel, &x, &filters, Some(&bias), batch, h, w, false, &mut got);
                let worst = got.iter().zip(&want).map(|(g, e)| (g - e).abs() / (1.0 + e.abs())).fold(0f32, f32::max);
                assert!(worst < 2e-5, "{isa} {batch}x{cin}->{cout} {h}x{w}: max relative |Δ| {worst}");
                // The fused ReLU is the same values clamped.
                let mut clamped = vec![f32::NAN; got.len()];
                conv2d_same_into(kernel, &x, &filters, Some(&bias), batch, h, w, true, &mut clamped);
                assert!(
                    clamped.iter().zip(&got).all(|(c, g)| c.to_bits() == g.max(0.0).to_bits()),
                    "{isa} {batch}x{cin}->{cout} {h}x{w}: fused ReLU"
                );
            }
        }
    }

    /// The grid for many threads narrows the strips once bands are down to two rows: the
    /// backbone's 1/8 stage at KITTI (two 47 × 156 planes) goes from 48 tasks to 240 at 64
    /// threads, in strips of 32 columns, and the context adjustment's residual blocks at KITTI
    /// (375 × 1242) from 189 to 315; one and two threads keep the widest strips.
    #[test]
    fn grids_for_many_threads_narrow_the_strips() {
        let at = |threads: usize, f: fn() -> (usize, usize)| crate::par::record(threads, f).0;
        assert_eq!(at(1, || grid(2, 47, 156, STRIP_COLUMNS, 0, 8)), (12, STRIP_COLUMNS));
        assert_eq!(at(2, || grid(2, 47, 156, STRIP_COLUMNS, 0, 8)), (6, STRIP_COLUMNS));
        assert_eq!(at(64, || grid(2, 47, 156, STRIP_COLUMNS, 0, 8)), (2, 32));
        // The residual block's strips leave room for its two halo columns.
        assert_eq!(at(2, || grid(1, 375, 1242, STRIP_COLUMNS, 2, 4)), (32, STRIP_COLUMNS));
        assert_eq!(at(64, || grid(1, 375, 1242, STRIP_COLUMNS, 2, 4)), (6, 254));
        assert_eq!(at(64, || grid(1, 94, 311, STRIP_COLUMNS, 2, 4)), (2, 62));
    }

    /// Bands and strips as many threads cut them give the bytes of one thread's, at every level
    /// with a Winograd kernel: odd and tiny shapes, batches, strips down to the narrowest.
    #[test]
    fn same_convolution_is_the_same_bytes_on_any_grid() {
        let shapes = [(2, 8, 16, 47, 156), (1, 5, 12, 3, 25), (1, 8, 8, 9, 1), (3, 16, 8, 2, 95), (1, 4, 8, 13, 479)];
        for (isa, kernel) in kernels() {
            for (seed, (batch, cin, cout, h, w)) in shapes.into_iter().enumerate() {
                let seed = 3 + seed as u64 * 10;
                let (x, weight, bias) =
                    (noise(batch * cin * h * w, seed), noise(cout * cin * 9, seed + 1), noise(cout, seed + 2));
                let filters = Filters::new(&weight, cin, cout);
                let run = |threads| {
                    crate::par::record(threads, || {
                        let mut out = vec![0.0; batch * cout * h * w];
                        conv2d_same_into(kernel, &x, &filters, Some(&bias), batch, h, w, false, &mut out);
                        out
                    })
                };
                let (want, _) = run(1);
                for threads in [16, 64, 1000] {
                    let (got, trace) = run(threads);
                    let same = got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                    let tasks = trace.regions[0].tasks.len();
                    assert!(
                        same,
                        "{isa} {batch}x{cin}->{cout} {h}x{w}: {threads} threads' grid ({tasks} tasks) differs"
                    );
                }
            }
        }
    }

    #[test]
    fn pairs_match_the_naive_convolution_on_random_shapes() {
        for (isa, kernel) in kernels() {
            check_pairs(isa, kernel);
        }
    }

    /// Every output row pair of random images against the naive direct convolution.
    fn check_pairs(isa: Isa, conv3x3_pair: PairFn) {
        // Widths below, at and past one chunk of tiles and its register blocks at every level
        // (12-, 24- and 48-tile blocks, 16-tile groups), odd and even, one column; channels past
        // a block and below half a block.
        for (seed, (cin, cout, h, w)) in [
            (3, 5, 4, 7),
            (17, 64, 6, 96),
            (64, 16, 5, 193),
            (2, 9, 3, 1),
            (5, 3, 4, 250),
            (1, 8, 2, 63),
            (8, 12, 7, 130),
            (4, 8, 3, 24),
            (4, 8, 3, 25),
            (7, 4, 2, 33),
            (9, 16, 3, 65),
            (1, 1, 1, 2),
        ]
        .into_iter()
        .enumerate()
        {
            let seed = seed as u64 * 10;
            let (x, weight) = (noise(cin * h * w, seed), noise(cout * cin * 9, seed + 1));
            let want = reference(&x, &weight, None, ConvShape { batch: 1, cin, cout, h, w, kernel: 3 });
            let filters = Filters::new(&weight, cin, cout);
            let (mut ring, mut scratch, mut out) = (RowRing::default(), Scratch::default(), Vec::new());
            ring.reset(cin, w + 2);
            // Output rows 0, 1 | 2, 3 | ...: ring rows top = −1, 1, ...; the last pair may overhang.
            let mut worst = 0f32;
            for top in (-1..h as isize - 1).step_by(2) {
                for r in top..top + 4 {
                    ring.fill_row(Planes::Image(&x), h, w, r, -1);
                }
                let stride = conv3x3_pair(&ring, top, &filters, &mut scratch, &mut out);
                for (co, r) in (0..cout).flat_map(|co| (0..2).map(move |r| (co, r))) {
                    let y = (top + 1 + r as isize) as usize;
                    if y >= h {
                        continue;
                    }
                    let got = &out[(2 * co + r) * stride..][..w];
                    for (g, e) in got.iter().zip(&want[(co * h + y) * w..][..w]) {
                        worst = worst.max((g - e).abs() / (1.0 + e.abs()));
                    }
                }
            }
            // Reassociated f32 sums of up to 64·9 products of unit-scale values.
            assert!(worst < 2e-5, "{isa} {cin}->{cout} {h}x{w}: max relative |Δ| {worst}");
        }
    }

    /// The same sums in the same order at `avx2` as at `avx512`: the same outputs.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_pairs_are_the_avx512_ones() {
        let (Ok(avx2), Ok(avx512)) = (Isa::new(Level::Avx2), Isa::new(Level::Avx512)) else {
            eprintln!("skipped: needs AVX2+FMA and AVX-512");
            return;
        };
        let (cin, cout, h, w) = (19, 24, 4, 201);
        let (x, weight) = (noise(cin * h * w, 5), noise(cout * cin * 9, 6));
        let filters = Filters::new(&weight, cin, cout);
        let (mut ring, mut scratch) = (RowRing::default(), Scratch::default());
        ring.reset(cin, w + 2);
        for r in -1..3 {
            ring.fill_row(Planes::Image(&x), h, w, r, -1);
        }
        let (mut got, mut want) = (Vec::new(), Vec::new());
        let stride = pair_kernel(avx2).unwrap()(&ring, -1, &filters, &mut scratch, &mut got);
        assert_eq!(stride, pair_kernel(avx512).unwrap()(&ring, -1, &filters, &mut scratch, &mut want));
        assert_eq!(got, want);
    }
}
