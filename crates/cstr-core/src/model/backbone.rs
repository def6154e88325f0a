//! SPP backbone: the contracting path of the feature extractor.
//!
//! Follows `module/feat_extractor_backbone.py` of the official CSTR code (itself after PSMNet):
//! three 3×3 convs (only the first strided), two stages of three torchvision BasicBlocks, and
//! four average-pooling branches on the 1/8 map resized to ⌈H/16⌉×⌈W/16⌉. BatchNorms use running
//! statistics and are folded into the convolution before them at load time.

//!
//! Runs on host planes, both images as one batch.

use cstr_kernels::par;
use rayon::prelude::*;

use super::blocks::{Conv2d, ConvSpec, FeatureMap, linear_taps, relu_in_place, zip_map_in_place};
use crate::error::Result;
use crate::weights::WeightTaker;
use cstr_kernels::{Isa, buffers};

/// torchvision `BasicBlock`: conv-bn-relu, conv-bn, plus the (optionally downsampled) input.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    conv1: Conv2d,
    conv2: Conv2d,
    downsample: Option<Conv2d>,
}

impl BasicBlock {
    fn load(w: &mut WeightTaker, p: &str, inp: usize, out: usize, stride: usize) -> Result<Self> {
        let conv1 = Conv2d::load_with_batch_norm(
            w,
            &format!("{p}.conv1"),
            &format!("{p}.bn1"),
            ConvSpec::new(inp, out, 3).stride(stride),
        )?;
        let conv2 =
            Conv2d::load_with_batch_norm(w, &format!("{p}.conv2"), &format!("{p}.bn2"), ConvSpec::new(out, out, 3))?;
        let downsample = if stride != 1 || inp != out {
            let spec = ConvSpec::new(inp, out, 1).stride(stride);
            Some(Conv2d::load_with_batch_norm(w, &format!("{p}.downsample.0"), &format!("{p}.downsample.1"), spec)?)
        } else {
            None
        };
        Ok(Self { conv1, conv2, downsample })
    }

    fn set_isa(&mut self, isa: Isa) {
        self.conv1.set_isa(isa);
        self.conv2.set_isa(isa);
        self.downsample.iter_mut().for_each(|c| c.set_isa(isa));
    }

    /// `relu(conv2(relu(conv1(x))) + identity)`, identity downsampled when the shape changes.
    fn forward(&self, x: Pair) -> Pair {
        let mut y = conv_pair(&self.conv2, &conv_pair_relu(&self.conv1, &x));
        let identity = match &self.downsample {
            Some(ds) => conv_pair(ds, &x),
            None => x,
        };
        zip_map_in_place("backbone.residual_add", &mut y.data, &identity.data, |o, i| (o + i).max(0.0));
        y
    }
}

/// Both images' planes, `[2, C, h, w]`: what a one-image step sees as `2C` planes.
type Pair = FeatureMap;

/// `conv` over both images of `x`, as one batch.
fn conv_pair(conv: &Conv2d, x: &Pair) -> Pair {
    let (data, h, w) = conv.forward_batch(&x.data, 2, x.h, x.w);
    FeatureMap { data, h, w }
}

/// [`conv_pair`] followed by a ReLU.
fn conv_pair_relu(conv: &Conv2d, x: &Pair) -> Pair {
    let mut y = conv_pair(conv, x);
    relu_in_place(&mut y.data);
    y
}

/// The two images of `x`, each its own map.
fn split_pair(x: Pair) -> [FeatureMap; 2] {
    let (h, w, half) = (x.h, x.w, x.data.len() / 2);
    let mut second = Vec::new();
    buffers::extend(&mut second, &x.data[half..]);
    let mut first = x.data;
    first.truncate(half);
    [FeatureMap { data: first, h, w }, FeatureMap { data: second, h, w }]
}

/// `[a, b]` in one new buffer, copied by the pool (a `clone` or `concat` is one thread's copy).
fn parallel_concat(a: &[f32], b: &[f32]) -> Vec<f32> {
    let mut data = Vec::with_capacity(a.len() + b.len());
    buffers::extend(&mut data, a);
    buffers::extend(&mut data, b);
    data
}

/// Three BasicBlocks, the first strided by 2.
fn load_stage(w: &mut WeightTaker, p: &str, inp: usize, out: usize) -> Result<Vec<BasicBlock>> {
    (0..3)
        .map(|i| {
            let (block_in, stride) = if i == 0 { (inp, 2) } else { (out, 1) };
            BasicBlock::load(w, &format!("{p}.{i}"), block_in, out, stride)
        })
        .collect()
}

/// Pooling kernels of `branch1` … `branch4`.
const SPP_KERNELS: [usize; 4] = [16, 8, 4, 2];

/// The backbone's three outputs for both images (left first).
#[derive(Debug, Clone)]
pub struct BackboneFeatures {
    /// `[64, ⌈H/4⌉, ⌈W/4⌉]` each
    pub quarter: [FeatureMap; 2],
    /// `[128, ⌈H/8⌉, ⌈W/8⌉]` each
    pub eighth: [FeatureMap; 2],
    /// `[128, ⌈H/16⌉, ⌈W/16⌉]` each: the four SPP branches, 32 channels each.
    pub sixteenth: [FeatureMap; 2],
}

/// k×k average pooling with stride k, no padding (the remainder rows/columns dropped).
fn avg_pool(x: &FeatureMap, k: usize) -> FeatureMap {
    let (oh, ow) = (x.h / k, x.w / k);
    let inv = 1.0 / (k * k) as f32;
    let mut data = vec![0f32; x.channels() * oh * ow];
    par::for_each("backbone.avg_pool", data.par_chunks_mut(oh * ow).zip(x.data.par_chunks(x.hw())), |(out, plane)| {
        for (oy, out_row) in out.chunks_mut(ow).enumerate() {
            for (ox, o) in out_row.iter_mut().enumerate() {
                let sum: f32 = (0..k).map(|dy| plane[(oy * k + dy) * x.w + ox * k..][..k].iter().sum::<f32>()).sum();
                *o = sum * inv;
            }
        }
    });
    FeatureMap { data, h: oh, w: ow }
}

/// Bilinear resize (`align_corners=False`): along the width, then along the height.
fn resize_bilinear(x: &FeatureMap, oh: usize, ow: usize) -> FeatureMap {
    let (tw, th) = (linear_taps(x.w, ow), linear_taps(x.h, oh));
    let mut data = vec![0f32; x.channels() * oh * ow];
    par::for_each(
        "backbone.resize_bilinear",
        data.par_chunks_mut(oh * ow).zip(x.data.par_chunks(x.hw())),
        |(out, plane)| {
            let along_w: Vec<f32> = plane
                .chunks(x.w)
                .flat_map(|row| tw.iter().map(move |&(a, b, l)| ((1.0 - l) * row[a] as f64 + l * row[b] as f64) as f32))
                .collect();
            for (out_row, &(a, b, l)) in out.chunks_mut(ow).zip(&th) {
                let (ra, rb) = (&along_w[a * ow..][..ow], &along_w[b * ow..][..ow]);
                for ((o, &va), &vb) in out_row.iter_mut().zip(ra).zip(rb) {
                    *o = ((1.0 - l) * va as f64 + l * vb as f64) as f32;
                }
            }
        },
    );
    FeatureMap { data, h: oh, w: ow }
}

#[derive(Debug, Clone)]
pub struct SppBackbone {
    /// `in_conv.{0,3,6}` with their BatchNorms `in_conv.{1,4,7}`.
    in_conv: Vec<Conv2d>,
    resblock_1: Vec<BasicBlock>,
    resblock_2: Vec<BasicBlock>,
    /// `branch{1..4}.1` with BatchNorm `branch{1..4}.2`.
    branches: Vec<Conv2d>,
}

impl SppBackbone {
    pub fn load(w: &mut WeightTaker) -> Result<Self> {
        let in_specs = [ConvSpec::new(3, 16, 3).stride(2), ConvSpec::new(16, 16, 3), ConvSpec::new(16, 32, 3)];
        let in_conv = in_specs
            .iter()
            .enumerate()
            .map(|(i, spec)| {
                let (conv, bn) = (format!("backbone.in_conv.{}", 3 * i), format!("backbone.in_conv.{}", 3 * i + 1));
                Conv2d::load_with_batch_norm(w, &conv, &bn, *spec)
            })
            .collect::<Result<_>>()?;
        let resblock_1 = load_stage(w, "backbone.resblock_1", 32, 64)?;
        let resblock_2 = load_stage(w, "backbone.resblock_2", 64, 128)?;
        let branches = (1..=4)
            .map(|b| {
                let (conv, bn) = (format!("backbone.branch{b}.1"), format!("backbone.branch{b}.2"));
                Conv2d::load_with_batch_norm(w, &conv, &bn, ConvSpec::new(128, 32, 1))
            })
            .collect::<Result<_>>()?;
        Ok(Self { in_conv, resblock_1, resblock_2, branches })
    }

    pub fn set_isa(&mut self, isa: Isa) {
        self.in_conv.iter_mut().chain(&mut self.branches).for_each(|c| c.set_isa(isa));
        self.resblock_1.iter_mut().chain(&mut self.resblock_2).for_each(|b| b.set_isa(isa));
    }

    /// Both images, `[3, h, w]` each (normalised; h and w at least
    /// [`super::MIN_INPUT_SIZE`]), as one batch of two: every convolution is one parallel loop
    /// over both images' tiles, twice the tasks of one image (the per-plane steps take the
    /// pair's planes as they come).
    pub fn forward(&self, left: &[f32], right: &[f32], h: usize, w: usize) -> BackboneFeatures {
        let (h16, w16) = (h.div_ceil(16), w.div_ceil(16));
        let x = FeatureMap { data: parallel_concat(left, right), h, w };
        let half = self.in_conv.iter().fold(x, |x, conv| conv_pair_relu(conv, &x));
        let quarter = self.resblock_1.iter().fold(half, |x, b| b.forward(x));
        // The 1/4 map is an output too: the 1/8 path goes on from a copy made by the pool.
        let kept = FeatureMap { data: parallel_concat(&quarter.data, &[]), ..quarter };
        let eighth = self.resblock_2.iter().fold(kept, |x, b| b.forward(x));
        // Each image's pyramid is its four branches' 32 channels in turn.
        let mut pyramids = [Vec::new(), Vec::new()];
        for (&k, conv) in SPP_KERNELS.iter().zip(&self.branches) {
            let branch = resize_bilinear(&conv_pair_relu(conv, &avg_pool(&eighth, k)), h16, w16);
            for (pyramid, image) in pyramids.iter_mut().zip(branch.data.chunks(branch.data.len() / 2)) {
                buffers::extend(pyramid, image);
            }
        }
        let [p0, p1] = pyramids;
        BackboneFeatures {
            quarter: split_pair(quarter),
            eighth: split_pair(eighth),
            sixteenth: [FeatureMap { data: p0, h: h16, w: w16 }, FeatureMap { data: p1, h: h16, w: w16 }],
        }
    }
}
