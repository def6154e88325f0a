//! Tokenizer: the expanding path of the feature extractor.
//!
//! Follows `module/feat_extractor_tokenizer.py`: torchvision `_DenseBlock`s (4 layers, growth 16,
//! bottleneck 4×) joined by `ConvTranspose2d(k3, s2, p0)` + centre crop to the skip's size. The
//! bottleneck and the middle block pass on only their newest 64 channels; the last block keeps
//! its last 128, which include 64 channels of the 1/4 backbone skip. The context path's input is
//! that output average-pooled 1×2 along the width.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::tensor::activation::relu;
use burn::tensor::module::avg_pool2d;
use burn::tensor::ops::AvgPoolOptions;
use burn::tensor::{Device, Tensor};

use super::backbone::BackboneFeatures;
use super::load::{ConvSpec, batch_norm_affine, conv, conv_batch_norm, conv_transpose};
use crate::error::Result;
use crate::weights::WeightTaker;

const LAYERS_PER_BLOCK: usize = 4;
const GROWTH: usize = 16;
const BOTTLENECK: usize = 4 * GROWTH;
/// Channels a dense block adds: what the bottleneck and middle block pass on.
const NEW_CHANNELS: usize = LAYERS_PER_BLOCK * GROWTH;

/// torchvision `_DenseLayer`: BN-ReLU-conv1×1-BN-ReLU-conv3×3 (`norm2` folded into `conv1`;
/// `norm1` follows a concatenation, so it stays a per-channel scale and shift).
#[derive(Module, Debug)]
struct DenseLayer {
    norm1_scale: Param<Tensor<4>>,
    norm1_shift: Param<Tensor<4>>,
    conv1: Conv2d,
    conv2: Conv2d,
}

impl DenseLayer {
    fn load(w: &mut WeightTaker, p: &str, inp: usize, device: &Device) -> Result<Self> {
        let (norm1_scale, norm1_shift) = batch_norm_affine(w, &format!("{p}.norm1"), inp, device)?;
        let spec1 = ConvSpec::new(inp, BOTTLENECK, 1);
        Ok(Self {
            norm1_scale,
            norm1_shift,
            conv1: conv_batch_norm(w, &format!("{p}.conv1"), spec1, device)?,
            conv2: conv(w, &format!("{p}.conv2"), ConvSpec::new(BOTTLENECK, GROWTH, 3), false, device)?,
        })
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let normed = relu(x * self.norm1_scale.val() + self.norm1_shift.val());
        self.conv2.forward(relu(self.conv1.forward(normed)))
    }
}

/// torchvision `_DenseBlock`: each layer sees the concatenation of the input and all new maps.
#[derive(Module, Debug)]
struct DenseBlock {
    layers: Vec<DenseLayer>,
}

impl DenseBlock {
    fn load(w: &mut WeightTaker, p: &str, inp: usize, device: &Device) -> Result<Self> {
        let layers = (0..LAYERS_PER_BLOCK)
            .map(|i| DenseLayer::load(w, &format!("{p}.layers.{i}"), inp + i * GROWTH, device))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// Returns `[input, new1, …, new4]` concatenated on channels.
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.layers.iter().fold(x, |features, layer| {
            let new = layer.forward(features.clone());
            Tensor::cat(vec![features, new], 1)
        })
    }
}

/// Keeps the last `n` channels of an NCHW tensor.
fn last_channels(x: Tensor<4>, n: usize) -> Tensor<4> {
    let c = x.dims()[1];
    x.narrow(1, c - n, n)
}

/// `TransitionUp`: transposed conv ×2, centre crop to the skip, then `[upsampled, skip]`.
#[derive(Module, Debug)]
struct TransitionUp {
    conv_trans: ConvTranspose2d,
}

impl TransitionUp {
    fn load(w: &mut WeightTaker, p: &str, channels: usize, device: &Device) -> Result<Self> {
        Ok(Self { conv_trans: conv_transpose(w, &format!("{p}.conv_trans"), channels, 3, 2, device)? })
    }

    fn forward(&self, x: Tensor<4>, skip: Tensor<4>) -> Tensor<4> {
        let up = self.conv_trans.forward(x);
        let [_, _, uh, uw] = up.dims();
        let [_, _, sh, sw] = skip.dims();
        let cropped = up.narrow(2, (uh - sh) / 2, sh).narrow(3, (uw - sw) / 2, sw);
        Tensor::cat(vec![cropped, skip], 1)
    }
}

/// Tokenizer outputs for a batch of images.
#[derive(Debug, Clone)]
pub struct Tokens {
    /// `[N, C, ⌈H/4⌉, ⌈W/4⌉]`: main matching path input.
    pub main: Tensor<4>,
    /// `[N, C, ⌈H/4⌉, ⌊⌈W/4⌉/2⌋]`: context path input.
    pub context: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct Tokenizer {
    bottle_neck: DenseBlock,
    up: Vec<TransitionUp>,
    dense_block: Vec<DenseBlock>,
    hidden_dim: usize,
}

impl Tokenizer {
    pub fn load(w: &mut WeightTaker, hidden_dim: usize, device: &Device) -> Result<Self> {
        let bottle_neck = DenseBlock::load(w, "tokenizer.bottle_neck", 128, device)?;
        let up = (0..2)
            .map(|i| TransitionUp::load(w, &format!("tokenizer.up.{i}"), NEW_CHANNELS, device))
            .collect::<Result<_>>()?;
        // Inputs: upsampled 64 + skip (128 at 1/8, 64 at 1/4).
        let dense_block = [NEW_CHANNELS + 128, NEW_CHANNELS + 64]
            .iter()
            .enumerate()
            .map(|(i, &inp)| DenseBlock::load(w, &format!("tokenizer.dense_block.{i}"), inp, device))
            .collect::<Result<_>>()?;
        Ok(Self { bottle_neck, up, dense_block, hidden_dim })
    }

    pub fn forward(&self, features: &BackboneFeatures) -> Tokens {
        let x = last_channels(self.bottle_neck.forward(features.sixteenth.clone()), NEW_CHANNELS);
        let x = self.dense_block[0].forward(self.up[0].forward(x, features.eighth.clone()));
        let x = last_channels(x, NEW_CHANNELS);
        let x = self.dense_block[1].forward(self.up[1].forward(x, features.quarter.clone()));
        let main = last_channels(x, self.hidden_dim);
        let context = avg_pool2d(main.clone(), AvgPoolOptions::new([1, 2]));
        Tokens { main, context }
    }
}
