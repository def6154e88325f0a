//! `ConvTranspose2d(C, C, k3, s2, p0)` on host planes, centre-cropped: per block of output
//! channels and chunk of input rows, one GEMM gives every (channel, tap) product, which is
//! scattered to output pixel (2y + ky, 2x + kx).

use rayon::prelude::*;

use crate::par;

use crate::gemm::{Accumulate, Operand, matmul};
use crate::isa::Isa;

const KERNEL: usize = 3;
const TAPS: usize = KERNEL * KERNEL;
const STRIDE: usize = 2;
/// Output channels per task.
const CO_BLOCK: usize = 16;
/// Input pixels per GEMM of one task (its tap buffer is 9·16 rows of this many values).
const CHUNK_PIXELS: usize = 2048;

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
        let plane = crop.h * crop.w;
        assert_eq!(x.len(), self.channels * h * w, "transposed conv input size");
        assert_eq!(out.len(), self.channels * plane, "transposed conv output size");
        let (full_h, full_w) = ((h - 1) * STRIDE + KERNEL, (w - 1) * STRIDE + KERNEL);
        assert!(
            crop.top + crop.h <= full_h && crop.left + crop.w <= full_w,
            "{crop:?} outside a {full_h}x{full_w} output"
        );
        par::for_each_init(
            "conv.transposed",
            out.par_chunks_mut(CO_BLOCK * plane).enumerate(),
            Vec::new,
            |taps, (b, planes)| self.upsample_block(x, h, w, b * CO_BLOCK, planes, crop, taps),
        );
    }

    /// Output channels `co0..` (as many as `planes` holds); `taps` is scratch.
    #[allow(clippy::too_many_arguments)]
    fn upsample_block(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        co0: usize,
        planes: &mut [f32],
        crop: Crop,
        taps: &mut Vec<f32>,
    ) {
        let (c, hw) = (self.channels, h * w);
        let plane = crop.h * crop.w;
        let n_co = planes.len() / plane;
        for (co, p) in planes.chunks_mut(plane).enumerate() {
            p.fill(self.bias[co0 + co]);
        }
        let chunk_rows = (CHUNK_PIXELS / w).max(1);
        for y0 in (0..h).step_by(chunk_rows) {
            let rows = chunk_rows.min(h - y0);
            let cols = rows * w;
            taps.resize(n_co * TAPS * cols, 0.0);
            let lhs = Operand::rows(&self.weight[co0 * TAPS * c..], c);
            // Input rows y0.. of every channel: plane stride hw.
            let rhs = Operand::strided(&x[y0 * w..], hw, 1);
            matmul(self.isa, n_co * TAPS, cols, c, taps, cols, lhs, rhs, Accumulate::Overwrite);
            for (i, products) in taps.chunks_exact(cols).enumerate() {
                let (co, tap) = (i / TAPS, i % TAPS);
                scatter_tap(products, y0, rows, w, tap, crop, &mut planes[co * plane..(co + 1) * plane]);
            }
        }
    }
}

/// Adds tap (ky, kx)'s products of input rows `y0..y0+rows` (`rows × w`) to the cropped output
/// plane at (2y + ky − top, 2x + kx − left), where that lies inside the crop.
fn scatter_tap(products: &[f32], y0: usize, rows: usize, w: usize, tap: usize, crop: Crop, plane: &mut [f32]) {
    let (ky, kx) = (tap / KERNEL, tap % KERNEL);
    for (r, row) in products.chunks_exact(w).take(rows).enumerate() {
        let Some(oy) = (STRIDE * (y0 + r) + ky).checked_sub(crop.top).filter(|&oy| oy < crop.h) else { continue };
        let out = &mut plane[oy * crop.w..(oy + 1) * crop.w];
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
}
