//! `ConvTranspose2d(C, C, k3, s2, p0)` on host planes, centre-cropped: per block of output
//! channels and chunk of input rows, one GEMM gives every (channel, tap) product, which is
//! scattered to output pixel (2y + ky, 2x + kx).
//!
//! Tasks are (block of output channels × band of output rows), as many as the pool needs
//! (about four per thread, where the image has the rows): each writes only its own outputs.
//! Band k owns the full output rows `2a .. 2b` of its input rows `a .. b` (the last band also
//! row `2h`), so it also multiplies input row `a − 1`, whose third tap row lands on row `2a`:
//! one shared row recomputed, never a sum split between tasks. Every output adds its products
//! in one fixed order, by chunk of [`CHUNK_PIXELS`] input pixels from the top and then by tap,
//! whatever the bands, so the values do not depend on the thread count.

use std::ops::Range;

use rayon::prelude::*;

use crate::buffers::DisjointRows;
use crate::gemm::{Accumulate, Operand, matmul};
use crate::isa::Isa;
use crate::par;

const KERNEL: usize = 3;
const TAPS: usize = KERNEL * KERNEL;
const STRIDE: usize = 2;
/// Output channels per task, at most (and where the pool is small).
const CO_BLOCK: usize = 16;
/// Output channels per task, at least: below this the GEMMs get too short.
const MIN_CO_BLOCK: usize = 4;
/// Input rows per band, at least, so that the one row a band recomputes stays a small share.
const MIN_BAND_ROWS: usize = 4;
/// Input pixels per GEMM of one task (its tap buffer is 9·16 rows of this many values); also
/// the grid that fixes the order in which each output adds its products.
const CHUNK_PIXELS: usize = 2048;

/// How [`ConvTranspose3x3S2::forward_cropped`] cuts its work: `co_block` output channels ×
/// `band_rows` input rows per task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Tasks {
    co_block: usize,
    band_rows: usize,
}

impl Tasks {
    /// About four tasks per thread of the pool: bands of input rows first (16 channels each),
    /// then smaller channel blocks where the image has too few rows for more bands.
    fn for_pool(channels: usize, h: usize) -> Self {
        let target = 4 * par::threads();
        let bands = target.div_ceil(channels.div_ceil(CO_BLOCK)).clamp(1, (h / MIN_BAND_ROWS).max(1));
        let band_rows = h.div_ceil(bands).max(1);
        // Rounded down, so that the blocks are at least as many as the tasks still wanted.
        let blocks = target.div_ceil(h.div_ceil(band_rows));
        let co_block = (channels / blocks).clamp(MIN_CO_BLOCK, CO_BLOCK);
        Self { co_block, band_rows }
    }
}

/// Where the centre crop puts the output: the `h × w` window at (`top`, `left`) of the full
/// `(2·h_in + 1) × (2·w_in + 1)` output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Crop {
    pub top: usize,
    pub left: usize,
    pub h: usize,
    pub w: usize,
}

impl Crop {
    /// The centred `h × w` window of the output of an `in_h × in_w` input.
    pub fn centred(in_h: usize, in_w: usize, h: usize, w: usize) -> Self {
        let (full_h, full_w) = ((in_h - 1) * STRIDE + KERNEL, (in_w - 1) * STRIDE + KERNEL);
        assert!(h <= full_h && w <= full_w, "a {h}x{w} crop of a {full_h}x{full_w} output");
        Self { top: (full_h - h) / 2, left: (full_w - w) / 2, h, w }
    }
}

/// The layer's weights, run at its [`Isa`].
#[derive(Debug, Clone)]
pub struct ConvTranspose3x3S2 {
    /// `[co][tap][ci]`: the PyTorch `[ci, co, 3, 3]` weight regrouped so that one GEMM gives
    /// every tap of a block of output channels.
    weight: Vec<f32>,
    bias: Vec<f32>,
    channels: usize,
    isa: Isa,
}

impl ConvTranspose3x3S2 {
    /// From the PyTorch weight `[ci, co, 3, 3]` and bias `[co]` (`ci = co = channels`).
    pub fn new(weight: &[f32], bias: Vec<f32>, channels: usize) -> Self {
        assert_eq!(weight.len(), channels * channels * TAPS, "transposed conv weight size");
        assert_eq!(bias.len(), channels, "transposed conv bias size");
        let mut regrouped = vec![0f32; weight.len()];
        for (i, &v) in weight.iter().enumerate() {
            let (ci, co, tap) = (i / (channels * TAPS), (i / TAPS) % channels, i % TAPS);
            regrouped[(co * TAPS + tap) * channels + ci] = v;
        }
        Self { weight: regrouped, bias, channels, isa: Isa::detected() }
    }

    pub fn set_isa(&mut self, isa: Isa) {
        self.isa = isa;
    }

    pub fn channels(&self) -> usize {
        self.channels
    }

    /// The cropped output `[C, crop.h, crop.w]` of one image `x` `[C, h, w]` into `out`.
    pub fn forward_cropped(&self, x: &[f32], h: usize, w: usize, crop: Crop, out: &mut [f32]) {
        let tasks = Tasks::for_pool(self.channels, h);
        self.forward_cropped_in(tasks, x, h, w, crop, out);
    }

    /// [`Self::forward_cropped`] cut into `tasks`.
    fn forward_cropped_in(&self, tasks: Tasks, x: &[f32], h: usize, w: usize, crop: Crop, out: &mut [f32]) {
        assert_eq!(x.len(), self.channels * h * w, "transposed conv input size");
        assert_eq!(out.len(), self.channels * crop.h * crop.w, "transposed conv output size");
        let (full_h, full_w) = ((h - 1) * STRIDE + KERNEL, (w - 1) * STRIDE + KERNEL);
        assert!(
            crop.top + crop.h <= full_h && crop.left + crop.w <= full_w,
            "{crop:?} outside a {full_h}x{full_w} output"
        );
        if out.is_empty() {
            return;
        }
        let Tasks { co_block, band_rows } = tasks;
        let list: Vec<(usize, usize)> = (0..self.channels)
            .step_by(co_block)
            .flat_map(|co| (0..h).step_by(band_rows).map(move |y| (co, y)))
            .collect();
        let rows = DisjointRows::new(out, crop.w);
        par::for_each_init("conv.transposed", list.par_iter(), Vec::new, |taps, &(co0, a)| {
            let channels = co0..(co0 + co_block).min(self.channels);
            let band = a..(a + band_rows).min(h);
            self.upsample_task(x, h, w, crop, channels, band, &rows, taps)
        });
    }

    /// Output channels `channels`, the cropped rows of the full output rows that input rows
    /// `band` own, into their rows of `out` (`crop.w` values each, channel-major); `taps` is
    /// scratch.
    #[allow(clippy::too_many_arguments)]
    fn upsample_task(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        crop: Crop,
        channels: Range<usize>,
        band: Range<usize>,
        out: &DisjointRows,
        taps: &mut Vec<f32>,
    ) {
        let (c, hw) = (self.channels, h * w);
        // Full output rows 2a .. 2b, the last band up to the bottom row 2h; then cropped.
        let full_end = if band.end == h { STRIDE * h + 1 } else { STRIDE * band.end };
        let first = (STRIDE * band.start).max(crop.top).min(crop.top + crop.h) - crop.top;
        let end = full_end.clamp(crop.top, crop.top + crop.h) - crop.top;
        if first >= end {
            return;
        }
        let owned = first..end;
        let mut planes: Vec<&mut [f32]> = channels
            .clone()
            .map(|co| {
                let plane = out.claim(co * crop.h + owned.start..co * crop.h + owned.end);
                plane.fill(self.bias[co]);
                plane
            })
            .collect();
        // Input rows whose products reach full rows top + first .. top + end: y with
        // 2y + ky in that range for a tap row ky ∈ 0..3.
        let needed = (crop.top + first).saturating_sub(KERNEL - 1).div_ceil(STRIDE)..(crop.top + end - 1) / STRIDE + 1;
        let needed = needed.start..needed.end.min(h);
        let n_co = channels.len();
        let lhs = Operand::rows(&self.weight[channels.start * TAPS * c..], c);
        let chunk_rows = (CHUNK_PIXELS / w).max(1);
        for chunk in (0..h).step_by(chunk_rows) {
            let y0 = chunk.max(needed.start);
            let y1 = (chunk + chunk_rows).min(needed.end);
            if y0 >= y1 {
                continue;
            }
            let cols = (y1 - y0) * w;
            taps.resize(n_co * TAPS * cols, 0.0);
            // Input rows y0.. of every channel: plane stride hw.
            let rhs = Operand::strided(&x[y0 * w..], hw, 1);
            matmul(self.isa, n_co * TAPS, cols, c, taps, cols, lhs, rhs, Accumulate::Overwrite);
            for (i, products) in taps.chunks_exact(cols).enumerate() {
                let (co, tap) = (i / TAPS, i % TAPS);
                scatter_tap(products, y0, w, tap, crop, owned.clone(), planes[co]);
            }
        }
    }
}

/// Adds tap (ky, kx)'s products of input rows `y0..` (`w` values each) to the cropped output
/// at (2y + ky − top, 2x + kx − left), where that lies inside the crop and in the cropped rows
/// `owned`, which `rows` holds.
fn scatter_tap(products: &[f32], y0: usize, w: usize, tap: usize, crop: Crop, owned: Range<usize>, rows: &mut [f32]) {
    let (ky, kx) = (tap / KERNEL, tap % KERNEL);
    for (r, row) in products.chunks_exact(w).enumerate() {
        let Some(oy) = (STRIDE * (y0 + r) + ky).checked_sub(crop.top).filter(|oy| owned.contains(oy)) else {
            continue;
        };
        let out = &mut rows[(oy - owned.start) * crop.w..][..crop.w];
        for (xx, &v) in row.iter().enumerate() {
            if let Some(ox) = (STRIDE * xx + kx).checked_sub(crop.left).filter(|&ox| ox < crop.w) {
                out[ox] += v;
            }
        }
    }
}

/// Naive `ConvTranspose2d(k3, s2, p0)` of one image (`x` `[ci, h, w]`, PyTorch weight
/// `[ci, co, 3, 3]`), full `(2h+1) × (2w+1)` output, f64 sums: the twin of
/// [`ConvTranspose3x3S2::forward_cropped`].
#[cfg(any(test, feature = "reference"))]
pub fn reference(x: &[f32], weight: &[f32], bias: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let (oh, ow) = (2 * h + 1, 2 * w + 1);
    let mut out: Vec<f64> = (0..c * oh * ow).map(|i| bias[i / (oh * ow)] as f64).collect();
    for ci in 0..c {
        for co in 0..c {
            for y in 0..h {
                for xx in 0..w {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let v = x[(ci * h + y) * w + xx] as f64 * weight[((ci * c + co) * 3 + ky) * 3 + kx] as f64;
                            out[(co * oh + 2 * y + ky) * ow + 2 * xx + kx] += v;
                        }
                    }
                }
            }
        }
    }
    out.into_iter().map(|v| v as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    #[test]
    fn transposed_conv_matches_naive_reference_at_every_level() {
        // (channels, h, w, crop h, crop w): the tokenizer's 2× crops (odd and even), a channel
        // count that is not a multiple of the task block, inputs wider than a chunk, 1 pixel.
        let shapes = [(4, 3, 5, 6, 10), (20, 5, 4, 11, 9), (3, 2, 1100, 4, 2199), (17, 1, 1, 2, 3)];
        for (seed, &(c, h, w, sh, sw)) in shapes.iter().enumerate() {
            let seed = seed as u64;
            let (weight, bias) = (noise(c * c * 9, 10 + seed), noise(c, 20 + seed));
            let x = noise(c * h * w, seed);
            let full = reference(&x, &weight, &bias, c, h, w);
            let crop = Crop::centred(h, w, sh, sw);
            let (oh, ow) = (2 * h + 1, 2 * w + 1);
            for isa in Isa::available() {
                let mut up = ConvTranspose3x3S2::new(&weight, bias.clone(), c);
                up.set_isa(isa);
                let mut got = vec![f32::NAN; c * sh * sw];
                up.forward_cropped(&x, h, w, crop, &mut got);
                for co in 0..c {
                    for y in 0..sh {
                        for xx in 0..sw {
                            let (g, r) =
                                (got[(co * sh + y) * sw + xx], full[(co * oh + crop.top + y) * ow + crop.left + xx]);
                            assert!(
                                (g - r).abs() <= 1e-5 * (1.0 + r.abs()),
                                "{isa} c={c} {h}x{w}→{sh}x{sw} at ({co},{y},{xx}): {g} vs {r}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn every_task_split_gives_the_same_bits_at_every_level() {
        // (channels, h, w, crop h, crop w): odd and even crops, crops that cut off the top row
        // and the bottom one, one input row, channel counts under and past a block, chunks of
        // one input row (w > CHUNK_PIXELS) so that bands start inside and across chunks.
        let shapes =
            [(20, 9, 7, 17, 13), (5, 6, 3, 12, 6), (3, 1, 4, 2, 8), (6, 5, 2100, 10, 4199), (64, 13, 9, 25, 17)];
        for (seed, &(c, h, w, sh, sw)) in shapes.iter().enumerate() {
            let seed = 40 + seed as u64;
            let (weight, bias, x) = (noise(c * c * 9, seed), noise(c, seed + 1), noise(c * h * w, seed + 2));
            let crop = Crop::centred(h, w, sh, sw);
            for isa in Isa::available() {
                let mut up = ConvTranspose3x3S2::new(&weight, bias.clone(), c);
                up.set_isa(isa);
                let whole = Tasks { co_block: CO_BLOCK, band_rows: h };
                let mut want = vec![f32::NAN; c * sh * sw];
                up.forward_cropped_in(whole, &x, h, w, crop, &mut want);
                let mut splits: Vec<Tasks> = [(1, 1), (4, 1), (16, 1), (5, 2), (3, 3), (7, h + 1)]
                    .map(|(co_block, band_rows)| Tasks { co_block, band_rows })
                    .to_vec();
                splits.extend([1, 3, 7, 64].map(|t| par::record(t, || Tasks::for_pool(c, h)).0));
                for tasks in splits {
                    let mut got = vec![f32::NAN; want.len()];
                    up.forward_cropped_in(tasks, &x, h, w, crop, &mut got);
                    let same = got.iter().zip(&want).all(|(g, w)| g.to_bits() == w.to_bits());
                    assert!(same, "{isa} c={c} {h}x{w}→{sh}x{sw} in {tasks:?}: not the unsplit bits");
                }
            }
        }
    }

    #[test]
    fn tasks_follow_the_pool_within_the_channel_and_row_limits() {
        let count = |c: usize, h: usize, t: usize| {
            let tasks = par::record(t, || Tasks::for_pool(c, h)).0;
            assert!((MIN_CO_BLOCK..=CO_BLOCK).contains(&tasks.co_block) && tasks.band_rows >= 1, "{tasks:?}");
            c.div_ceil(tasks.co_block) * h.div_ceil(tasks.band_rows)
        };
        // The tokenizer's two at KITTI size (24 and 47 input rows): 4 tasks on one thread, at
        // least 4 per thread where the rows and channels allow (bands of >= 4 rows, >= 4 channels).
        assert_eq!(count(64, 24, 1), 4);
        assert!(count(64, 47, 2) >= 8);
        assert!(count(64, 47, 16) >= 64);
        assert!(count(64, 94, 16) >= 64);
        assert!(count(64, 24, 64) >= (64 / MIN_CO_BLOCK) * (24 / MIN_BAND_ROWS));
        assert_eq!(count(3, 1, 64), 1);
    }
}
