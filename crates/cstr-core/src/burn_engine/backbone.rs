//! SPP backbone: the contracting path of the feature extractor.
//!
//! Follows `module/feat_extractor_backbone.py` of the official CSTR code (itself after PSMNet):
//! three 3×3 convs (only the first strided), two stages of three torchvision BasicBlocks, and
//! four average-pooling branches on the 1/8 map resized (bilinear, `align_corners=False`) to
//! ⌈H/16⌉×⌈W/16⌉. BatchNorms use running statistics and are folded into the convolution before
//! them at load time.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::relu;
use burn::tensor::module::{avg_pool2d, interpolate};
use burn::tensor::ops::{AvgPoolOptions, InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};

use super::load::{ConvSpec, conv_batch_norm};
use crate::error::Result;
use crate::weights::WeightTaker;

/// torchvision `BasicBlock`: conv-bn-relu, conv-bn, plus the (optionally downsampled) input.
#[derive(Module, Debug)]
pub struct BasicBlock {
    conv1: Conv2d,
    conv2: Conv2d,
    downsample: Option<Conv2d>,
}

impl BasicBlock {
    fn load(w: &mut WeightTaker, p: &str, inp: usize, out: usize, stride: usize, device: &Device) -> Result<Self> {
        let spec1 = ConvSpec::new(inp, out, 3).stride(stride);
        let conv1 = conv_batch_norm(w, &format!("{p}.conv1"), spec1, device)?;
        let spec2 = ConvSpec::new(out, out, 3);
        let conv2 = conv_batch_norm(w, &format!("{p}.conv2"), spec2, device)?;
        let downsample = if stride != 1 || inp != out {
            let spec = ConvSpec::new(inp, out, 1).stride(stride);
            Some(conv_batch_norm(w, &format!("{p}.downsample"), spec, device)?)
        } else {
            None
        };
        Ok(Self { conv1, conv2, downsample })
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(ds) => ds.forward(x.clone()),
            None => x.clone(),
        };
        relu(self.conv2.forward(relu(self.conv1.forward(x))) + identity)
    }
}

/// Three BasicBlocks, the first strided by 2.
fn load_stage(w: &mut WeightTaker, p: &str, inp: usize, out: usize, device: &Device) -> Result<Vec<BasicBlock>> {
    (0..3)
        .map(|i| {
            let (block_in, stride) = if i == 0 { (inp, 2) } else { (out, 1) };
            BasicBlock::load(w, &format!("{p}.{i}"), block_in, out, stride, device)
        })
        .collect()
}

/// Pooling kernels of `branch1` … `branch4`.
const SPP_KERNELS: [usize; 4] = [16, 8, 4, 2];

/// The backbone's three outputs for a batch of images.
#[derive(Debug, Clone)]
pub struct BackboneFeatures {
    /// `[N, 64, ⌈H/4⌉, ⌈W/4⌉]`
    pub quarter: Tensor<4>,
    /// `[N, 128, ⌈H/8⌉, ⌈W/8⌉]`
    pub eighth: Tensor<4>,
    /// `[N, 128, ⌈H/16⌉, ⌈W/16⌉]`: the four SPP branches, 32 channels each.
    pub sixteenth: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct SppBackbone {
    /// Official `in_conv.{0,3,6}` with their BatchNorms `in_conv.{1,4,7}`.
    in_conv: Vec<Conv2d>,
    resblock_1: Vec<BasicBlock>,
    resblock_2: Vec<BasicBlock>,
    /// Official `branch{1..4}.1` with BatchNorm `branch{1..4}.2`.
    branches: Vec<Conv2d>,
}

impl SppBackbone {
    pub fn load(w: &mut WeightTaker, device: &Device) -> Result<Self> {
        let in_specs = [ConvSpec::new(3, 16, 3).stride(2), ConvSpec::new(16, 16, 3), ConvSpec::new(16, 32, 3)];
        let in_conv = in_specs
            .iter()
            .enumerate()
            .map(|(i, spec)| conv_batch_norm(w, &format!("backbone.in_conv.{i}"), *spec, device))
            .collect::<Result<_>>()?;
        let resblock_1 = load_stage(w, "backbone.resblock_1", 32, 64, device)?;
        let resblock_2 = load_stage(w, "backbone.resblock_2", 64, 128, device)?;
        let branches = (0..4)
            .map(|b| conv_batch_norm(w, &format!("backbone.branches.{b}"), ConvSpec::new(128, 32, 1), device))
            .collect::<Result<_>>()?;
        Ok(Self { in_conv, resblock_1, resblock_2, branches })
    }

    /// `x`: `[N, 3, H, W]` normalised images, H and W at least [`super::MIN_INPUT_SIZE`].
    pub fn forward(&self, x: Tensor<4>) -> BackboneFeatures {
        let [_, _, h, w] = x.dims();
        let half = self.in_conv.iter().fold(x, |x, conv| relu(conv.forward(x)));
        let quarter = self.resblock_1.iter().fold(half, |x, b| b.forward(x));
        let eighth = self.resblock_2.iter().fold(quarter.clone(), |x, b| b.forward(x));
        let resize = InterpolateOptions::new(InterpolateMode::Bilinear)
            .with_align_corners(false)
            .with_output_size([h.div_ceil(16), w.div_ceil(16)]);
        let pyramid = SPP_KERNELS
            .iter()
            .zip(&self.branches)
            .map(|(&k, conv)| {
                let pooled = avg_pool2d(eighth.clone(), AvgPoolOptions::new([k, k]));
                interpolate(relu(conv.forward(pooled)), resize.clone())
            })
            .collect();
        BackboneFeatures { quarter, eighth, sixteenth: Tensor::cat(pyramid, 1) }
    }
}
