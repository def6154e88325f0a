//! Host convolution for the stride-1, "same"-padded k×k convolutions (k = 1 or 3): the 1×1s,
//! the 3×3s that the Winograd kernels ([`winograd`], [`winograd_nhwc`]) do not take (fewer than
//! 8 outputs, or at the portable level), and the portable context adjustment path.
//!
//! Output rows are cut into tiles of about `TILE_COLUMNS` pixels; each tile builds its own
//! small im2col patch (so memory stays bounded at any resolution — a whole-image im2col of the
//! 64-channel adjustment conv at KITTI size would be ~1 GB) and multiplies it by the weights
//! with the `gemm` crate straight into the output planes. Tiles run in parallel. At the `avx2`
//! level and above, and at `neon`, the 3×3 tiles instead copy their rows into zero-bordered planes
//! (`PaddedShape`) and run the direct kernel of [`direct`] (one driver; its levels' halves in
//! `x86_64/{avx512,avx2}/conv.rs` and `aarch64/neon/conv.rs`, all on the same packing and tile).
//! The strided and channels-last variants live here too.
//! `reference` is the naive twin the tests compare against.

pub mod bf16;
pub mod direct;
pub mod layer;
pub mod residual;
pub mod transposed;
pub mod winograd;
pub mod winograd_nhwc;

use rayon::prelude::*;

use crate::par;

#[cfg(target_arch = "aarch64")]
use crate::aarch64::neon::conv::Neon as DirectNeon;
use crate::buffers;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use crate::conv::direct as conv_direct;
use crate::gemm::{Accumulate, Operand, SharedMut, matmul, matmul_to_ptr};
use crate::isa::Isa;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use crate::isa::Level;
#[cfg(target_arch = "x86_64")]
use crate::x86_64::{avx2::conv::Avx2 as DirectAvx2, avx512::conv::Avx512 as DirectAvx512};

/// Pixels per tile: patch of `cin·k²` × this many floats per thread.
const TILE_COLUMNS: usize = 1024;

/// Geometry of one convolution over an NCHW batch.
#[derive(Debug, Clone, Copy)]
pub struct ConvShape {
    pub batch: usize,
    pub cin: usize,
    pub cout: usize,
    pub h: usize,
    pub w: usize,
    pub kernel: usize,
}

/// The input channels of one image: a contiguous `[cin, h, w]` buffer, or separate `[h, w]`
/// planes (a concatenation that is never built).
#[derive(Debug, Clone, Copy)]
pub enum Planes<'a> {
    Image(&'a [f32]),
    Split(&'a [&'a [f32]]),
}

impl Planes<'_> {
    fn count(&self, hw: usize) -> usize {
        match self {
            Planes::Image(x) => x.len() / hw,
            Planes::Split(p) => p.len(),
        }
    }

    pub(crate) fn plane(&self, ci: usize, hw: usize) -> &[f32] {
        match self {
            Planes::Image(x) => &x[ci * hw..(ci + 1) * hw],
            Planes::Split(p) => p[ci],
        }
    }
}

/// Fills `patch` with the k row-shifted copies of each input channel for output rows
/// `y0..y0+rows`, zero-padded to `w + 2·(k/2)` columns: row `(ci·k + ky)` of the patch
/// (`rows · padded_w` values) is input rows `y0+ky−pad ..` of channel ci. Tap (ky, kx) of
/// output pixel (r, x) is then element `r·padded_w + x + kx` of patch row (ci·k + ky), so the
/// kx shifts need no copies of their own: a third of a full im2col.
fn row_patch(planes: Planes, s: ConvShape, y0: usize, rows: usize, patch: &mut [f32]) {
    let (h, w, k) = (s.h, s.w, s.kernel);
    let pad = k / 2;
    let padded_w = w + 2 * pad;
    let len = rows * padded_w;
    for ci in 0..s.cin {
        let plane = planes.plane(ci, h * w);
        for ky in 0..k {
            let dst = &mut patch[(ci * k + ky) * len..][..len];
            for (r, out_row) in dst.chunks_mut(padded_w).enumerate() {
                let sy = (y0 + r + ky) as isize - pad as isize;
                if sy < 0 || sy >= h as isize {
                    out_row.fill(0.0);
                    continue;
                }
                out_row[..pad].fill(0.0);
                out_row[pad + w..].fill(0.0);
                out_row[pad..pad + w].copy_from_slice(&plane[sy as usize * w..(sy as usize + 1) * w]);
            }
        }
    }
}

/// Output rows `y0..y0+rows` of every output channel of one image:
/// `dst[co·dst_plane + r·w + x] = conv + bias`.
///
/// # Safety
/// `dst` must be valid for writes of `cout` planes of `rows·w` values at `dst_plane` apart,
/// not touched by anyone else meanwhile.
#[allow(clippy::too_many_arguments)]
pub unsafe fn conv_rows(
    isa: Isa,
    planes: Planes,
    weight: &[f32],
    bias: Option<&[f32]>,
    s: ConvShape,
    y0: usize,
    rows: usize,
    scratch: &mut ConvScratch,
    dst: *mut f32,
    dst_plane: usize,
) {
    // SAFETY: forwarded contract.
    unsafe {
        conv_rows_using(isa, Method::best(isa, s.kernel), planes, weight, bias, s, y0, rows, scratch, dst, dst_plane)
    }
}

/// Per-thread scratch of [`conv_rows`], reused across tiles.
#[derive(Debug, Default)]
pub struct ConvScratch {
    patch: Vec<f32>,
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    direct: DirectScratch,
}

/// Which code computes the k×k (k > 1) tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Method {
    /// k GEMMs over a row patch (any CPU, any k).
    Gemm,
    /// The direct 3×3 kernel of the level ([`direct`]: `avx512`, `avx2`, `neon`).
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    Direct,
}

impl Method {
    fn best(isa: Isa, kernel: usize) -> Self {
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        if kernel == 3 && (isa.has(Level::Avx2) || isa.has(Level::Neon)) {
            return Method::Direct;
        }
        let _ = (isa, kernel);
        Method::Gemm
    }

    /// Every method this CPU can run for a k×k kernel (for the tests).
    #[cfg(test)]
    fn all(isa: Isa, kernel: usize) -> Vec<Self> {
        let mut methods = vec![Method::Gemm];
        if Method::best(isa, kernel) != Method::Gemm {
            methods.push(Method::best(isa, kernel));
        }
        methods
    }
}

/// [`conv_rows`] with the tile method chosen by the caller.
///
/// # Safety
/// As [`conv_rows`].
#[allow(clippy::too_many_arguments)]
unsafe fn conv_rows_using(
    isa: Isa,
    method: Method,
    planes: Planes,
    weight: &[f32],
    bias: Option<&[f32]>,
    s: ConvShape,
    y0: usize,
    rows: usize,
    scratch: &mut ConvScratch,
    dst: *mut f32,
    dst_plane: usize,
) {
    let (w, hw, kk) = (s.w, s.h * s.w, s.cin * s.kernel * s.kernel);
    assert!(
        planes.count(hw) == s.cin && (0..s.cin).all(|c| planes.plane(c, hw).len() == hw) && y0 + rows <= s.h,
        "conv tile inputs"
    );
    assert_eq!(weight.len(), s.cout * kk, "conv weight size");
    // Elsewhere the direct kernel does not exist and `best` never picks it.
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    let _ = (isa, method);
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    if method == Method::Direct && s.kernel == 3 {
        // SAFETY: forwarded contract; Direct is only chosen where the CPU runs it.
        return unsafe {
            conv_rows_direct(isa, planes, weight, bias, s, y0, rows, &mut scratch.direct, dst, dst_plane)
        };
    }
    let patch = &mut scratch.patch;
    for co in 0..s.cout {
        // SAFETY: plane co of the destination, valid by the caller's contract.
        let plane = unsafe { std::slice::from_raw_parts_mut(dst.add(co * dst_plane), rows * w) };
        plane.fill(bias.map_or(0.0, |b| b[co]));
    }
    // Chunks of about TILE_COLUMNS pixels keep each patch in cache.
    let chunk = (TILE_COLUMNS / w).max(1);
    for r0 in (0..rows).step_by(chunk) {
        let n = chunk.min(rows - r0);
        if s.kernel == 1 {
            let cols = n * w;
            let rhs = match planes {
                // A 1×1 conv of a contiguous image reads the input rows in place: plane stride hw.
                Planes::Image(x) => Operand::strided(&x[(y0 + r0) * w..], hw, 1),
                Planes::Split(_) => {
                    patch.resize(s.cin * cols, 0.0);
                    row_patch(planes, s, y0 + r0, n, patch);
                    Operand::rows(patch, cols)
                }
            };
            // SAFETY: lhs is the [cout, cin] weight; rhs is the [cin, cols] patch or input rows
            // (inside the image); dst columns r0·w.. of each plane, valid as above.
            unsafe {
                matmul_to_ptr(
                    isa,
                    s.cout,
                    cols,
                    kk,
                    dst.add(r0 * w),
                    dst_plane,
                    Operand::rows(weight, kk),
                    rhs,
                    Accumulate::Add,
                )
            };
        } else {
            // SAFETY: rows r0..r0 + n of the destination, valid by the caller's contract.
            unsafe { conv_rows_shifted(isa, planes, weight, s, y0 + r0, n, patch, dst.add(r0 * w), dst_plane) };
        }
    }
}

/// The k×k (k > 1) part of [`conv_rows`]: k GEMMs, one per kx, over a row patch, into a
/// padded-width tile, then added to the destination's valid columns.
///
/// # Safety
/// As [`conv_rows`] for `rows` rows.
#[allow(clippy::too_many_arguments)]
unsafe fn conv_rows_shifted(
    isa: Isa,
    planes: Planes,
    weight: &[f32],
    s: ConvShape,
    y0: usize,
    rows: usize,
    patch: &mut Vec<f32>,
    dst: *mut f32,
    dst_plane: usize,
) {
    let (w, k, pad) = (s.w, s.kernel, s.kernel / 2);
    let padded_w = w + 2 * pad;
    let len = rows * padded_w;
    // The last 2·pad (junk) columns of the last row are not computed, so that tap kx of every
    // computed column stays inside its patch row.
    let cols = len - 2 * pad;
    let patch_len = s.cin * k * len;
    patch.resize(patch_len + s.cout * len, 0.0);
    let (rows_buf, tile) = patch.split_at_mut(patch_len);
    row_patch(planes, s, y0, rows, rows_buf);
    for kx in 0..k {
        // weight[co, ci, ky, kx] as a [cout, cin·k] matrix: row stride cin·k², column stride k
        let lhs = Operand::strided(&weight[kx..], s.cin * k * k, k);
        let rhs = Operand::rows(&rows_buf[kx..], len);
        let acc = if kx == 0 { Accumulate::Overwrite } else { Accumulate::Add };
        // The tile is [cout, len]; lhs reads weight[co·cin·k² + m·k + kx], rhs row m of the
        // patch at columns kx..kx+cols ≤ len.
        matmul(isa, s.cout, cols, s.cin * k, tile, len, lhs, rhs, acc);
    }
    for co in 0..s.cout {
        // SAFETY: plane co of the destination, rows·w values, valid by the caller's contract.
        let out = unsafe { std::slice::from_raw_parts_mut(dst.add(co * dst_plane), rows * w) };
        for (o, t) in out.chunks_mut(w).zip(tile[co * len..].chunks(padded_w)) {
            o.iter_mut().zip(t).for_each(|(o, t)| *o += t);
        }
    }
}

/// Output pixels per chunk of the direct 3×3 path (whole rows, at least one).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
const DIRECT_TILE_PIXELS: usize = 2048;

/// Geometry of the direct 3×3 kernel's input: `channels` planes of `rows + 2` rows, `w + 2`
/// wide, zero on the border, then the slack the kernel reads past the last plane. Value
/// (c, r, x) of the image (r < rows, x < w) sits at [`PaddedShape::index`].
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[derive(Debug, Clone, Copy)]
struct PaddedShape {
    channels: usize,
    rows: usize,
    w: usize,
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl PaddedShape {
    fn width(&self) -> usize {
        self.w + 2
    }

    fn plane_len(&self) -> usize {
        (self.rows + 2) * self.width() + 2
    }

    /// Buffer length, slack included (every chunk's pixel count rounds up to a register block).
    fn buffer_len(&self) -> usize {
        conv_direct::Tile::required_len(self.channels, self.plane_len(), self.width(), self.rows * self.width())
            + conv_direct::PX_BLOCK
    }

    fn index(&self, c: usize, r: usize, x: usize) -> usize {
        c * self.plane_len() + (r + 1) * self.width() + x + 1
    }

    /// Zeroes everything of `buf` (at least [`Self::buffer_len`] long) but the `w` image values
    /// of each row: the borders, the gaps between rows and the slack. Cheaper than zeroing the
    /// whole buffer when every image row is written next.
    fn zero_border(&self, buf: &mut [f32]) {
        let w = self.w;
        let buf = &mut buf[..self.buffer_len()];
        let mut start = 0;
        for c in 0..self.channels {
            for r in 0..self.rows {
                let at = self.index(c, r, 0);
                buf[start..at].fill(0.0);
                start = at + w;
            }
        }
        buf[start..].fill(0.0);
    }

    /// Scratch length [`conv3x3_padded`] needs for `cout` outputs.
    fn tile_len(&self, cout: usize) -> usize {
        let chunk = (DIRECT_TILE_PIXELS / self.width()).clamp(1, self.rows.max(1));
        conv_direct::blocks(cout)
            * conv_direct::CO_BLOCK
            * (chunk * self.width()).next_multiple_of(conv_direct::PX_BLOCK)
    }
}

/// Fills `buf` (laid out as `shape`, `w` wide) from `planes` (`[h, w]` each): row r of the
/// shape is image row `first + r − 1`; rows outside the image and the border stay zero.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
fn fill_padded(planes: Planes, h: usize, first: usize, shape: PaddedShape, buf: &mut Vec<f32>) {
    let w = shape.w;
    buf.resize(shape.buffer_len(), 0.0);
    shape.zero_border(buf);
    for ci in 0..shape.channels {
        let plane = planes.plane(ci, h * w);
        for r in 0..shape.rows {
            let at = shape.index(ci, r, 0);
            match (first + r).checked_sub(1).filter(|&sy| sy < h) {
                Some(sy) => buf[at..at + w].copy_from_slice(&plane[sy * w..][..w]),
                None => buf[at..at + w].fill(0.0),
            }
        }
    }
}

/// PyTorch `[cout, cin, 3, 3]` weights in the direct kernel's packed layout, into `packed`.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
fn pack_3x3(weight: &[f32], cin: usize, cout: usize, packed: &mut Vec<f32>) {
    packed.resize(conv_direct::blocks(cout) * cin * 9 * conv_direct::CO_BLOCK, 0.0);
    conv_direct::pack_weights(weight, cin, cout, packed);
}

/// Output rows `r0..r0+rows` of the 3×3 "same" convolution of `input` (laid out as `shape`,
/// whose zero border is the padding) with weights from [`pack_3x3`]: `emit(co, r, values)`
/// gets the `w` values of output row r of channel co, without bias. `tile` is scratch.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[allow(clippy::too_many_arguments)]
fn conv3x3_padded(
    isa: Isa,
    input: &[f32],
    shape: PaddedShape,
    packed: &[f32],
    cout: usize,
    r0: usize,
    rows: usize,
    tile: &mut Vec<f32>,
    mut emit: impl FnMut(usize, usize, &[f32]),
) {
    use conv_direct::{PX_BLOCK, Tile, conv3x3_on};
    // The level's half of the one driver (same packing, tile and rounding at every level).
    let kernel: unsafe fn(Tile, &[f32], usize, *mut f32, usize);
    #[cfg(target_arch = "x86_64")]
    {
        kernel = match (isa.has(Level::Avx512), isa.has(Level::Avx2)) {
            (true, _) => conv3x3_on::<DirectAvx512>,
            (false, true) => conv3x3_on::<DirectAvx2>,
            (false, false) => panic!("direct 3x3 kernel below the avx2 level"),
        };
    }
    #[cfg(target_arch = "aarch64")]
    {
        kernel = match isa.has(Level::Neon) {
            true => conv3x3_on::<DirectNeon>,
            false => panic!("direct 3x3 kernel below the neon level"),
        };
    }
    assert!(input.len() >= shape.buffer_len() && r0 + rows <= shape.rows, "padded conv input");
    assert_eq!(
        packed.len(),
        conv_direct::blocks(cout) * shape.channels * 9 * conv_direct::CO_BLOCK,
        "packed 3x3 weights"
    );
    let (width, w) = (shape.width(), shape.w);
    tile.resize(shape.tile_len(cout), 0.0);
    let chunk = (DIRECT_TILE_PIXELS / width).max(1);
    for c0 in (r0..r0 + rows).step_by(chunk) {
        let n = chunk.min(r0 + rows - c0);
        // Outputs on the padded grid: row r, column x < w is output (c0 + r, x); it reads padded
        // rows c0 + r .. c0 + r + 2, so the tile starts at padded row c0.
        let pixels = n * width;
        let out_stride = pixels.next_multiple_of(PX_BLOCK);
        let tile_input = Tile { input: &input[c0 * width..], cin: shape.channels, plane_len: shape.plane_len(), width };
        // SAFETY: `tile` holds blocks·8 rows of out_stride values (tile_len); the kernel checks
        // its CPU features and its input (the slack in `shape.buffer_len()` covers the rounding
        // of this chunk).
        unsafe { kernel(tile_input, packed, pixels, tile.as_mut_ptr(), out_stride) };
        for co in 0..cout {
            for r in 0..n {
                emit(co, c0 + r, &tile[co * out_stride + r * width..][..w]);
            }
        }
    }
}

/// The 3×3 part of [`conv_rows`] through the direct kernel: the tile's input rows (with a
/// one-row halo) are copied into zero-bordered planes and convolved there.
///
/// # Safety
/// As [`conv_rows`]; `isa` at a level with a direct kernel (`avx2` and above, `neon`).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn conv_rows_direct(
    isa: Isa,
    planes: Planes,
    weight: &[f32],
    bias: Option<&[f32]>,
    s: ConvShape,
    y0: usize,
    rows: usize,
    scratch: &mut DirectScratch,
    dst: *mut f32,
    dst_plane: usize,
) {
    let w = s.w;
    pack_3x3(weight, s.cin, s.cout, &mut scratch.packed);
    // Chunks of rows keep the padded copy in cache.
    let chunk = (DIRECT_TILE_PIXELS / w).max(1);
    for c0 in (0..rows).step_by(chunk) {
        let n = chunk.min(rows - c0);
        // The chunk's rows plus one halo row each side (zero outside the image).
        let shape = PaddedShape { channels: s.cin, rows: n + 2, w };
        fill_padded(planes, s.h, y0 + c0, shape, &mut scratch.input);
        conv3x3_padded(
            isa,
            &scratch.input,
            shape,
            &scratch.packed,
            s.cout,
            1,
            n,
            &mut scratch.tile,
            |co, r, values| {
                let b = bias.map_or(0.0, |b| b[co]);
                // SAFETY: row c0 + r − 1 < rows of plane co of the destination, valid by the
                // caller's contract.
                let out = unsafe { std::slice::from_raw_parts_mut(dst.add(co * dst_plane + (c0 + r - 1) * w), w) };
                out.iter_mut().zip(values).for_each(|(o, v)| *o = v + b);
            },
        );
    }
}

/// Scratch of the direct 3×3 path: packed weights, padded input, output tile.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[derive(Debug, Default)]
struct DirectScratch {
    packed: Vec<f32>,
    input: Vec<f32>,
    tile: Vec<f32>,
}

/// Output rows per tile of `batch` images of `h × w`: about [`TILE_COLUMNS`] pixels, fewer where
/// that would leave under four tiles per thread (rows are independent outputs: the split changes
/// no value).
fn rows_per_tile(batch: usize, h: usize, w: usize) -> usize {
    let for_cache = (TILE_COLUMNS / w).clamp(1, h);
    let for_threads = (batch * h).div_ceil(4 * par::threads()).max(1);
    for_cache.min(for_threads)
}

/// `out = conv(x, weight) + bias` with stride 1 and padding k/2. `x`: `[N, cin, h, w]`,
/// `weight`: `[cout, cin, k, k]` (PyTorch layout), `out` `[N, cout, h, w]` (a caller's buffer,
/// every value overwritten), then a ReLU where `relu`: each tile clamps its own outputs while
/// they are in cache, so that no separate pass over the tensor is needed (the same values as
/// a later `max(0)`).
pub fn conv2d_same_into(
    isa: Isa,
    x: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    s: ConvShape,
    relu: bool,
    out: &mut [f32],
) {
    conv2d_same_using(isa, Method::best(isa, s.kernel), x, weight, bias, s, relu, out)
}

#[allow(clippy::too_many_arguments)]
fn conv2d_same_using(
    isa: Isa,
    method: Method,
    x: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    s: ConvShape,
    relu: bool,
    out: &mut [f32],
) {
    let hw = s.h * s.w;
    assert_eq!(x.len(), s.batch * s.cin * hw, "conv input size");
    assert_eq!(out.len(), s.batch * s.cout * hw, "conv output size");
    let rows_per_tile = rows_per_tile(s.batch, s.h, s.w);
    let tiles: Vec<(usize, usize)> =
        (0..s.batch).flat_map(|n| (0..s.h).step_by(rows_per_tile).map(move |y| (n, y))).collect();
    let out_ptr = SharedMut(out.as_mut_ptr());
    par::for_each_init("conv.same", tiles.par_iter(), ConvScratch::default, |scratch, &(n, y0)| {
        let rows = rows_per_tile.min(s.h - y0);
        let image = Planes::Image(&x[n * s.cin * hw..(n + 1) * s.cin * hw]);
        let tile = n * s.cout * hw + y0 * s.w;
        // SAFETY: rows y0..y0+rows of each output plane of image n belong to this tile only.
        unsafe { conv_rows_using(isa, method, image, weight, bias, s, y0, rows, scratch, out_ptr.get().add(tile), hw) };
        if relu {
            for co in 0..s.cout {
                // SAFETY: as above: this tile's rows of plane co, just written.
                let plane = unsafe { std::slice::from_raw_parts_mut(out_ptr.get().add(tile + co * hw), rows * s.w) };
                plane.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        }
    });
}

/// Output pixels per tile of the channels-last convolution (whole padded rows).
const NHWC_TILE_PIXELS: usize = 1024;

/// Channels-last twin of [`conv2d_same_into`]: `x` `[N, h, w, cin]` → `out` `[N, h, w, cout]` (a
/// caller's buffer, so that it can be reused), weight in PyTorch layout `[cout, cin, k, k]`.
///
/// Each tile of output rows copies its input rows, with a `k/2`-row halo, into a zero-bordered
/// buffer `w + 2·(k/2)` pixels wide. In that buffer, tap (ky, kx) of every output pixel lies
/// `ky·width + kx` pixels further on, so each tap is a single GEMM over the whole tile
/// (`[pixels, cin] · [cin, cout]`); the outputs that land on the border columns are discarded.
pub fn conv2d_same_nhwc(isa: Isa, x: &[f32], weight: &[f32], bias: Option<&[f32]>, s: ConvShape, out: &mut [f32]) {
    let (k, pad, cin, cout) = (s.kernel, s.kernel / 2, s.cin, s.cout);
    assert_eq!(x.len(), s.batch * s.h * s.w * cin, "conv input size");
    assert_eq!(out.len(), s.batch * s.h * s.w * cout, "conv output size");
    assert_eq!(weight.len(), cout * cin * k * k, "conv weight size");
    let padded_w = s.w + 2 * pad;
    // [k·k taps][cin][cout]: one right-hand matrix per tap
    let mut taps = vec![0f32; k * k * cin * cout];
    for (i, &v) in weight.iter().enumerate() {
        let (co, ci, tap) = (i / (cin * k * k), (i / (k * k)) % cin, i % (k * k));
        taps[(tap * cin + ci) * cout + co] = v;
    }
    let rows_per_tile = (NHWC_TILE_PIXELS / padded_w).clamp(1, s.h);
    let tiles: Vec<(usize, usize)> =
        (0..s.batch).flat_map(|n| (0..s.h).step_by(rows_per_tile).map(move |y| (n, y))).collect();
    let out_ptr = SharedMut(out.as_mut_ptr());
    // The extra 2·pad pixels let the last tap of the last junk column stay inside the buffer.
    let padded_len = ((rows_per_tile + 2 * pad) * padded_w + 2 * pad) * cin;
    par::for_each_init(
        "conv.same_nhwc",
        tiles.par_iter(),
        || (vec![0f32; padded_len], vec![0f32; rows_per_tile * padded_w * cout]),
        |(padded, tile_out), &(n, y0)| {
            let rows = rows_per_tile.min(s.h - y0);
            padded.fill(0.0);
            for r in 0..rows + 2 * pad {
                let Some(sy) = (y0 + r).checked_sub(pad).filter(|&sy| sy < s.h) else { continue };
                let src = &x[((n * s.h + sy) * s.w) * cin..][..s.w * cin];
                padded[(r * padded_w + pad) * cin..][..s.w * cin].copy_from_slice(src);
            }
            let pixels = rows * padded_w;
            for tap in 0..k * k {
                let (ky, kx) = (tap / k, tap % k);
                let lhs = Operand::rows(&padded[(ky * padded_w + kx) * cin..], cin);
                let rhs = Operand::rows(&taps[tap * cin * cout..], cout);
                let acc = if tap == 0 { Accumulate::Overwrite } else { Accumulate::Add };
                // lhs reads pixels up to (2pad·padded_w + 2pad) + pixels − 1, inside `padded` by
                // its length; rhs is one [cin, cout] tap.
                matmul(isa, pixels, cout, cin, tile_out, cout, lhs, rhs, acc);
            }
            for r in 0..rows {
                // SAFETY: row y0+r of image n belongs to this tile only.
                let dst = unsafe {
                    std::slice::from_raw_parts_mut(out_ptr.get().add((n * s.h + y0 + r) * s.w * cout), s.w * cout)
                };
                dst.copy_from_slice(&tile_out[r * padded_w * cout..][..s.w * cout]);
                if let Some(b) = bias {
                    dst.chunks_mut(cout).for_each(|px| px.iter_mut().zip(b).for_each(|(o, b)| *o += b));
                }
            }
        },
    );
}

/// Output size of a convolution over `input` samples.
pub fn conv_output_size(input: usize, kernel: usize, stride: usize, padding: usize) -> usize {
    (input + 2 * padding - kernel) / stride + 1
}

/// Fills `patch` (`[cin·k², rows·ow]`) for output rows `oy0..oy0+rows` of a strided conv.
#[allow(clippy::too_many_arguments)]
fn strided_patch(
    x: &[f32],
    s: ConvShape,
    stride: usize,
    pad: usize,
    oy0: usize,
    rows: usize,
    ow: usize,
    patch: &mut [f32],
) {
    let (h, w, k) = (s.h as isize, s.w as isize, s.kernel);
    let cols = rows * ow;
    for ci in 0..s.cin {
        let plane = &x[ci * s.h * s.w..(ci + 1) * s.h * s.w];
        for tap in 0..k * k {
            let (ky, kx) = ((tap / k) as isize, (tap % k) as isize);
            let dst = &mut patch[(ci * k * k + tap) * cols..][..cols];
            for (r, out_row) in dst.chunks_mut(ow).enumerate() {
                let sy = ((oy0 + r) * stride) as isize + ky - pad as isize;
                if sy < 0 || sy >= h {
                    out_row.fill(0.0);
                    continue;
                }
                let src = &plane[sy as usize * s.w..][..s.w];
                for (ox, o) in out_row.iter_mut().enumerate() {
                    let sx = (ox * stride) as isize + kx - pad as isize;
                    *o = if sx >= 0 && sx < w { src[sx as usize] } else { 0.0 };
                }
            }
        }
    }
}

/// A strided convolution (the backbone's downsampling ones): `x` `[N, cin, h, w]`, weight
/// `[cout, cin, k, k]`; returns `[N, cout, oh, ow]` with `oh`, `ow` from
/// [`conv_output_size`]. Tiles of output rows build their own im2col patch and run in parallel.
pub fn conv2d_strided(
    isa: Isa,
    x: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    s: ConvShape,
    stride: usize,
    pad: usize,
) -> Vec<f32> {
    let (oh, ow) = (conv_output_size(s.h, s.kernel, stride, pad), conv_output_size(s.w, s.kernel, stride, pad));
    let (hw, ohw, kk) = (s.h * s.w, oh * ow, s.cin * s.kernel * s.kernel);
    assert_eq!(x.len(), s.batch * s.cin * hw, "conv input size");
    assert_eq!(weight.len(), s.cout * kk, "conv weight size");
    let mut out = buffers::zeros(s.batch * s.cout * ohw);
    let rows_per_tile = rows_per_tile(s.batch, oh, ow);
    let tiles: Vec<(usize, usize)> =
        (0..s.batch).flat_map(|n| (0..oh).step_by(rows_per_tile).map(move |y| (n, y))).collect();
    let out_ptr = SharedMut(out.as_mut_ptr());
    par::for_each_init("conv.strided", tiles.par_iter(), Vec::new, |patch: &mut Vec<f32>, &(n, oy0)| {
        let rows = rows_per_tile.min(oh - oy0);
        let cols = rows * ow;
        patch.resize(kk * cols, 0.0);
        strided_patch(&x[n * s.cin * hw..(n + 1) * s.cin * hw], s, stride, pad, oy0, rows, ow, patch);
        // SAFETY: the offset of row oy0 of image n, inside `out`.
        let dst = unsafe { out_ptr.get().add(n * s.cout * ohw + oy0 * ow) };
        for co in 0..s.cout {
            // SAFETY: rows oy0..oy0+rows of plane co of image n belong to this tile only.
            let plane = unsafe { std::slice::from_raw_parts_mut(dst.add(co * ohw), cols) };
            plane.fill(bias.map_or(0.0, |b| b[co]));
        }
        // SAFETY: lhs is the [cout, kk] weight, rhs the [kk, cols] patch, dst as above.
        unsafe {
            matmul_to_ptr(
                isa,
                s.cout,
                cols,
                kk,
                dst,
                ohw,
                Operand::rows(weight, kk),
                Operand::rows(patch, cols),
                Accumulate::Add,
            )
        };
    });
    out
}

/// Naive direct convolution with f64 sums: the twin [`conv2d_same_into`] is tested against.
#[cfg(any(test, feature = "reference"))]
pub fn reference(x: &[f32], weight: &[f32], bias: Option<&[f32]>, s: ConvShape) -> Vec<f32> {
    reference_strided(x, weight, bias, s, 1, s.kernel / 2)
}

/// Naive direct convolution with any stride and zero padding: the twin of [`conv2d_strided`].
#[cfg(any(test, feature = "reference"))]
pub fn reference_strided(
    x: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    s: ConvShape,
    stride: usize,
    pad: usize,
) -> Vec<f32> {
    let (h, w, k) = (s.h as isize, s.w as isize, s.kernel as isize);
    let (oh, ow) = (conv_output_size(s.h, s.kernel, stride, pad), conv_output_size(s.w, s.kernel, stride, pad));
    let mut out = Vec::with_capacity(s.batch * s.cout * oh * ow);
    for n in 0..s.batch {
        for co in 0..s.cout {
            for y in 0..oh as isize {
                for xx in 0..ow as isize {
                    let mut acc = bias.map_or(0.0, |b| b[co] as f64);
                    for ci in 0..s.cin {
                        for ky in 0..k {
                            for kx in 0..k {
                                let (sy, sx) =
                                    (y * stride as isize + ky - pad as isize, xx * stride as isize + kx - pad as isize);
                                if sy >= 0 && sy < h && sx >= 0 && sx < w {
                                    let xi = ((n * s.cin + ci) as isize * h + sy) * w + sx;
                                    let wi = ((co * s.cin + ci) as isize * k + ky) * k + kx;
                                    acc += x[xi as usize] as f64 * weight[wi as usize] as f64;
                                }
                            }
                        }
                    }
                    out.push(acc as f32);
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn padded_fill_leaves_only_image_rows_nonzero_in_a_reused_buffer() {
        let (h, w) = (5, 7);
        let planes: Vec<Vec<f32>> = (0..3).map(|c| noise(h * w, 40 + c)).collect();
        let views: Vec<&[f32]> = planes.iter().map(Vec::as_slice).collect();
        // Shape rows 0..6 hold image rows −1..=4: the first is outside the image.
        let shape = PaddedShape { channels: 3, rows: 6, w };
        let mut buf = vec![f32::NAN; shape.buffer_len() + 50];
        fill_padded(Planes::Split(&views), h, 0, shape, &mut buf);
        let mut want = vec![0f32; shape.buffer_len()];
        for (c, plane) in planes.iter().enumerate() {
            for r in 1..shape.rows {
                let at = shape.index(c, r, 0);
                want[at..at + w].copy_from_slice(&plane[(r - 1) * w..][..w]);
            }
        }
        assert_eq!(buf.len(), want.len());
        assert!(buf.iter().zip(&want).all(|(g, w)| g.to_bits() == w.to_bits()), "padded buffer differs");
    }

    #[test]
    fn strided_conv_matches_naive_reference_on_random_shapes() {
        // (batch, cin, cout, h, w, kernel, stride, padding): the backbone's 3×3/2 and 1×1/2,
        // odd sizes, and rows wider than a tile.
        let shapes = [
            (2, 3, 4, 9, 11, 3, 2, 1),
            (1, 5, 6, 8, 1100, 3, 2, 1),
            (2, 7, 3, 13, 10, 1, 2, 0),
            (1, 2, 3, 6, 7, 3, 1, 1),
        ];
        for (seed, &(batch, cin, cout, h, w, kernel, stride, pad)) in shapes.iter().enumerate() {
            let s = ConvShape { batch, cin, cout, h, w, kernel };
            let x = noise(batch * cin * h * w, seed as u64);
            let weight = noise(cout * cin * kernel * kernel, 100 + seed as u64);
            let bias = noise(cout, 200 + seed as u64);
            let want = reference_strided(&x, &weight, Some(&bias), s, stride, pad);
            for isa in Isa::available() {
                let got = conv2d_strided(isa, &x, &weight, Some(&bias), s, stride, pad);
                assert_eq!(got.len(), want.len());
                let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0f32, f32::max);
                assert!(worst < 1e-5, "{isa} {s:?} stride {stride}: max |Δ| {worst}");
            }
        }
    }

    /// `[N, C, h, w]` ↔ `[N, h, w, C]`.
    fn to_channels_last(x: &[f32], n: usize, c: usize, hw: usize) -> Vec<f32> {
        (0..n * hw * c).map(|i| x[((i / (hw * c)) * c + i % c) * hw + (i / c) % hw]).collect()
    }

    #[test]
    fn same_convs_match_naive_reference_on_random_shapes() {
        // Both layouts (NCHW tiled, channels-last); widths above TILE_COLUMNS (one row per
        // tile), 1-pixel images, both kernels, batch > 1.
        let shapes = [
            (1, 3, 5, 7, 9, 3),
            (2, 4, 2, 1, 1, 3),
            (1, 5, 6, 3, 1100, 3),
            (2, 7, 3, 13, 80, 1),
            (2, 16, 8, 40, 50, 3),
            (1, 17, 64, 9, 61, 3),
            (1, 64, 16, 5, 47, 3),
        ];
        for (seed, &(batch, cin, cout, h, w, kernel)) in shapes.iter().enumerate() {
            let s = ConvShape { batch, cin, cout, h, w, kernel };
            let x = noise(batch * cin * h * w, seed as u64);
            let weight = noise(cout * cin * kernel * kernel, 100 + seed as u64);
            let bias = noise(cout, 200 + seed as u64);
            for b in [None, Some(bias.as_slice())] {
                let want = reference(&x, &weight, b, s);
                for isa in Isa::available() {
                    let mut nhwc = vec![0f32; want.len()];
                    conv2d_same_nhwc(isa, &to_channels_last(&x, batch, cin, h * w), &weight, b, s, &mut nhwc);
                    let want_nhwc = to_channels_last(&want, batch, cout, h * w);
                    let mut results = vec![(format!("{isa} nhwc"), nhwc, want_nhwc)];
                    for method in Method::all(isa, kernel) {
                        for relu in [false, true] {
                            let mut got = vec![f32::NAN; want.len()];
                            conv2d_same_using(isa, method, &x, &weight, b, s, relu, &mut got);
                            let want = want.iter().map(|&v| if relu { v.max(0.0) } else { v }).collect();
                            results.push((format!("{isa} nchw {method:?} relu={relu}"), got, want));
                        }
                    }
                    for (layout, got, want) in &results {
                        // Relative to the output's size: fp32 sums over cin·k² up to 576 terms.
                        let worst =
                            got.iter().zip(want).map(|(g, w)| (g - w).abs() / (1.0 + w.abs())).fold(0f32, f32::max);
                        assert!(worst < 1e-5, "{layout} {s:?} bias={}: max |Δ|/(1+|want|) {worst}", b.is_some());
                    }
                }
            }
        }
    }
}
