//! bf16 products on Intel AMX tiles, for the opt-in bf16 precision; inputs rounded to bf16,
//! products summed in f32 by the tiles:
//! - [`linear`]: `y (+)= x·Wᵀ + b` (the transformer's projections, the fusion's 1×1 conv);
//! - [`conv3x3_channels_last`]: the fusion's 3×3 conv, nine shifted views of a zero-bordered
//!   bf16 grid times the taps' weights;
//! - [`weighted_values`]: the attention's value product (used by `attention_avx512.rs`).
//!
//! Layout: a weight `[n, k]` (PyTorch's `[out, in]`) is packed in the tiles' pair-interleaved
//! ("VNNI") order, one 1 KiB tile per block of 16 outputs × 32 inputs, rows of 16 output
//! columns × 2 consecutive inputs. Per block of 32 input rows, `x` is rounded into a `[32, k]`
//! bf16 buffer once and reused for every output block; 2 × 2 accumulator tiles (32 rows × 32
//! outputs) start from the bias (plus `y` when adding) and take the products over `k` in
//! steps of 32. Whole blocks are stored straight to `y` where its rows lie on cache lines,
//! the others through an f32 buffer started the same way, so results do not depend on where
//! buffers lie.
//!
//! Tiles need the OS to enable their state for the process (`arch_prctl`); [`available`]
//! asks once. The tile configuration is per thread: [`TileScope`] loads it and releases the
//! tiles when dropped. `reference` and the tests' sums are the naive twins (the same bf16
//! rounding, f64 sums).

pub mod attention;

use std::arch::asm;
use std::arch::x86_64::*;

use crate::bf16::to_bf16;
use crate::bf16::x86::round16_packed;
pub(crate) use crate::bf16::x86::{round_rows, round16};
use crate::gemm::Accumulate;
pub(crate) use crate::gemm::Aligned;
use crate::isa::{Isa, Level};

/// Rows and outputs per tile; inputs per tile step (16 pairs of bf16).
const TILE: usize = 16;
const K_STEP: usize = 32;
/// Rows per block of `x`: two tiles.
const ROWS: usize = 2 * TILE;
/// Outputs per block: two tiles.
const OUTS: usize = 2 * TILE;

/// Whether this CPU and OS run the AMX kernel (AMX-TILE, AMX-BF16, AVX-512F and AVX512-BF16,
/// which every AMX-BF16 CPU has, and the tile state granted to this process).
/// The soundness check of the safe entry points; which kernels run is the caller's `Isa`.
pub fn available() -> bool {
    Isa::detected().has(Level::Amx)
}

/// A weight `[n, k]` rounded to bf16 and packed in tiles (see the module header); outputs
/// padded to a multiple of 32 and inputs to a multiple of 32 with zeros.
#[derive(Debug, Clone)]
pub struct PackedWeight {
    n: usize,
    k: usize,
    /// tiles, output block major: tile (ob, kb) at `(ob·k_steps + kb)·512`
    data: Aligned<u16>,
}

impl PackedWeight {
    /// Packs `weight` (`[n, k]` row-major, PyTorch layout).
    pub fn new(weight: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(weight.len(), n * k, "packed weight size");
        let (blocks, steps) = (n.div_ceil(OUTS) * 2, k.div_ceil(K_STEP));
        let mut aligned = Aligned::default();
        aligned.fit(blocks * steps * TILE * K_STEP);
        let data = aligned.as_mut_slice();
        for o in 0..n {
            let (ob, col) = (o / TILE, o % TILE);
            for i in 0..k {
                let (kb, pair, half) = (i / K_STEP, (i % K_STEP) / 2, i % 2);
                data[((ob * steps + kb) * TILE + pair) * K_STEP + col * 2 + half] = to_bf16(weight[o * k + i]);
            }
        }
        Self { n, k, data: aligned }
    }

    fn k_steps(&self) -> usize {
        self.k.div_ceil(K_STEP)
    }

    fn tile(&self, output_block: usize, step: usize) -> *const u16 {
        self.data.as_slice()[(output_block * self.k_steps() + step) * TILE * K_STEP..].as_ptr()
    }
}

/// Per-thread buffers: `x` rows in bf16 and the accumulators in f32.
#[derive(Debug, Default)]
pub struct Scratch {
    rows: Aligned<u16>,
    acc: Aligned<f32>,
    /// 32 rows of the bias
    bias: Aligned<f32>,
}

/// The tile configuration: palette 1, tiles 0..8 of 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileConfig {
    fn sixteen_by_sixty_four() -> Self {
        let mut cfg = Self { palette: 1, start_row: 0, reserved: [0; 14], colsb: [0; 16], rows: [0; 16] };
        for t in 0..8 {
            cfg.colsb[t] = 64;
            cfg.rows[t] = TILE as u8;
        }
        cfg
    }
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// Whether [`linear`] takes this block of outputs (it must start on a 32-output block).
pub fn takes_outputs(outputs: &std::ops::Range<usize>) -> bool {
    outputs.start.is_multiple_of(OUTS)
}

/// The tiles configured (eight tiles of 16 rows × 64 bytes) on this thread while it
/// lives; released when dropped (a thread holding tiles makes every context switch save them).
pub struct TileScope(());

impl TileScope {
    pub fn new() -> Self {
        assert!(available(), "AMX kernel on a CPU or OS without AMX-BF16");
        let cfg = TileConfig::sixteen_by_sixty_four();
        // SAFETY: AMX is available and the configuration is a valid palette-1 layout.
        unsafe { asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly)) };
        Self(())
    }
}

impl Default for TileScope {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for TileScope {
    fn drop(&mut self) {
        // SAFETY: releases the tiles this scope configured.
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
    }
}

/// Channels of one attention head, for [`weighted_values`].
pub const HEAD_DIM: usize = 32;
/// Rows of probabilities per [`weighted_values`] call: two tiles, so that four accumulator
/// tiles hide the latency of the tile products (one accumulator's chain of products runs at
/// a third of their throughput).
pub const VALUE_ROWS: usize = 2 * TILE;

/// One head's values, `[len, 32]`, rounded to bf16 and packed in tiles: per step of 32 keys,
/// channels 0..16 then 16..32, each 16 key pairs × 16 channels × 2 keys. Keys past `len` are
/// zero.
#[derive(Debug, Default)]
pub struct PackedValues {
    data: Aligned<u16>,
    steps: usize,
    len: usize,
}

impl PackedValues {
    /// Packs rows `0..len` of `v` (32 channels each, `stride` apart).
    pub fn pack(&mut self, v: &[f32], stride: usize, len: usize) {
        assert!(len > 0 && stride >= HEAD_DIM && v.len() >= (len - 1) * stride + HEAD_DIM, "packed values shape");
        self.steps = len.div_ceil(K_STEP);
        self.len = len;
        self.data.fit(self.steps * 2 * TILE * K_STEP);
        let data = self.data.as_mut_slice();
        data[len / K_STEP * 2 * TILE * K_STEP..].fill(0);
        // SAFETY: AVX-512F and AVX512-BF16 come with AMX (`available` checks them); bounds as
        // in the loop.
        unsafe { pack_value_pairs(v, stride, len, data) };
    }

    fn tile(&self, step: usize, half: usize) -> *const u16 {
        self.data.as_slice()[(step * 2 + half) * TILE * K_STEP..].as_ptr()
    }
}

/// The tile rows of [`PackedValues`]: for keys j, j+1 and 16 channels, the 32 bf16 values
/// `v[j][c], v[j+1][c]` interleaved, which is `bf16(v[j]) | bf16(v[j+1]) << 16` per 32-bit
/// lane (a missing key j+1 past `len` gives zeros).
///
/// # Safety
/// AVX-512F and AVX512-BF16; `v` holds `len` rows of 32 at `stride`, `data` the packed
/// tiles of all steps.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pack_value_pairs(v: &[f32], stride: usize, len: usize, data: &mut [u16]) {
    assert!(data.len() >= len.div_ceil(K_STEP) * 2 * TILE * K_STEP && v.len() >= (len - 1) * stride + HEAD_DIM);
    for j in (0..len).step_by(2) {
        let (step, pair) = (j / K_STEP, (j % K_STEP) / 2);
        for half in 0..2 {
            // SAFETY: rows j (and j + 1 when < len) hold 32 channels; the store writes one
            // 64-byte tile row inside `data` (asserted).
            unsafe {
                let first = round16(_mm512_loadu_ps(v.as_ptr().add(j * stride + half * TILE)));
                let second = if j + 1 < len {
                    round16(_mm512_loadu_ps(v.as_ptr().add((j + 1) * stride + half * TILE)))
                } else {
                    _mm512_setzero_si512()
                };
                let row = _mm512_or_si512(first, _mm512_slli_epi32::<16>(second));
                _mm512_storeu_si512(data.as_mut_ptr().add(((step * 2 + half) * TILE + pair) * K_STEP).cast(), row);
            }
        }
    }
}

/// Per-thread buffers of [`weighted_values`].
#[derive(Debug, Default)]
pub struct ValueScratch {
    probs: Aligned<u16>,
    acc: Aligned<f32>,
}

/// `Σ_j probs[r·len + j] · v[j, c]` for the first `valid` of 32 rows of probabilities
/// (`[32, len]` f32, rounded to bf16 here), returned as `[32, 32]` (rows past `valid` are zero).
pub fn weighted_values<'a>(
    _tiles: &TileScope,
    probs: &[f32],
    valid: usize,
    values: &PackedValues,
    scratch: &'a mut ValueScratch,
) -> &'a [f32] {
    let (len, steps) = (values.len, values.steps);
    assert!(valid <= VALUE_ROWS && probs.len() >= valid * len, "probability rows");
    let padded = steps * K_STEP;
    scratch.probs.fit(VALUE_ROWS * padded);
    scratch.acc.fit(VALUE_ROWS * HEAD_DIM);
    // SAFETY: AVX-512F and AVX512-BF16 come with AMX (checked by `TileScope::new`); the buffer holds 16 rows
    // of `padded` values.
    unsafe { round_rows(probs, len, valid, len, VALUE_ROWS, padded, scratch.probs.as_mut_slice()) };
    let (a, a_stride) = (scratch.probs.as_slice().as_ptr(), padded * 2);
    let acc = Block { ptr: scratch.acc.as_mut_slice().as_mut_ptr(), stride: HEAD_DIM * 4 };
    // SAFETY: the tiles are configured (`_tiles`); tiles 4, 5 read rows 0..16 and 16..32 (64
    // bytes each, at byte offset 64·step < a_stride) of the rounded probabilities, tiles 6, 7
    // whole packed value tiles of step < steps; the stores write the [32, 32] f32 accumulator.
    unsafe {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
        for step in 0..steps {
            product_step(
                [a.byte_add(step * 64), a.byte_add(TILE * a_stride + step * 64)],
                a_stride,
                [values.tile(step, 0), values.tile(step, 1)],
            );
        }
        accumulators(acc, Transfer::Store);
    }
    &scratch.acc.as_slice()[..VALUE_ROWS * HEAD_DIM]
}

/// `y[r, j] (+)= Σ_i x[r, i]·W[outputs.start + j, i] + bias[j]` for `rows` rows and the
/// outputs `outputs` of `w` (see [`takes_outputs`]). `x` rows at `x_stride`, `y` rows at
/// `y_stride`. Single-threaded, on this thread's scratch buffers.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    w: &PackedWeight,
    outputs: std::ops::Range<usize>,
    bias: &[f32],
    x: &[f32],
    x_stride: usize,
    rows: usize,
    y: &mut [f32],
    y_stride: usize,
    acc: Accumulate,
) {
    SCRATCH.with(|s| linear_with(w, outputs, bias, x, x_stride, rows, y, y_stride, acc, &mut s.borrow_mut()));
}

#[allow(clippy::too_many_arguments)]
fn linear_with(
    w: &PackedWeight,
    outputs: std::ops::Range<usize>,
    bias: &[f32],
    x: &[f32],
    x_stride: usize,
    rows: usize,
    y: &mut [f32],
    y_stride: usize,
    acc: Accumulate,
    scratch: &mut Scratch,
) {
    let (k, n) = (w.k, outputs.len());
    if rows == 0 || n == 0 {
        return;
    }
    assert!(available(), "AMX kernel on a CPU or OS without AMX-BF16");
    assert!(takes_outputs(&outputs) && outputs.end <= w.n && bias.len() == n, "AMX output block");
    assert!(x_stride >= k && y_stride >= n, "AMX strides");
    assert!(x.len() >= (rows - 1) * x_stride + k && y.len() >= (rows - 1) * y_stride + n, "AMX buffers");
    let padded_k = w.k_steps() * K_STEP;
    scratch.rows.fit(ROWS * padded_k);
    scratch.acc.fit(ROWS * OUTS);
    scratch.bias.fit(ROWS * n);
    for row in scratch.bias.as_mut_slice().chunks_exact_mut(n).take(ROWS) {
        row.copy_from_slice(bias);
    }
    // SAFETY: AMX and AVX-512F are available (checked); every access is bounded by the
    // asserts above and the scratch sizes just set (see `linear_tiles`).
    unsafe { linear_tiles(w, outputs.start / TILE, n, bias, x, x_stride, rows, y, y_stride, acc, scratch) }
}

/// Where the accumulator tiles of a 32 × 32 block start from and go: `rows` f32 rows at
/// `stride` bytes (tiles 0, 1 at rows 0..16, columns 0..16 and 16..32; tiles 2, 3 at rows
/// 16..32).
#[derive(Clone, Copy)]
struct Block {
    ptr: *mut f32,
    stride: usize,
}

impl Block {
    fn tile(self, t: usize) -> *mut f32 {
        // SAFETY: callers give blocks of 32 rows × 32 columns at `stride`, so tile t's first
        // element (row 16·(t / 2), column 16·(t % 2)) lies inside the block.
        unsafe { self.ptr.byte_add((t / 2) * TILE * self.stride).add((t % 2) * TILE) }
    }
}

/// One 32 × 32 output block over all input steps: tiles start from zero or from `init`,
/// take the products of the rounded rows `a` (`a_stride` bytes per row) with output blocks
/// `block`, `block + 1` of `w`, and are stored to `out`.
///
/// # Safety
/// AMX configured as [`TileConfig::sixteen_by_sixty_four`]; `a` holds 32 rows of all steps;
/// `block + 1` is a packed block; `init` and `out` are 32 × 32 blocks of valid memory.
#[target_feature(enable = "avx512f")]
unsafe fn block_product(
    a: *const u16,
    a_stride: usize,
    w: &PackedWeight,
    block: usize,
    init: Option<Block>,
    out: Block,
) {
    // SAFETY: as documented above; tiles 4, 5 read rows 0..16 and 16..32 of `a` at byte
    // offset 64·step < a_stride, tiles 6, 7 whole packed tiles (16 rows of 64 bytes).
    unsafe {
        match init {
            None => asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem)),
            Some(c) => accumulators(c, Transfer::Load),
        }
        for step in 0..w.k_steps() {
            product_step(
                [a.byte_add(step * 64), a.byte_add(TILE * a_stride + step * 64)],
                a_stride,
                [w.tile(block, step), w.tile(block + 1, step)],
            );
        }
        accumulators(out, Transfer::Store);
    }
}

/// One step of 32 inputs of a 2 × 2 tile product: accumulators 0..4 += `a[row]` (16 rows of
/// 32 bf16 at `a_stride` bytes) · `b[col]` (packed 16 × 16 pairs), for row, col in 0..2.
///
/// # Safety
/// AMX configured; the four tiles lie in valid memory.
#[inline(always)]
unsafe fn product_step(a: [*const u16; 2], a_stride: usize, b: [*const u16; 2]) {
    // SAFETY: as documented above.
    unsafe {
        asm!(
            "tileloadd tmm4, [{a0} + {sa}]",
            "tileloadd tmm5, [{a1} + {sa}]",
            "tileloadd tmm6, [{b0} + {sb}]",
            "tileloadd tmm7, [{b1} + {sb}]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            a0 = in(reg) a[0], a1 = in(reg) a[1], b0 = in(reg) b[0], b1 = in(reg) b[1],
            sa = in(reg) a_stride, sb = in(reg) 64usize,
            options(nostack, readonly),
        );
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Transfer {
    Load,
    Store,
}

/// Loads the accumulator tiles 0..4 from, or stores them to, the 32 × 32 block `c`.
///
/// # Safety
/// AMX configured; `c` is a valid 32 × 32 block (written only when storing).
unsafe fn accumulators(c: Block, transfer: Transfer) {
    let tiles = [c.tile(0), c.tile(1), c.tile(2), c.tile(3)];
    // SAFETY: as documented above: four 16 × 16 f32 tiles at `stride` bytes per row.
    unsafe {
        match transfer {
            Transfer::Load => asm!(
                "tileloadd tmm0, [{c0} + {s}]", "tileloadd tmm1, [{c1} + {s}]",
                "tileloadd tmm2, [{c2} + {s}]", "tileloadd tmm3, [{c3} + {s}]",
                c0 = in(reg) tiles[0], c1 = in(reg) tiles[1], c2 = in(reg) tiles[2], c3 = in(reg) tiles[3],
                s = in(reg) c.stride, options(nostack, readonly),
            ),
            Transfer::Store => asm!(
                "tilestored [{c0} + {s}], tmm0", "tilestored [{c1} + {s}], tmm1",
                "tilestored [{c2} + {s}], tmm2", "tilestored [{c3} + {s}], tmm3",
                c0 = in(reg) tiles[0], c1 = in(reg) tiles[1], c2 = in(reg) tiles[2], c3 = in(reg) tiles[3],
                s = in(reg) c.stride, options(nostack),
            ),
        }
    }
}

#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn linear_tiles(
    w: &PackedWeight,
    first_block: usize,
    n: usize,
    bias: &[f32],
    x: &[f32],
    x_stride: usize,
    rows: usize,
    y: &mut [f32],
    y_stride: usize,
    acc: Accumulate,
    scratch: &mut Scratch,
) {
    let (k, steps) = (w.k, w.k_steps());
    let a_stride = steps * K_STEP * 2; // bytes per bf16 row
    // Tiles go straight to y where its rows are on cache lines.
    let y_aligned = (y.as_ptr() as usize).is_multiple_of(64) && (y_stride * 4).is_multiple_of(64);
    let _tiles = TileScope::new();
    let acc_block = Block { ptr: scratch.acc.as_mut_slice().as_mut_ptr(), stride: OUTS * 4 };
    let bias_rows = scratch.bias.as_slice().as_ptr();
    for r0 in (0..rows).step_by(ROWS) {
        let valid = ROWS.min(rows - r0);
        // SAFETY: AVX512-BF16 comes with AMX here (`available`).
        unsafe {
            round_rows(&x[r0 * x_stride..], x_stride, valid, k, ROWS, steps * K_STEP, scratch.rows.as_mut_slice())
        };
        let a = scratch.rows.as_slice().as_ptr();
        for j0 in (0..n).step_by(OUTS) {
            let block = first_block + j0 / TILE;
            let cols = OUTS.min(n - j0);
            let b = &bias[j0..j0 + cols];
            if y_aligned && valid == ROWS && cols == OUTS {
                // A whole block: the tiles start from the bias or from y (plus the bias) and
                // are stored straight to y.
                let out = Block { ptr: y[r0 * y_stride + j0..].as_mut_ptr(), stride: y_stride * 4 };
                let init = match acc {
                    // SAFETY: j0 < n, inside the first bias row.
                    Accumulate::Overwrite => Block { ptr: unsafe { bias_rows.add(j0) }.cast_mut(), stride: n * 4 },
                    Accumulate::Add => {
                        for r in 0..ROWS {
                            y[(r0 + r) * y_stride + j0..][..OUTS].iter_mut().zip(b).for_each(|(o, &b)| *o += b);
                        }
                        out
                    }
                };
                // SAFETY: rows r0..r0+32 and columns j0..j0+32 of y are inside y (asserted by
                // the caller), as are 32 rows of 32 bias values from j0 in bias_rows (n per
                // row); the tiles only read `init` (bias_rows is not written).
                unsafe { block_product(a, a_stride, w, block, Some(init), out) };
                continue;
            }
            // An edge block: through the 32 × 32 accumulator buffer, started like a whole
            // block (so that results do not depend on where y lies in memory).
            let sums = scratch.acc.as_mut_slice();
            for r in 0..ROWS {
                let row = &mut sums[r * OUTS..(r + 1) * OUTS];
                row.fill(0.0);
                if r < valid {
                    row[..cols].copy_from_slice(b);
                    if acc == Accumulate::Add {
                        row.iter_mut().zip(&y[(r0 + r) * y_stride + j0..][..cols]).for_each(|(s, &y)| *s += y);
                    }
                }
            }
            // SAFETY: the accumulator buffer holds 32 × 32 values.
            unsafe { block_product(a, a_stride, w, block, Some(acc_block), acc_block) };
            for r in 0..valid {
                y[(r0 + r) * y_stride + j0..][..cols].copy_from_slice(&scratch.acc.as_slice()[r * OUTS..][..cols]);
            }
        }
    }
}

/// A stride-1 3×3 "same" convolution's weight (`[cout, cin, 3, 3]`, cin a multiple of 32) as
/// the weight of one product over `9·cin` inputs, tap-major: input `tap·cin + ci`.
#[derive(Debug, Clone)]
pub struct PackedConv3x3 {
    weight: PackedWeight,
    cin: usize,
    cout: usize,
}

impl PackedConv3x3 {
    /// Whether the kernel takes these channel counts.
    pub fn takes(cin: usize, cout: usize) -> bool {
        cin.is_multiple_of(K_STEP) && cout > 0
    }

    pub fn new(weight: &[f32], cin: usize, cout: usize) -> Self {
        assert!(Self::takes(cin, cout) && weight.len() == cout * cin * 9, "3x3 conv weight");
        let mut by_tap = vec![0f32; weight.len()];
        for (i, &v) in weight.iter().enumerate() {
            let (co, ci, tap) = (i / (cin * 9), (i / 9) % cin, i % 9);
            by_tap[co * 9 * cin + tap * cin + ci] = v;
        }
        Self { weight: PackedWeight::new(&by_tap, cout, 9 * cin), cin, cout }
    }
}

/// A channels-last bf16 grid of `rows + 2` rows of `w + 2` pixels of `channels` (the
/// convolution's input rows with a one-row halo each side and a zero column each side), then
/// slack for the last block's taps.
#[derive(Debug, Clone, Copy)]
struct Grid {
    rows: usize,
    w: usize,
    channels: usize,
}

impl Grid {
    fn width(&self) -> usize {
        self.w + 2
    }

    fn len(&self) -> usize {
        ((self.rows + 2) * self.width() + 2 + ROWS) * self.channels
    }

    /// Offset of image column 0 of grid row `gr` (0 is the upper halo row).
    fn row_start(&self, gr: usize) -> usize {
        (gr * self.width() + 1) * self.channels
    }
}

/// A zero-filled buffer for `g` (grown as needed, kept between calls).
fn zeroed_grid(buf: &mut Aligned<u16>, g: Grid) -> &mut [u16] {
    buf.fit(g.len());
    let grid = &mut buf.as_mut_slice()[..g.len()];
    grid.fill(0);
    grid
}

/// The results of [`conv_grid`]: output pixel `r·(w+2) + x` (x < w) of row r at
/// `pixel·stride`.
#[derive(Debug, Default)]
struct ConvOutput {
    data: Aligned<f32>,
    bias: Aligned<f32>,
    stride: usize,
}

impl ConvOutput {
    fn values(&self) -> &[f32] {
        self.data.as_slice()
    }
}

/// Output pixels (of the zero-bordered grid) per task of [`conv3x3_channels_last`].
const CONV_TILE_PIXELS: usize = 2048;

/// `out = conv3x3(x) + bias` over `batch` channels-last images `[h, w, cin]` → `[h, w, cout]`
/// (zero padding): per tile of rows, the rows with a one-pixel zero border rounded to bf16,
/// then for each block of 32 consecutive grid pixels (columns past w are junk and dropped)
/// nine shifted views times the tap's weights, accumulated in the tiles. Parallel over tiles.
pub fn conv3x3_channels_last(
    w: &PackedConv3x3,
    bias: &[f32],
    x: &[f32],
    batch: usize,
    h: usize,
    width: usize,
    out: &mut [f32],
) {
    use rayon::prelude::*;

    use crate::par;
    let (cin, cout) = (w.cin, w.cout);
    assert!(available(), "AMX kernel on a CPU or OS without AMX-BF16");
    assert!(
        x.len() == batch * h * width * cin && out.len() == batch * h * width * cout && bias.len() == cout,
        "conv buffers"
    );
    let grid_w = width + 2;
    let rows_per_tile = (CONV_TILE_PIXELS / grid_w).clamp(1, h.max(1));
    let tiles: Vec<(usize, usize)> =
        (0..batch).flat_map(|n| (0..h).step_by(rows_per_tile).map(move |y| (n, y))).collect();
    let out_ptr = crate::gemm::SharedMut(out.as_mut_ptr());
    par::for_each_init("conv.amx_nhwc", tiles.par_iter(), ConvScratch::default, |scratch, &(n, y0)| {
        let rows = rows_per_tile.min(h - y0);
        let image = &x[n * h * width * cin..][..h * width * cin];
        // SAFETY: AMX checked above; the tile writes output rows y0..y0+rows of image n,
        // which no other tile writes.
        unsafe {
            let dst =
                std::slice::from_raw_parts_mut(out_ptr.get().add((n * h + y0) * width * cout), rows * width * cout);
            conv_tile(w, bias, image, h, width, y0, rows, scratch, dst);
        }
    });
}

/// Per-thread buffers of [`conv3x3_channels_last`].
#[derive(Debug, Default)]
struct ConvScratch {
    grid: Aligned<u16>,
    output: ConvOutput,
}

/// One tile of [`conv3x3_channels_last`]: output rows `y0..y0+rows` of `image` into `dst`.
///
/// # Safety
/// AMX available.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn conv_tile(
    w: &PackedConv3x3,
    bias: &[f32],
    image: &[f32],
    h: usize,
    width: usize,
    y0: usize,
    rows: usize,
    scratch: &mut ConvScratch,
    dst: &mut [f32],
) {
    let (cin, cout) = (w.cin, w.cout);
    let g = Grid { rows, w: width, channels: cin };
    let grid = zeroed_grid(&mut scratch.grid, g);
    for gr in 0..rows + 2 {
        let Some(sy) = (y0 + gr).checked_sub(1).filter(|&sy| sy < h) else { continue };
        let src = &image[sy * width * cin..][..width * cin];
        let at = g.row_start(gr);
        for (chunk, out) in src.chunks_exact(16).zip(grid[at..at + width * cin].chunks_exact_mut(16)) {
            // SAFETY: 16 values each side (cin is a multiple of 32).
            unsafe { _mm256_storeu_si256(out.as_mut_ptr().cast(), round16_packed(_mm512_loadu_ps(chunk.as_ptr()))) };
        }
    }
    conv_grid(w, bias, g, scratch.grid.as_slice(), &mut scratch.output);
    let (output, stride) = (scratch.output.values(), scratch.output.stride);
    for r in 0..rows {
        for x in 0..width {
            let px = r * g.width() + x;
            dst[(r * width + x) * cout..][..cout].copy_from_slice(&output[px * stride..][..cout]);
        }
    }
}

/// The 3×3 convolution plus `bias` of grid `g` (`input`, laid out as [`Grid`] with the
/// weight's input channels) for its `g.rows` output rows, into `out`: for each block of
/// 32 consecutive grid pixels (the two border columns give junk outputs), nine shifted views
/// times the tap's weights, accumulated in the tiles from the bias.
fn conv_grid(w: &PackedConv3x3, bias: &[f32], g: Grid, input: &[u16], out: &mut ConvOutput) {
    let (cin, cout) = (w.cin, w.cout);
    assert!(g.channels == cin && input.len() >= g.len() && bias.len() == cout, "conv grid");
    let pixels = g.rows * g.width();
    let blocks = pixels.div_ceil(ROWS);
    let padded_cout = cout.next_multiple_of(OUTS);
    out.stride = padded_cout;
    out.data.fit(blocks * ROWS * padded_cout);
    out.bias.fit(ROWS * padded_cout);
    for row in out.bias.as_mut_slice().chunks_exact_mut(padded_cout).take(ROWS) {
        row[..cout].copy_from_slice(bias);
        row[cout..].fill(0.0);
    }
    let (a, a_stride) = (input.as_ptr(), cin * 2);
    let steps_per_tap = cin / K_STEP;
    let data = out.data.as_mut_slice().as_mut_ptr();
    let bias_rows = out.bias.as_slice().as_ptr();
    let _tiles = TileScope::new();
    for block in 0..blocks {
        for ob in (0..padded_cout).step_by(OUTS) {
            let init = Block { ptr: bias_rows.wrapping_add(ob).cast_mut(), stride: padded_cout * 4 };
            let c = Block { ptr: data.wrapping_add(block * ROWS * padded_cout + ob), stride: padded_cout * 4 };
            // SAFETY: tiles configured; A rows are grid pixels block·32 + tap offset + 0..32
            // (< the grid's pixels by its slack), 64 bytes from channel 32·kb; B tiles are
            // packed output blocks ob/16, ob/16 + 1; init and c are 32 × 32 blocks of the bias
            // rows and of the output buffer (32·blocks rows of padded_cout).
            unsafe {
                accumulators(init, Transfer::Load);
                for step in 0..9 * steps_per_tap {
                    let (tap, kb) = (step / steps_per_tap, step % steps_per_tap);
                    let first = block * ROWS + (tap / 3) * g.width() + tap % 3;
                    let a0 = a.byte_add(first * a_stride + kb * 64);
                    product_step(
                        [a0, a0.byte_add(TILE * a_stride)],
                        a_stride,
                        [w.weight.tile(ob / TILE, step), w.weight.tile(ob / TILE + 1, step)],
                    );
                }
                accumulators(c, Transfer::Store);
            }
        }
    }
}

/// Naive twin of [`linear`] (Overwrite): the same bf16 rounding of `x` and `W`, sums in f64.
pub fn reference(weight: &[f32], bias: &[f32], n: usize, k: usize, x: &[f32], rows: usize) -> Vec<f32> {
    let round = |v: f32| crate::bf16::round(v) as f64;
    let mut y = vec![0f32; rows * n];
    for r in 0..rows {
        for o in 0..n {
            let dot: f64 = (0..k).map(|i| round(x[r * k + i]) * round(weight[o * k + i])).sum();
            y[r * n + o] = (dot + bias[o] as f64) as f32;
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    /// A zeroed-then-`fill` slice of `len` values starting `offset` floats past a cache line.
    fn placed(storage: &mut Vec<f32>, len: usize, offset: usize, fill: &[f32]) -> std::ops::Range<usize> {
        storage.clear();
        storage.resize(len + 32, f32::NAN);
        let start = (16 - (storage.as_ptr() as usize % 64) / 4) % 16 + offset;
        storage[start..start + len].copy_from_slice(fill);
        start..start + len
    }

    #[test]
    fn amx_3x3_conv_matches_naive_reference() {
        if !available() {
            eprintln!("skipped: no AMX-BF16 on this CPU or OS");
            return;
        }
        let round = |v: f32| crate::bf16::round(v) as f64;
        // (batch, h, w, cin, cout): the fusion's 128 → 128 on a narrow plane, and edges (one
        // row, outputs of a partial block, several tiles of rows)
        for (seed, (batch, h, w, cin, cout)) in
            [(1, 5, 7, 128, 128), (2, 1, 3, 32, 40), (1, 9, 300, 32, 32)].into_iter().enumerate()
        {
            let seed = seed as u64;
            let (x, weight, bias) =
                (noise(batch * h * w * cin, 70 + seed), noise(cout * cin * 9, 80 + seed), noise(cout, 90 + seed));
            let packed = PackedConv3x3::new(&weight, cin, cout);
            let mut got = vec![f32::NAN; batch * h * w * cout];
            conv3x3_channels_last(&packed, &bias, &x, batch, h, w, &mut got);
            for n in 0..batch {
                for y in 0..h {
                    for px in 0..w {
                        for co in 0..cout {
                            let mut want = bias[co] as f64;
                            for tap in 0..9 {
                                let (sy, sx) = ((y + tap / 3) as isize - 1, (px + tap % 3) as isize - 1);
                                if sy < 0 || sx < 0 || sy >= h as isize || sx >= w as isize {
                                    continue;
                                }
                                let at = ((n * h + sy as usize) * w + sx as usize) * cin;
                                want += (0..cin)
                                    .map(|ci| round(x[at + ci]) * round(weight[(co * cin + ci) * 9 + tap]))
                                    .sum::<f64>();
                            }
                            let g = got[((n * h + y) * w + px) * cout + co] as f64;
                            assert!(
                                (g - want).abs() <= 1e-4 * (1.0 + want.abs()),
                                "{batch}x{h}x{w} {cin}->{cout} at ({n},{y},{px},{co}): {g} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn amx_weighted_values_match_naive_sums() {
        if !available() {
            eprintln!("skipped: no AMX-BF16 on this CPU or OS");
            return;
        }
        let round = |v: f32| crate::bf16::round(v) as f64;
        let (mut values, mut scratch) = (PackedValues::default(), ValueScratch::default());
        // lengths below, at and across the 32-key steps; strided value rows; partial row blocks
        for (seed, (len, stride, valid)) in
            [(1, 32, 1), (31, 40, 16), (32, 32, 9), (311, 96, 16), (70, 32, 3)].into_iter().enumerate()
        {
            let seed = seed as u64;
            let v = noise(len * stride, 50 + seed);
            let probs: Vec<f32> = noise(VALUE_ROWS * len, 60 + seed).iter().map(|x| x.abs()).collect();
            values.pack(&v, stride, len);
            let tiles = TileScope::new();
            let got = weighted_values(&tiles, &probs, valid, &values, &mut scratch).to_vec();
            drop(tiles);
            for r in 0..VALUE_ROWS {
                for c in 0..HEAD_DIM {
                    let want = if r < valid {
                        (0..len).map(|j| round(probs[r * len + j]) * round(v[j * stride + c])).sum::<f64>()
                    } else {
                        0.0
                    };
                    let g = got[r * HEAD_DIM + c] as f64;
                    assert!(
                        (g - want).abs() <= 1e-4 * (1.0 + want.abs()),
                        "len {len} row {r} channel {c}: {g} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn amx_products_match_naive_reference_on_random_shapes() {
        if !available() {
            eprintln!("skipped: no AMX-BF16 on this CPU or OS");
            return;
        }
        // (rows, outputs, inputs): the projections' 128→384 and 128→128, and edges (rows not a
        // multiple of 32, outputs of a partial block, inputs not a multiple of 32).
        let shapes = [(2048, 384, 128), (37, 128, 128), (1, 32, 32), (50, 70, 45), (33, 96, 256), (64, 64, 128)];
        let close = |g: f32, w: f32| (g - w).abs() <= 1e-4 * (1.0 + w.abs());
        let mut storage = Vec::new();
        for (seed, (rows, n, k)) in shapes.into_iter().enumerate() {
            let seed = seed as u64;
            let (weight, bias, x) = (noise(n * k, seed), noise(n, 10 + seed), noise(rows * k, 20 + seed));
            let want = reference(&weight, &bias, n, k, &x, rows);
            let packed = PackedWeight::new(&weight, n, k);
            // y on a cache line (whole blocks go straight to y) and off one (all through the
            // accumulator buffer): the same bits either way.
            let mut results = Vec::new();
            for offset in [0, 3] {
                let at = placed(&mut storage, rows * n, offset, &vec![f32::NAN; rows * n]);
                linear(&packed, 0..n, &bias, &x, k, rows, &mut storage[at.clone()], n, Accumulate::Overwrite);
                results.push(storage[at].to_vec());
            }
            assert!(
                results[0].iter().zip(&results[1]).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{rows}x{n}x{k}: placement changed the result"
            );
            for (g, w) in results[0].iter().zip(&want) {
                assert!(close(*g, *w), "{rows}x{n}x{k}: {g} vs {w}");
            }
            // A later output block, accumulated into a strided destination (16 columns past
            // the block, untouched; rows on cache lines when n is a multiple of 16).
            if n > OUTS {
                let (start, width, stride) = (OUTS, n - OUTS, n - OUTS + 16);
                let before = noise(rows * stride, 30 + seed);
                let mut results = Vec::new();
                for offset in [0, 5] {
                    let at = placed(&mut storage, rows * stride, offset, &before);
                    linear(
                        &packed,
                        start..n,
                        &bias[start..],
                        &x,
                        k,
                        rows,
                        &mut storage[at.clone()],
                        stride,
                        Accumulate::Add,
                    );
                    results.push(storage[at].to_vec());
                }
                assert!(
                    results[0].iter().zip(&results[1]).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{rows}x{n}x{k}: placement changed the sum"
                );
                for r in 0..rows {
                    for j in 0..stride {
                        let (g, b) = (results[0][r * stride + j], before[r * stride + j]);
                        let w = if j < width { b + want[r * n + start + j] } else { b };
                        assert!(close(g, w), "{rows}x{n}x{k} block at {start}: {g} vs {w}");
                    }
                }
            }
        }
    }
}
