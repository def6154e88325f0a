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

use cstr_kernels::conv::transposed::{ConvTranspose3x3S2, Crop};
use cstr_kernels::{Isa, buffers};

use super::backbone::BackboneFeatures;
use super::blocks::{Affine, Conv2d, ConvSpec, FeatureMap};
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

    fn set_isa(&mut self, isa: Isa) {
        for layer in &mut self.layers {
            layer.conv1.set_isa(isa);
            layer.conv2.set_isa(isa);
        }
    }
}

/// `ConvTranspose2d(C, C, k3, s2, p0)` on host planes, centre-cropped, then the skip.
#[derive(Debug, Clone)]
struct TransitionUp {
    conv_trans: ConvTranspose3x3S2,
}

impl TransitionUp {
    fn load(w: &mut WeightTaker, p: &str, channels: usize) -> Result<Self> {
        let weight = w.take(&format!("{p}.convTrans.weight"), &[channels, channels, 3, 3])?;
        let bias = w.take(&format!("{p}.convTrans.bias"), &[channels])?;
        Ok(Self { conv_trans: ConvTranspose3x3S2::new(&weight, bias, channels) })
    }

    /// Upsamples both images, centre-crops each to its skip's size, puts it before the skip.
    fn forward(&self, x: [FeatureMap; 2], skip: [FeatureMap; 2]) -> [FeatureMap; 2] {
        let [left_skip, right_skip] = skip;
        [self.forward_image(&x[0], left_skip), self.forward_image(&x[1], right_skip)]
    }

    fn forward_image(&self, x: &FeatureMap, skip: FeatureMap) -> FeatureMap {
        let crop = Crop::centred(x.h, x.w, skip.h, skip.w);
        let upsampled = self.conv_trans.channels() * crop.h * crop.w;
        let mut data = buffers::zeros(upsampled + skip.data.len());
        let (up, rest) = data.split_at_mut(upsampled);
        buffers::copy(rest, &skip.data);
        self.conv_trans.forward_cropped(&x.data, x.h, x.w, crop, up);
        FeatureMap { data, h: crop.h, w: crop.w }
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

    pub fn set_isa(&mut self, isa: Isa) {
        self.bottle_neck.set_isa(isa);
        self.dense_block.iter_mut().for_each(|b| b.set_isa(isa));
        self.up.iter_mut().for_each(|u| u.conv_trans.set_isa(isa));
    }
}
