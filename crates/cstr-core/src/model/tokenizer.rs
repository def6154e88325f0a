//! Tokenizer: the expanding path of the feature extractor.
//!
//! Follows `module/feat_extractor_tokenizer.py`: torchvision `_DenseBlock`s (4 layers, growth 16,
//! bottleneck 4×) joined by `ConvTranspose2d(k3, s2, p0)` + centre crop to the skip's size. The
//! bottleneck and the middle block pass on only their newest 64 channels; the last block keeps
//! its last 128, which include 64 channels of the 1/4 backbone skip. The context path's input is
//! that output average-pooled 1×2 along the width.
//!
//! Runs on host planes, one image at a time, with no copy of a whole tensor on the calling
//! thread: a dense block reads its input as a list of channel planes (the upsampled map and the
//! skip are never concatenated) and its layers write their new channels straight into the one
//! buffer the block hands on, so nothing is appended, reallocated or cut off. The transposed
//! convolutions are one GEMM per block of output channels and chunk of input rows, scattered
//! by tap.

use cstr_kernels::conv::transposed::{ConvTranspose3x3S2, Crop};
use cstr_kernels::{Isa, buffers, par};
use rayon::prelude::*;

use super::backbone::BackboneFeatures;
use super::blocks::{Affine, Conv2d, ConvSpec, FeatureMap};
use super::transformer::PairFeatures;
use crate::error::Result;
use crate::weights::WeightTaker;

const LAYERS_PER_BLOCK: usize = 4;
const GROWTH: usize = 16;
const BOTTLENECK: usize = 4 * GROWTH;
/// Channels a dense block adds: what the bottleneck and middle block pass on.
const NEW_CHANNELS: usize = LAYERS_PER_BLOCK * GROWTH;
/// Channels of the 1/4 backbone skip that the last dense block reads.
const QUARTER_SKIP: usize = 64;
/// Pixels per tile of the channels-last transpose: a `[pixels, C]` tile stays in L1 while
/// every plane is read in order.
const TRANSPOSE_PIXELS: usize = 32;

/// Buffers the dense layers reuse (one set for a whole forward pass, grown to the largest
/// layer): the normalised input and the bottleneck.
#[derive(Debug, Default)]
struct Scratch {
    normed: Vec<f32>,
    bottleneck: Vec<f32>,
}

/// The first `len` values of `buf`, grown (zeroed in parallel) where it is shorter.
fn prefix(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buf.len() < len {
        buffers::resize_zeroed(buf, len);
    }
    &mut buf[..len]
}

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

    /// The layer's GROWTH new channels of the input `planes` (`h × w` each) into `out`; the
    /// second ReLU is done by conv1 as it writes.
    fn forward(&self, planes: &[&[f32]], h: usize, w: usize, scratch: &mut Scratch, out: &mut [f32]) {
        let hw = h * w;
        let normed = prefix(&mut scratch.normed, planes.len() * hw);
        self.norm1.forward_relu_into(planes, normed);
        let bottleneck = prefix(&mut scratch.bottleneck, BOTTLENECK * hw);
        self.conv1.forward_same_into(normed, h, w, true, bottleneck);
        self.conv2.forward_same_into(bottleneck, h, w, false, out);
    }
}

#[derive(Debug, Clone)]
struct DenseBlock {
    layers: Vec<DenseLayer>,
    /// Channels of the block's input.
    inp: usize,
}

impl DenseBlock {
    fn load(w: &mut WeightTaker, p: &str, inp: usize) -> Result<Self> {
        let layers = (0..LAYERS_PER_BLOCK)
            .map(|i| DenseLayer::load(w, &format!("{p}.denselayer{}", i + 1), inp + i * GROWTH))
            .collect::<Result<_>>()?;
        Ok(Self { layers, inp })
    }

    /// The most channels one of its layers reads (the last one's input).
    fn widest_input(&self) -> usize {
        self.inp + (self.layers.len() - 1) * GROWTH
    }

    /// Every layer's new channels, in order, into `new` (`[NEW_CHANNELS, h, w]`): what the
    /// block appends to its input, which is the channels of `input` (whole `h × w` planes) in
    /// order. Layer i reads the input's planes and the new ones of layers before it.
    fn forward(&self, input: &[&[f32]], h: usize, w: usize, scratch: &mut Scratch, new: &mut [f32]) {
        let hw = h * w;
        let mut planes: Vec<&[f32]> = input.iter().flat_map(|x| x.chunks_exact(hw)).collect();
        assert_eq!(planes.len(), self.inp, "dense block input channels");
        assert_eq!(new.len(), self.layers.len() * GROWTH * hw, "dense block output size");
        let mut rest = new;
        for layer in &self.layers {
            let (out, tail) = rest.split_at_mut(GROWTH * hw);
            layer.forward(&planes, h, w, scratch, out);
            let out: &[f32] = out;
            planes.extend(out.chunks_exact(hw));
            rest = tail;
        }
    }

    /// The block's new channels as a map of their own.
    fn forward_new(&self, input: &[&[f32]], h: usize, w: usize, scratch: &mut Scratch) -> FeatureMap {
        let mut data = buffers::zeros(self.layers.len() * GROWTH * h * w);
        self.forward(input, h, w, scratch, &mut data);
        FeatureMap { data, h, w }
    }

    fn set_isa(&mut self, isa: Isa) {
        for layer in &mut self.layers {
            layer.conv1.set_isa(isa);
            layer.conv2.set_isa(isa);
        }
    }
}

/// `ConvTranspose2d(C, C, k3, s2, p0)` on host planes, centre-cropped to the skip's size (the
/// skip itself is not copied: the next dense block reads it where it is).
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

    /// `x` upsampled and centre-cropped to `h × w`.
    fn forward(&self, x: &FeatureMap, h: usize, w: usize) -> FeatureMap {
        let crop = Crop::centred(x.h, x.w, h, w);
        let mut data = buffers::zeros(self.conv_trans.channels() * crop.h * crop.w);
        self.conv_trans.forward_cropped(&x.data, x.h, x.w, crop, &mut data);
        FeatureMap { data, h: crop.h, w: crop.w }
    }
}

/// The tokens of both images, host NCHW: `main` `[C, h, w]` and `context` `[C, h, ⌊w/2⌋]` each.
#[derive(Debug, Clone)]
pub struct Tokens {
    pub main: [FeatureMap; 2],
    pub context: [FeatureMap; 2],
}

impl Tokens {
    /// The main and context tokens of both images channels-last, `[2, h, w, C]` each: the
    /// layout the transformer reads.
    pub fn channels_last(&self) -> (PairFeatures, PairFeatures) {
        (channels_last(&self.main), channels_last(&self.context))
    }
}

/// `[C, h, w]` maps of both images as `[2, h, w, C]`: one loop over both, in runs of pixels
/// sized for about four tasks per thread of the pool.
fn channels_last(images: &[FeatureMap; 2]) -> PairFeatures {
    let (c, h, w) = (images[0].channels(), images[0].h, images[0].w);
    let hw = h * w;
    let mut data = buffers::zeros(2 * hw * c);
    if !data.is_empty() {
        let run = hw.div_ceil(2 * par::threads()).max(1);
        let runs = data.par_chunks_mut(hw * c).zip(images.par_iter()).flat_map(|(image, planes)| {
            image.par_chunks_mut(run * c).enumerate().map(move |(i, out)| (planes, i, out))
        });
        par::for_each("model.channels_last", runs, |(planes, i, out)| transpose_run(&planes.data, hw, i * run, out, c));
    }
    PairFeatures::new(data, h, w, c)
}

/// Pixels `first..` of the planes `[c, hw]` into `out` (`[pixels, c]`), a tile of
/// [`TRANSPOSE_PIXELS`] at a time.
fn transpose_run(planes: &[f32], hw: usize, first: usize, out: &mut [f32], c: usize) {
    for (t, tile) in out.chunks_mut(TRANSPOSE_PIXELS * c).enumerate() {
        let (start, pixels) = (first + t * TRANSPOSE_PIXELS, tile.len() / c);
        for ch in 0..c {
            let src = &planes[ch * hw + start..][..pixels];
            src.iter().enumerate().for_each(|(i, &v)| tile[i * c + ch] = v);
        }
    }
}

/// 1×2 average pooling along the width (stride 2, the odd last column dropped), in tasks of
/// whole rows sized for the pool.
fn pool_width(x: &FeatureMap) -> FeatureMap {
    let (h, w) = (x.h, x.w);
    let wc = w / 2;
    let rows = x.channels() * h;
    let mut data = buffers::zeros(rows * wc);
    if wc > 0 {
        let rows_per_task = rows.div_ceil(4 * par::threads()).max(1);
        par::for_each(
            "tokenizer.pool_width",
            data.par_chunks_mut(rows_per_task * wc).zip(x.data.par_chunks(rows_per_task * w)),
            |(out, input)| {
                for (o, row) in out.chunks_exact_mut(wc).zip(input.chunks_exact(w)) {
                    o.iter_mut().enumerate().for_each(|(i, o)| *o = (row[2 * i] + row[2 * i + 1]) / 2.0);
                }
            },
        );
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
        let dense_block = [NEW_CHANNELS + 128, NEW_CHANNELS + QUARTER_SKIP]
            .iter()
            .enumerate()
            .map(|(i, &inp)| DenseBlock::load(w, &format!("tokenizer.dense_block.{i}"), inp))
            .collect::<Result<_>>()?;
        // The last block's output keeps its new channels and the skip's last ones.
        assert!(
            (NEW_CHANNELS..=NEW_CHANNELS + QUARTER_SKIP).contains(&hidden_dim),
            "a hidden size of {hidden_dim}: the tokens are the last block's {NEW_CHANNELS} new channels and up to \
             {QUARTER_SKIP} of the skip's"
        );
        Ok(Self { bottle_neck, up, dense_block, hidden_dim })
    }

    pub fn forward(&self, features: &BackboneFeatures) -> Tokens {
        let mut scratch = Scratch::default();
        self.reserve(&mut scratch, features);
        let main = [0, 1].map(|i| {
            self.forward_image([&features.sixteenth[i], &features.eighth[i], &features.quarter[i]], &mut scratch)
        });
        let context = [pool_width(&main[0]), pool_width(&main[1])];
        Tokens { main, context }
    }

    /// Grows `scratch` once to the largest layer's needs, so that no later layer reallocates
    /// (and copies) it.
    fn reserve(&self, scratch: &mut Scratch, features: &BackboneFeatures) {
        let blocks = [
            (&self.bottle_neck, features.sixteenth[0].hw()),
            (&self.dense_block[0], features.eighth[0].hw()),
            (&self.dense_block[1], features.quarter[0].hw()),
        ];
        let normed = blocks.iter().map(|(block, hw)| block.widest_input() * hw).max().unwrap_or(0);
        let bottleneck = blocks.iter().map(|(_, hw)| BOTTLENECK * hw).max().unwrap_or(0);
        prefix(&mut scratch.normed, normed);
        prefix(&mut scratch.bottleneck, bottleneck);
    }

    /// One image's main tokens from its 1/16, 1/8 and 1/4 features: the last `hidden_dim`
    /// channels of the last block's [upsampled, skip, new], i.e. the skip's last channels and
    /// the new ones, which that block writes in place behind the copied skip channels.
    fn forward_image(&self, [sixteenth, eighth, quarter]: [&FeatureMap; 3], scratch: &mut Scratch) -> FeatureMap {
        let x = self.bottle_neck.forward_new(&[&sixteenth.data], sixteenth.h, sixteenth.w, scratch);
        let x = self.up[0].forward(&x, eighth.h, eighth.w);
        let x = self.dense_block[0].forward_new(&[&x.data, &eighth.data], eighth.h, eighth.w, scratch);
        let x = self.up[1].forward(&x, quarter.h, quarter.w);
        let hw = quarter.hw();
        let kept_skip = (self.hidden_dim - NEW_CHANNELS) * hw;
        let mut data = buffers::zeros(self.hidden_dim * hw);
        let (skip, new) = data.split_at_mut(kept_skip);
        buffers::copy(skip, &quarter.data[quarter.data.len() - kept_skip..]);
        self.dense_block[1].forward(&[&x.data, &quarter.data], quarter.h, quarter.w, scratch, new);
        FeatureMap { data, h: quarter.h, w: quarter.w }
    }

    pub fn set_isa(&mut self, isa: Isa) {
        self.bottle_neck.set_isa(isa);
        self.dense_block.iter_mut().for_each(|b| b.set_isa(isa));
        self.up.iter_mut().for_each(|u| u.conv_trans.set_isa(isa));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_last_is_the_transpose_for_any_task_count() {
        // Odd sizes: runs that end inside a tile, a one-pixel image, more threads than pixels.
        for (c, h, w) in [(3, 5, 7), (128, 3, 37), (2, 1, 1)] {
            let hw = h * w;
            let image = |n: usize| FeatureMap { data: (0..c * hw).map(|i| (n * c * hw + i) as f32).collect(), h, w };
            let images = [image(0), image(1)];
            let want: Vec<f32> = (0..2 * hw * c)
                .map(|i| {
                    let (n, p, ch) = (i / (hw * c), (i / c) % hw, i % c);
                    images[n].data[ch * hw + p]
                })
                .collect();
            for threads in [1, 3, 64] {
                let got = par::record(threads, || channels_last(&images)).0;
                assert_eq!((got.h, got.w, got.c), (h, w, c));
                assert_eq!(got.data, want, "{c}x{h}x{w} split for {threads} threads");
            }
        }
    }
}
