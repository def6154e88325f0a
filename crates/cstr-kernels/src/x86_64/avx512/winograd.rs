//! Winograd F(2×2, 3×3) convolution on AVX-512 (Lavin & Gray, "Fast Algorithms for
//! Convolutional Neural Networks", CVPR 2016) for the stride-1 3×3 convolutions of NCHW
//! planes: the context adjustment's full-resolution residual blocks above all, then the
//! backbone, tokenizer and regression head.
//!
//! A 2×2 block of outputs is `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` over the 4×4 input patch d around it:
//! 16 products per input/output channel pair instead of 36, so the per-position channel sums
//! (sixteen `[cout × cin] · [cin × tiles]` products, one per frequency ξ) do 2.25× fewer FLOPs
//! than the direct kernel. The input and output transforms only add and subtract; the filter
//! transform halves, and is done once per convolution in f64. The result differs from a
//! direct convolution by reassociation only: a few ulp of the sums' magnitude, measured in
//! the tests.
//!
//! Input rows come from a four-slot [`RowRing`]: one [`conv3x3_pair`] turns ring rows
//! `top ..= top + 3` into output rows `top + 1` and `top + 2`; [`conv2d_same`] walks bands of
//! rows that way (the context adjustment chains two such walks per residual block). Column
//! tiles (output column pairs) run along the vector lanes, in chunks of `CHUNK_TILES` so
//! that the transformed input and the products stay in L1/L2. Only compiled for x86-64;
//! callers check [`available`] first.

use std::arch::x86_64::*;

use rayon::prelude::*;

use crate::buffers;
use crate::conv::Planes;
use crate::gemm::SharedMut;
use crate::simd::F32Vector;

const LANES: usize = 16;
pub(crate) const CO_BLOCK: usize = 8;
/// Vectors of tiles per full register block (24 accumulators, as in the direct kernel).
const TILE_VECS: usize = 3;
pub(crate) const TILE_BLOCK: usize = TILE_VECS * LANES;
/// Column tiles per pass through transform, products and inverse transform: one register
/// block, so that the transformed input of 17 channels (52 KiB) stays about in L1; with more,
/// its stores missed L1 and cost as much as the products.
pub(crate) const CHUNK_TILES: usize = TILE_BLOCK;
/// Frequencies of a 4×4 transformed patch.
pub(crate) const XI: usize = 16;
/// Extra floats between the frequencies' slices of the scratch buffers: unpadded, their
/// strides are multiples of 4 KiB, so the sixteen stores of a transformed tile (and the
/// sixteen loads of an inverse transform) all hit one L1 set.
pub(crate) const XI_PAD: usize = 16;
/// Frequency stride of a register block's products: 8 × 48 values, 24 KiB in all.
pub(crate) const M_XI_STRIDE: usize = CO_BLOCK * TILE_BLOCK;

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
/// so that a register block's broadcasts are consecutive.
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

    pub(crate) fn blocks(&self) -> usize {
        self.cout.div_ceil(CO_BLOCK)
    }

    pub(crate) fn cin(&self) -> usize {
        self.cin
    }

    /// The transformed filters, `[ξ][cout / 8][cin][8]`.
    pub(crate) fn u(&self) -> &[f32] {
        &self.u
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
        // Slack past `len`: [`conv3x3_pair`] reads up to a register block of column pairs (96
        // columns) past the last output; junk there reaches only outputs past the row's end.
        // A cache-line multiple keeps every slot equally aligned.
        let stride = (len + 2 * TILE_BLOCK).next_multiple_of(LANES);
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
    pub(crate) fn row(&self, c: usize, row: isize) -> &[f32] {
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
/// `XI_PAD` longer) and one register block's products `[ξ][8][48]`.
#[derive(Debug, Default)]
pub struct Scratch {
    pub(crate) v: Vec<f32>,
    pub(crate) m: Vec<f32>,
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

/// Output rows `top + 1` and `top + 2` of the 3×3 "same" convolution whose input rows
/// `top ..= top + 3` are in `ring` (zero-padded by one column each side), without bias: the
/// `ring.len − 2` values of output row `r ∈ {0, 1}` of channel co at `out[(2·co + r)·stride..]`.
/// Returns `stride`.
pub fn conv3x3_pair(ring: &RowRing, top: isize, filters: &Filters, scratch: &mut Scratch, out: &mut Vec<f32>) -> usize {
    conv3x3_pair_on::<Avx512>(ring, top, filters, scratch, out)
}

/// One level's half of [`conv3x3_pair`]: its transforms (the lane shuffles differ) and its
/// products (register blocks); [`conv3x3_pair_on`] walks the chunks of tiles and the blocks of
/// output channels for every level (the AVX2 twin is `x86_64::avx2::winograd`).
pub(crate) trait PairKernel {
    /// Whether this CPU has the level's features (the CPU check of [`conv3x3_pair_on`]).
    fn available() -> bool;

    /// `Bᵀ d B` for the `n` tiles starting at padded column `c0` of four input rows:
    /// frequency ξ = 4i + j of tile t goes to `v[ξ·xi_stride + t]`.
    ///
    /// # Safety
    /// The level's CPU features; every row must hold `c0 + 2n + 2` values, `v` `15·xi_stride + n`.
    unsafe fn transform_input(rows: [&[f32]; 4], c0: usize, n: usize, v: &mut [f32], xi_stride: usize);

    /// `m[ξ][co][t] = Σ_ci u[ξ][co][ci] · v[ξ][ci][t]` for the 8 channels of block `b` and the
    /// chunk's `n ≤ 48` tiles, every ξ.
    ///
    /// # Safety
    /// The level's CPU features; `v` must hold `15·v_stride + (cin − 1)·CHUNK_TILES + 48` values.
    unsafe fn products(filters: &Filters, b: usize, v: &[f32], v_stride: usize, m: &mut [f32], n: usize);

    /// `Aᵀ M A` for the `n` tiles of one output channel into columns 2t, 2t + 1 of `row0`, `row1`.
    ///
    /// # Safety
    /// The level's CPU features; `m` must hold `15·xi_stride + n` values, the rows `2n`.
    unsafe fn transform_output(m: &[f32], xi_stride: usize, n: usize, row0: &mut [f32], row1: &mut [f32]);
}

/// [`conv3x3_pair`] with level `K`'s transforms and products.
pub(crate) fn conv3x3_pair_on<K: PairKernel>(
    ring: &RowRing,
    top: isize,
    filters: &Filters,
    scratch: &mut Scratch,
    out: &mut Vec<f32>,
) -> usize {
    assert!(K::available(), "Winograd kernel on a CPU without its level's features");
    assert_eq!(ring.channels, filters.cin, "Winograd input channels");
    let cols = ring.len - 2;
    // Whole vectors of 16 tiles at every level (the same output layout); the last register
    // block may hold one or two of them.
    let tiles = cols.div_ceil(2).next_multiple_of(LANES);
    let stride = 2 * tiles;
    let v_stride = filters.cin * CHUNK_TILES + XI_PAD;
    out.resize(2 * filters.blocks() * CO_BLOCK * stride, 0.0);
    scratch.v.resize(XI * v_stride, 0.0);
    scratch.m.resize(XI * M_XI_STRIDE, 0.0);
    for t0 in (0..tiles).step_by(CHUNK_TILES) {
        let n = CHUNK_TILES.min(tiles - t0);
        for ci in 0..filters.cin {
            let rows: [&[f32]; 4] = std::array::from_fn(|i| ring.row(ci, top + i as isize));
            // SAFETY: the level's features checked above; the ring rows' slack covers reads up
            // to column 2·tiles + 1 (RowRing::reset), and v holds n tiles for (ξ, ci).
            unsafe { K::transform_input(rows, 2 * t0, n, &mut scratch.v[ci * CHUNK_TILES..], v_stride) };
        }
        for b in 0..filters.blocks() {
            // SAFETY: as above; v holds the chunk's n ≤ 48 tiles and m one block of every
            // frequency.
            unsafe { K::products(filters, b, &scratch.v, v_stride, &mut scratch.m, n) };
            for co in b * CO_BLOCK..(b + 1) * CO_BLOCK {
                let (row0, row1) = out[2 * co * stride..][..2 * stride].split_at_mut(stride);
                // SAFETY: as above; m holds n tiles of (ξ, co), the rows 2·(t0 + n) ≤ stride.
                unsafe {
                    K::transform_output(
                        &scratch.m[(co % CO_BLOCK) * TILE_BLOCK..],
                        M_XI_STRIDE,
                        n,
                        &mut row0[2 * t0..],
                        &mut row1[2 * t0..],
                    )
                };
            }
        }
    }
    stride
}

pub use super::available;

/// The signature of [`conv3x3_pair`] and its AVX2 twin (`x86_64::avx2::winograd`): the kernel
/// a band walk runs, picked by the caller's level.
pub type PairFn = fn(&RowRing, isize, &Filters, &mut Scratch, &mut Vec<f32>) -> usize;

/// Columns per strip of [`conv2d_same`]: 2·48·5 − 2, whole register blocks of column pairs
/// once the padding is added.
pub const STRIP_COLUMNS: usize = 478;

/// The 3×3 stride-1 "same" convolution of `x` `[batch, cin, h, w]` with `filters`, plus
/// `bias`: `[batch, cout, h, w]`, each row pair computed by `kernel` ([`conv3x3_pair`] or its
/// twin). Tasks are bands of rows × strips of columns (bands short enough for every thread to
/// get several); each walks down its band two output rows at a time over a four-row input ring.
pub fn conv2d_same(
    kernel: PairFn,
    x: &[f32],
    filters: &Filters,
    bias: Option<&[f32]>,
    batch: usize,
    h: usize,
    w: usize,
) -> Vec<f32> {
    let (cin, cout, hw) = (filters.cin, filters.cout, h * w);
    assert_eq!(x.len(), batch * cin * hw, "conv input size");
    assert!(bias.is_none_or(|b| b.len() == cout), "conv bias size");
    let mut out = buffers::zeros(batch * cout * hw);
    let out_ptr = SharedMut(out.as_mut_ptr());
    let strips = w.div_ceil(STRIP_COLUMNS);
    let band = (batch * strips * h).div_ceil(8 * rayon::current_num_threads()).clamp(2, 32).next_multiple_of(2);
    let tasks: Vec<(usize, usize, usize)> = (0..batch)
        .flat_map(|n| (0..h).step_by(band).flat_map(move |y| (0..w).step_by(STRIP_COLUMNS).map(move |x0| (n, y, x0))))
        .collect();
    tasks.par_iter().for_each(|&(n, y0, x0)| {
        with_workspace(|ws| {
            let Workspace { rings: [ring, _], scratch, pair } = ws;
            let (y1, x1) = ((y0 + band).min(h), (x0 + STRIP_COLUMNS).min(w));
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
                        dst.iter_mut().zip(&pair[(2 * co + k) * stride..]).for_each(|(o, v)| *o = v + b);
                    }
                }
            }
        })
    });
    out
}

/// `Bᵀ d B` of a 4×4 patch `d[row][column]` (one vector per position): frequency ξ = 4i + j
/// at index ξ. Only adds and subtracts, the same at every level's vector width.
///
/// # Safety
/// The CPU features of `V`'s level ([`F32Vector`]).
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
/// The CPU features of `V`'s level ([`F32Vector`]).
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

/// The AVX-512 level: 16 tiles per vector, 8 channels × 48 tiles per register block.
struct Avx512;

impl PairKernel for Avx512 {
    fn available() -> bool {
        available()
    }

    /// `Bᵀ d B` for the `n` tiles (multiple of 16) starting at padded column `c0` of four input rows:
    /// frequency ξ = 4i + j of tile t goes to `v[ξ·xi_stride + t]`.
    ///
    /// # Safety
    /// AVX-512F; every row must hold `c0 + 2n + 2` values, `v` `15·xi_stride + n`.
    #[target_feature(enable = "avx512f")]
    unsafe fn transform_input(rows: [&[f32]; 4], c0: usize, n: usize, v: &mut [f32], xi_stride: usize) {
        assert!(
            rows.iter().all(|r| r.len() >= c0 + 2 * n + 2) && v.len() >= 15 * xi_stride + n,
            "Winograd input transform bounds"
        );
        let (even, odd) = deinterleave_indices();
        for t in (0..n).step_by(LANES) {
            // Columns 2t + {0, 1, 2, 3} of each row as four vectors over the 16 tiles.
            let cols = rows.map(|r| {
                // SAFETY: c0 + 2t + 34 ≤ the row's length (checked above), so p is inside the row.
                let p = unsafe { r.as_ptr().add(c0 + 2 * t) };
                // SAFETY: p + 34 ≤ the row's end (checked above).
                let (a, b, a2, b2) = unsafe {
                    (
                        _mm512_loadu_ps(p),
                        _mm512_loadu_ps(p.add(LANES)),
                        _mm512_loadu_ps(p.add(2)),
                        _mm512_loadu_ps(p.add(2 + LANES)),
                    )
                };
                [
                    _mm512_permutex2var_ps(a, even, b),
                    _mm512_permutex2var_ps(a, odd, b),
                    _mm512_permutex2var_ps(a2, even, b2),
                    _mm512_permutex2var_ps(a2, odd, b2),
                ]
            });
            // SAFETY: AVX-512F (this function's contract).
            let frequencies = unsafe { input_transform(cols) };
            for (xi, value) in frequencies.into_iter().enumerate() {
                // SAFETY: ξ·xi_stride + t + 16 ≤ v.len() (checked above).
                unsafe { _mm512_storeu_ps(v.as_mut_ptr().add(xi * xi_stride + t), value) };
            }
        }
    }

    /// `m[ξ][co][t] = Σ_ci u[ξ][co][ci] · v[ξ][ci][t]` for the 8 channels of block `b` and the
    /// chunk's `n ∈ {16, 32, 48}` tiles (frequency ξ at `v[ξ·v_stride..]`), every ξ: a
    /// `M_XI_STRIDE`-strided buffer that stays in L1 for the inverse transform.
    ///
    /// # Safety
    /// AVX-512F; `v` must hold `15·v_stride + (cin − 1)·CHUNK_TILES + 48` values.
    #[target_feature(enable = "avx512f")]
    unsafe fn products(filters: &Filters, b: usize, v: &[f32], v_stride: usize, m: &mut [f32], n: usize) {
        let (cin, blocks) = (filters.cin, filters.blocks());
        assert!(
            v.len() >= 15 * v_stride + (cin - 1) * CHUNK_TILES + TILE_BLOCK
                && m.len() >= XI * M_XI_STRIDE
                && b < blocks,
            "Winograd product bounds"
        );
        for xi in 0..XI {
            let u = &filters.u[(xi * blocks + b) * cin * CO_BLOCK..][..cin * CO_BLOCK];
            let (v, m) = (v[xi * v_stride..].as_ptr(), m[xi * M_XI_STRIDE..].as_mut_ptr());
            // SAFETY: v holds cin rows of 48 values CHUNK_TILES apart from ξ·v_stride, m 8 rows of
            // 48 from ξ·M_XI_STRIDE (checked above).
            unsafe {
                match n {
                    48 => register_block::<3>(u, v, cin, m),
                    32 => register_block::<2>(u, v, cin, m),
                    16 => register_block::<1>(u, v, cin, m),
                    _ => unreachable!("chunks are whole vectors of tiles, at most three"),
                }
            }
        }
    }

    /// `Aᵀ M A` for the `n` tiles of one output channel (frequency ξ at `m[ξ·xi_stride..]`): the
    /// two outputs of tile t in each row go to columns 2t and 2t + 1 of `row0` and `row1`.
    ///
    /// # Safety
    /// AVX-512F; `m` must hold `15·xi_stride + n` values, the rows `2n`.
    #[target_feature(enable = "avx512f")]
    unsafe fn transform_output(m: &[f32], xi_stride: usize, n: usize, row0: &mut [f32], row1: &mut [f32]) {
        assert!(
            m.len() >= 15 * xi_stride + n && row0.len() >= 2 * n && row1.len() >= 2 * n,
            "Winograd output transform bounds"
        );
        let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
        let hi = _mm512_add_epi32(lo, _mm512_set1_epi32(8));
        for t in (0..n).step_by(LANES) {
            // SAFETY: ξ·xi_stride + t + 16 ≤ m.len() (checked above).
            let f: [__m512; XI] =
                std::array::from_fn(|xi| unsafe { _mm512_loadu_ps(m.as_ptr().add(xi * xi_stride + t)) });
            // SAFETY: AVX-512F (this function's contract).
            let y = unsafe { output_transform(&f) };
            for ([y0, y1], row) in y.into_iter().zip([&mut *row0, &mut *row1]) {
                // SAFETY: columns 2t .. 2t + 32 ≤ 2n ≤ row.len() (checked above).
                unsafe {
                    _mm512_storeu_ps(row.as_mut_ptr().add(2 * t), _mm512_permutex2var_ps(y0, lo, y1));
                    _mm512_storeu_ps(row.as_mut_ptr().add(2 * t + LANES), _mm512_permutex2var_ps(y0, hi, y1));
                }
            }
        }
    }
}

/// Lane indices picking the even (`0, 2, …, 30`) and odd elements of two concatenated vectors.
#[target_feature(enable = "avx512f")]
fn deinterleave_indices() -> (__m512i, __m512i) {
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    (even, _mm512_add_epi32(even, _mm512_set1_epi32(1)))
}

/// 8 output channels × `16·VECS` tiles of one frequency: input rows `CHUNK_TILES` apart,
/// output rows `TILE_BLOCK` apart.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn register_block<const VECS: usize>(u: &[f32], v: *const f32, cin: usize, m: *mut f32) {
    let mut acc = [[_mm512_setzero_ps(); VECS]; CO_BLOCK];
    for (ci, u) in u.chunks_exact(CO_BLOCK).take(cin).enumerate() {
        // SAFETY: row ci of v, 16·VECS values (the caller's contract).
        let x: [__m512; VECS] =
            std::array::from_fn(|k| unsafe { _mm512_loadu_ps(v.add(ci * CHUNK_TILES + k * LANES)) });
        for (acc, &w) in acc.iter_mut().zip(u) {
            let w = _mm512_set1_ps(w);
            for (a, &x) in acc.iter_mut().zip(&x) {
                *a = _mm512_fmadd_ps(x, w, *a);
            }
        }
    }
    for (co, acc) in acc.iter().enumerate() {
        for (k, &a) in acc.iter().enumerate() {
            // SAFETY: row co of the block, 16·VECS ≤ 48 values (the caller's contract).
            unsafe { _mm512_storeu_ps(m.add(co * TILE_BLOCK + k * LANES), a) };
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::conv::{ConvShape, Planes, reference};
    use crate::testing::noise;

    #[test]
    fn same_convolution_matches_the_naive_one_on_random_shapes() {
        if !available() {
            eprintln!("skipped: no AVX-512 (x86_64::avx2::winograd runs this convolution at avx2)");
            return;
        }
        // Batch > 1, odd and even heights, one-pixel and one-row images, widths past a strip
        // and past a strip plus one column.
        for (seed, (batch, cin, cout, h, w)) in
            [(2, 4, 8, 5, 7), (1, 16, 16, 33, 479), (1, 3, 9, 1, 1), (3, 8, 24, 2, 957), (1, 64, 64, 12, 40)]
                .into_iter()
                .enumerate()
        {
            let seed = 7 + seed as u64 * 10;
            let (x, weight, bias) =
                (noise(batch * cin * h * w, seed), noise(cout * cin * 9, seed + 1), noise(cout, seed + 2));
            let want = reference(&x, &weight, Some(&bias), ConvShape { batch, cin, cout, h, w, kernel: 3 });
            let got = conv2d_same(conv3x3_pair, &x, &Filters::new(&weight, cin, cout), Some(&bias), batch, h, w);
            let worst = got.iter().zip(&want).map(|(g, e)| (g - e).abs() / (1.0 + e.abs())).fold(0f32, f32::max);
            assert!(worst < 2e-5, "{batch}x{cin}->{cout} {h}x{w}: max relative |Δ| {worst}");
        }
    }

    #[test]
    fn pairs_match_the_naive_convolution_on_random_shapes() {
        if !available() {
            eprintln!("skipped: no AVX-512");
            return;
        }
        check_pairs(conv3x3_pair);
    }

    /// Every output row pair of random images against the naive direct convolution.
    pub(crate) fn check_pairs(conv3x3_pair: PairFn) {
        // Widths below, at and past one chunk of tiles and its register blocks, odd and even,
        // one column; channels past a block and below half a block.
        for (seed, (cin, cout, h, w)) in [
            (3, 5, 4, 7),
            (17, 64, 6, 96),
            (64, 16, 5, 193),
            (2, 9, 3, 1),
            (5, 3, 4, 250),
            (1, 8, 2, 63),
            (8, 12, 7, 130),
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
            assert!(worst < 2e-5, "{cin}->{cout} {h}x{w}: max relative |Δ| {worst}");
        }
    }
}
