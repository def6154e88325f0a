//! Tokenizer: the expanding path of the feature extractor.
//!
//! Follows `module/feat_extractor_tokenizer.py`: torchvision `_DenseBlock`s (4 layers, growth 16,
//! bottleneck 4×) joined by `ConvTranspose2d(k3, s2, p0)` + centre crop to the skip's size. The
//! bottleneck and the middle block pass on only their newest 64 channels; the last block keeps
//! its last 128, which include 64 channels of the 1/4 backbone skip. The context path's input is
//! that output average-pooled 1×2 along the width.

//!
//! Runs on host planes, one image at a time (the dense blocks append channels in place);
//! only the strided transposed convolutions go through burn.

use burn::tensor::module::conv_transpose2d;
use burn::tensor::ops::ConvTransposeOptions;
use burn::tensor::{Device, Tensor};

use super::backbone::BackboneFeatures;
use super::blocks::{tensor, Affine, Conv2d, ConvSpec, FeatureMap};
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
            conv1: Conv2d::load_with_batch_norm(w, &format!("{p}.conv1"), &format!("{p}.norm2"), ConvSpec::new(inp, BOTTLENECK, 1))?,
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
            x.data.extend_from_slice(&new);
        }
        x
    }
}

#[derive(Debug, Clone)]
struct TransitionUp {
    weight: Tensor<4>,
    bias: Tensor<1>,
}

impl TransitionUp {
    fn load(w: &mut WeightTaker, p: &str, channels: usize, device: &Device) -> Result<Self> {
        let weight = w.take(&format!("{p}.convTrans.weight"), &[channels, channels, 3, 3])?;
        let bias = w.take(&format!("{p}.convTrans.bias"), &[channels])?;
        Ok(Self {
            weight: tensor(weight, [channels, channels, 3, 3], device),
            bias: tensor(bias, [channels], device),
        })
    }

    /// Upsamples both images, centre-crops each to its skip's size, puts it before the skip.
    fn forward(&self, x: [FeatureMap; 2], skip: [FeatureMap; 2]) -> [FeatureMap; 2] {
        let [left, right] = x;
        let (h, w, c) = (left.h, left.w, left.channels());
        let device = self.weight.device();
        let input = tensor([left.data, right.data].concat(), [2, c, h, w], &device);
        let options = ConvTransposeOptions::new([2, 2], [0, 0], [0, 0], [1, 1], 1);
        let up = conv_transpose2d(input, self.weight.clone(), Some(self.bias.clone()), options);
        let [_, _, uh, uw] = up.dims();
        let (sh, sw) = (skip[0].h, skip[0].w);
        let cropped = FeatureMap::pair(up.narrow(2, (uh - sh) / 2, sh).narrow(3, (uw - sw) / 2, sw));
        let [a, b] = cropped;
        let [sa, sb] = skip;
        [FeatureMap { data: [a.data, sa.data].concat(), h: sh, w: sw }, FeatureMap { data: [b.data, sb.data].concat(), h: sh, w: sw }]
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
    pub fn load(w: &mut WeightTaker, hidden_dim: usize, device: &Device) -> Result<Self> {
        let bottle_neck = DenseBlock::load(w, "tokenizer.bottle_neck", 128)?;
        let up = (0..2)
            .map(|i| TransitionUp::load(w, &format!("tokenizer.up.{i}"), NEW_CHANNELS, device))
            .collect::<Result<_>>()?;
        // Inputs: upsampled 64 + skip (128 at 1/8, 64 at 1/4).
        let dense_block = [NEW_CHANNELS + 128, NEW_CHANNELS + 64]
            .iter()
            .enumerate()
            .map(|(i, &inp)| DenseBlock::load(w, &format!("tokenizer.dense_block.{i}"), inp))
            .collect::<Result<_>>()?;
        Ok(Self {
            bottle_neck,
            up,
            dense_block,
            hidden_dim,
        })
    }

    pub fn forward(&self, features: &BackboneFeatures) -> Tokens {
        let per_image = |f: [FeatureMap; 2], block: &DenseBlock, keep: usize| f.map(|x| block.forward(x).last_channels(keep));
        let x = per_image(features.sixteenth.clone(), &self.bottle_neck, NEW_CHANNELS);
        let x = self.up[0].forward(x, features.eighth.clone());
        let x = per_image(x, &self.dense_block[0], NEW_CHANNELS);
        let x = self.up[1].forward(x, features.quarter.clone());
        let main = per_image(x, &self.dense_block[1], self.hidden_dim);
        let context = [pool_width(&main[0]), pool_width(&main[1])];
        Tokens { main, context }
    }
}
