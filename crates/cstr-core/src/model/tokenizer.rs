//! Tokenizer: the expanding path of the feature extractor.
//!
//! Follows `module/feat_extractor_tokenizer.py`: torchvision `_DenseBlock`s (4 layers, growth 16,
//! bottleneck 4×) joined by `ConvTranspose2d(k3, s2, p0)` + centre crop to the skip's size. The
//! bottleneck and the middle block pass on only their newest 64 channels; the last block keeps
//! its last 128, which include 64 channels of the 1/4 backbone skip. The context path's input is
//! that output average-pooled 1×2 along the width.
//!
//! Runs on host planes, one image at a time: the dense blocks append channels in place, the
//! transposed convolutions are one GEMM per block of output channels and chunk of input rows,
//! scattered by tap.

use rayon::prelude::*;

use super::backbone::BackboneFeatures;
use super::blocks::{Affine, Conv2d, ConvSpec, FeatureMap};
use super::buffers;
use super::matmul::{Accumulate, Operand, matmul};
use crate::error::Result;
use crate::weights::WeightTaker;

const LAYERS_PER_BLOCK: usize = 4;
const GROWTH: usize = 16;
const BOTTLENECK: usize = 4 * GROWTH;
/// Channels a dense block adds: what the bottleneck and middle block pass on.
const NEW_CHANNELS: usize = LAYERS_PER_BLOCK * GROWTH;

/// torchvision `_DenseLayer`: BN-ReLU-conv1×1-BN-ReLU-conv3×3 (norm2 folded into conv1).
#[derive(Debug, Clone)]
struct DenseLayer {
    norm1: Affine,
    conv1: Conv2d,
    conv2: Conv2d,
}

impl DenseLayer {
    fn load(w: &mut WeightTaker, p: &str, inp: usize) -> Result<Self> {
        Ok(Self {
            norm1: Affine::load_batch_norm(w, &format!("{p}.norm1"), inp)?,
            conv1: Conv2d::load_with_batch_norm(
                w,
                &format!("{p}.conv1"),
                &format!("{p}.norm2"),
                ConvSpec::new(inp, BOTTLENECK, 1),
            )?,
            conv2: Conv2d::load(w, &format!("{p}.conv2"), ConvSpec::new(BOTTLENECK, GROWTH, 3), false)?,
        })
    }

    /// The layer's GROWTH new channels.
    fn forward(&self, x: &FeatureMap) -> Vec<f32> {
        let (h, w) = (x.h, x.w);
        let normed = self.norm1.forward_relu(&x.data, x.hw());
        let mut bottleneck = self.conv1.forward_host(&normed, h, w);
        bottleneck.iter_mut().for_each(|v| *v = v.max(0.0));
        self.conv2.forward_host(&bottleneck, h, w)
    }
}

#[derive(Debug, Clone)]
struct DenseBlock {
    layers: Vec<DenseLayer>,
}

impl DenseBlock {
    fn load(w: &mut WeightTaker, p: &str, inp: usize) -> Result<Self> {
        let layers = (0..LAYERS_PER_BLOCK)
            .map(|i| DenseLayer::load(w, &format!("{p}.denselayer{}", i + 1), inp + i * GROWTH))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// The input with every layer's new channels appended (in place: channels are outermost).
    fn forward(&self, mut x: FeatureMap) -> FeatureMap {
        x.data.reserve(self.layers.len() * GROWTH * x.hw());
        for layer in &self.layers {
            let new = layer.forward(&x);
            buffers::extend(&mut x.data, &new);
        }
        x
    }
}

/// `ConvTranspose2d(C, C, k3, s2, p0)` on host planes, centre-cropped, then the skip.
#[derive(Debug, Clone)]
struct TransitionUp {
    /// `[co][tap][ci]`: the PyTorch `[ci, co, 3, 3]` weight regrouped so that one GEMM gives
    /// every tap of a block of output channels.
    weight: Vec<f32>,
    bias: Vec<f32>,
    channels: usize,
}

const UP_KERNEL: usize = 3;
const UP_TAPS: usize = UP_KERNEL * UP_KERNEL;
const UP_STRIDE: usize = 2;
/// Output channels per task of the transposed convolution.
const UP_CO_BLOCK: usize = 16;
/// Input pixels per GEMM of one task (its tap buffer is 9·16 rows of this many values).
const UP_CHUNK_PIXELS: usize = 2048;

/// Where the centre crop puts the transposed convolution's output: the `h × w` window at
/// (`top`, `left`) of the full `(2·h_in + 1) × (2·w_in + 1)` output.
#[derive(Debug, Clone, Copy)]
struct Crop {
    top: usize,
    left: usize,
    h: usize,
    w: usize,
}

impl TransitionUp {
    fn load(w: &mut WeightTaker, p: &str, channels: usize) -> Result<Self> {
        let weight = w.take(&format!("{p}.convTrans.weight"), &[channels, channels, UP_KERNEL, UP_KERNEL])?;
        let bias = w.take(&format!("{p}.convTrans.bias"), &[channels])?;
        Ok(Self::from_parts(&weight, bias, channels))
    }

    /// From the PyTorch weight `[ci, co, 3, 3]` and bias.
    fn from_parts(weight: &[f32], bias: Vec<f32>, channels: usize) -> Self {
        let mut regrouped = vec![0f32; weight.len()];
        // weight[ci, co, tap] → regrouped[co, tap, ci]
        for (i, &v) in weight.iter().enumerate() {
            let (ci, co, tap) = (i / (channels * UP_TAPS), (i / UP_TAPS) % channels, i % UP_TAPS);
            regrouped[(co * UP_TAPS + tap) * channels + ci] = v;
        }
        Self { weight: regrouped, bias, channels }
    }

    /// Upsamples both images, centre-crops each to its skip's size, puts it before the skip.
    fn forward(&self, x: [FeatureMap; 2], skip: [FeatureMap; 2]) -> [FeatureMap; 2] {
        let [left_skip, right_skip] = skip;
        [self.forward_image(&x[0], left_skip), self.forward_image(&x[1], right_skip)]
    }

    fn forward_image(&self, x: &FeatureMap, skip: FeatureMap) -> FeatureMap {
        let c = self.channels;
        let (full_h, full_w) = ((x.h - 1) * UP_STRIDE + UP_KERNEL, (x.w - 1) * UP_STRIDE + UP_KERNEL);
        let crop = Crop { top: (full_h - skip.h) / 2, left: (full_w - skip.w) / 2, h: skip.h, w: skip.w };
        let plane = crop.h * crop.w;
        let mut data = buffers::zeros(c * plane + skip.data.len());
        let (up, rest) = data.split_at_mut(c * plane);
        buffers::copy(rest, &skip.data);
        up.par_chunks_mut(UP_CO_BLOCK * plane)
            .enumerate()
            .for_each_init(Vec::new, |taps, (b, planes)| self.upsample_block(x, b * UP_CO_BLOCK, planes, crop, taps));
        FeatureMap { data, h: crop.h, w: crop.w }
    }

    /// Output channels `co0..` (as many as `planes` holds) of the cropped output: per chunk of
    /// input rows, one GEMM gives every (channel, tap) product, which is scattered to output
    /// pixel (2y + ky, 2x + kx). `taps` is scratch.
    fn upsample_block(&self, x: &FeatureMap, co0: usize, planes: &mut [f32], crop: Crop, taps: &mut Vec<f32>) {
        let (c, h, w, hw) = (self.channels, x.h, x.w, x.hw());
        let plane = crop.h * crop.w;
        let n_co = planes.len() / plane;
        for (co, p) in planes.chunks_mut(plane).enumerate() {
            p.fill(self.bias[co0 + co]);
        }
        let chunk_rows = (UP_CHUNK_PIXELS / w).max(1);
        for y0 in (0..h).step_by(chunk_rows) {
            let rows = chunk_rows.min(h - y0);
            let cols = rows * w;
            taps.resize(n_co * UP_TAPS * cols, 0.0);
            let lhs = Operand::rows(&self.weight[co0 * UP_TAPS * c..], c);
            // Input rows y0.. of every channel: plane stride hw.
            let rhs = Operand { ptr: x.data[y0 * w..].as_ptr(), row_stride: hw, col_stride: 1 };
            // SAFETY: lhs holds n_co·9 rows of c weights from co0; rhs reads channel ci < c at
            // (y0·w + col) + ci·hw < c·hw; taps holds n_co·9 rows of cols values.
            unsafe { matmul(n_co * UP_TAPS, cols, c, taps.as_mut_ptr(), cols, lhs, rhs, Accumulate::Overwrite) };
            for (i, products) in taps.chunks_exact(cols).enumerate() {
                let (co, tap) = (i / UP_TAPS, i % UP_TAPS);
                scatter_tap(products, y0, rows, w, tap, crop, &mut planes[co * plane..(co + 1) * plane]);
            }
        }
    }
}

/// Adds tap (ky, kx)'s products of input rows `y0..y0+rows` (`rows × w`) to the cropped output
/// plane at (2y + ky − top, 2x + kx − left), where that lies inside the crop.
fn scatter_tap(products: &[f32], y0: usize, rows: usize, w: usize, tap: usize, crop: Crop, plane: &mut [f32]) {
    let (ky, kx) = (tap / UP_KERNEL, tap % UP_KERNEL);
    for (r, row) in products.chunks_exact(w).take(rows).enumerate() {
        let Some(oy) = (UP_STRIDE * (y0 + r) + ky).checked_sub(crop.top).filter(|&oy| oy < crop.h) else { continue };
        let out = &mut plane[oy * crop.w..(oy + 1) * crop.w];
        for (xx, &v) in row.iter().enumerate() {
            if let Some(ox) = (UP_STRIDE * xx + kx).checked_sub(crop.left).filter(|&ox| ox < crop.w) {
                out[ox] += v;
            }
        }
    }
}

/// The tokens of both images, host NCHW: `main` `[C, h, w]` and `context` `[C, h, ⌊w/2⌋]` each.
#[derive(Debug, Clone)]
pub struct Tokens {
    pub main: [FeatureMap; 2],
    pub context: [FeatureMap; 2],
}

/// 1×2 average pooling along the width (stride 2, the odd last column dropped).
fn pool_width(x: &FeatureMap) -> FeatureMap {
    let (h, w) = (x.h, x.w);
    let wc = w / 2;
    let mut data = Vec::with_capacity(x.channels() * h * wc);
    for row in x.data.chunks(w) {
        data.extend((0..wc).map(|i| (row[2 * i] + row[2 * i + 1]) / 2.0));
    }
    FeatureMap { data, h, w: wc }
}

#[derive(Debug, Clone)]
pub struct Tokenizer {
    bottle_neck: DenseBlock,
    up: Vec<TransitionUp>,
    dense_block: Vec<DenseBlock>,
    hidden_dim: usize,
}

impl Tokenizer {
    pub fn load(w: &mut WeightTaker, hidden_dim: usize) -> Result<Self> {
        let bottle_neck = DenseBlock::load(w, "tokenizer.bottle_neck", 128)?;
        let up =
            (0..2).map(|i| TransitionUp::load(w, &format!("tokenizer.up.{i}"), NEW_CHANNELS)).collect::<Result<_>>()?;
        // Inputs: upsampled 64 + skip (128 at 1/8, 64 at 1/4).
        let dense_block = [NEW_CHANNELS + 128, NEW_CHANNELS + 64]
            .iter()
            .enumerate()
            .map(|(i, &inp)| DenseBlock::load(w, &format!("tokenizer.dense_block.{i}"), inp))
            .collect::<Result<_>>()?;
        Ok(Self { bottle_neck, up, dense_block, hidden_dim })
    }

    pub fn forward(&self, features: &BackboneFeatures) -> Tokens {
        let per_image =
            |f: [FeatureMap; 2], block: &DenseBlock, keep: usize| f.map(|x| block.forward(x).last_channels(keep));
        let x = per_image(features.sixteenth.clone(), &self.bottle_neck, NEW_CHANNELS);
        let x = self.up[0].forward(x, features.eighth.clone());
        let x = per_image(x, &self.dense_block[0], NEW_CHANNELS);
        let x = self.up[1].forward(x, features.quarter.clone());
        let main = per_image(x, &self.dense_block[1], self.hidden_dim);
        let context = [pool_width(&main[0]), pool_width(&main[1])];
        Tokens { main, context }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    /// Naive `ConvTranspose2d(k3, s2, p0)` of one image (`x` `[ci, h, w]`, PyTorch weight
    /// `[ci, co, 3, 3]`), full `(2h+1) × (2w+1)` output, f64 sums.
    fn reference(x: &[f32], weight: &[f32], bias: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
        let (oh, ow) = (2 * h + 1, 2 * w + 1);
        let mut out: Vec<f64> = (0..c * oh * ow).map(|i| bias[i / (oh * ow)] as f64).collect();
        for ci in 0..c {
            for co in 0..c {
                for y in 0..h {
                    for xx in 0..w {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let v =
                                    x[(ci * h + y) * w + xx] as f64 * weight[((ci * c + co) * 3 + ky) * 3 + kx] as f64;
                                out[(co * oh + 2 * y + ky) * ow + 2 * xx + kx] += v;
                            }
                        }
                    }
                }
            }
        }
        out.into_iter().map(|v| v as f32).collect()
    }

    #[test]
    fn transposed_conv_matches_naive_reference_on_random_shapes() {
        // (channels, h, w, skip h, skip w): the tokenizer's 2× crops (odd and even skips),
        // a channel count that is not a multiple of the task block, inputs wider than a chunk.
        let shapes = [(4, 3, 5, 6, 10), (20, 5, 4, 11, 9), (3, 2, 1100, 4, 2199), (17, 1, 1, 2, 3)];
        for (seed, &(c, h, w, sh, sw)) in shapes.iter().enumerate() {
            let seed = seed as u64;
            let (weight, bias) = (noise(c * c * 9, 10 + seed), noise(c, 20 + seed));
            let up = TransitionUp::from_parts(&weight, bias.clone(), c);
            let x = FeatureMap { data: noise(c * h * w, seed), h, w };
            let skip = FeatureMap { data: noise(2 * sh * sw, 30 + seed), h: sh, w: sw };
            let got = up.forward_image(&x, skip.clone());
            assert_eq!((got.h, got.w, got.data.len()), (sh, sw, (c + 2) * sh * sw));
            let full = reference(&x.data, &weight, &bias, c, h, w);
            let (oh, ow) = (2 * h + 1, 2 * w + 1);
            let (top, left) = ((oh - sh) / 2, (ow - sw) / 2);
            for co in 0..c {
                for y in 0..sh {
                    for xx in 0..sw {
                        let (g, r) = (got.data[(co * sh + y) * sw + xx], full[(co * oh + top + y) * ow + left + xx]);
                        assert!(
                            (g - r).abs() <= 1e-5 * (1.0 + r.abs()),
                            "c={c} {h}x{w}→{sh}x{sw} at ({co},{y},{xx}): {g} vs {r}"
                        );
                    }
                }
            }
            assert_eq!(&got.data[c * sh * sw..], &skip.data[..], "the skip follows the upsampled channels");
        }
    }
}
