//! The burn engine: CSTR as burn modules over `burn::tensor::Tensor`, on any burn `Device`.
//!
//! Follows `module/cstr.py` of the official code: backbone → tokenizer → relative position
//! encodings → dual-path transformer → regression head (OT, raw regression, convex upsampling)
//! → context adjustment, one file per official module (`load` folds and checks the weights).
//! Every step is a burn tensor operation on the model's device; only the position-encoding
//! tables and resize indices, which depend on the size alone, are made on the host.
//!
//! ```no_run
//! use burn::tensor::{Device, Tensor};
//! use cstr_core::burn_engine::Cstr;
//! let device = Device::flex();
//! let model = Cstr::load("cstr.safetensors", &device)?;
//! // Normalised images, [batch, 3, H, W] each (H, W ≥ 121).
//! let left = Tensor::<4>::zeros([1, 3, 256, 512], &device);
//! let right = Tensor::<4>::zeros([1, 3, 256, 512], &device);
//! let out = model.forward(left, right)?;
//! let [batch, h, w] = out.disparity.dims();
//! # let _ = (batch, h, w, out.occlusion);
//! # Ok::<(), cstr_core::Error>(())
//! ```

pub mod attention;
pub mod backbone;
pub mod context_adjustment;
pub mod keys;
pub mod load;
pub mod ops;
pub mod position_encoding;
pub mod regression_head;
pub mod tokenizer;
pub mod transformer;

use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use cstr_kernels::Isa;

use self::backbone::SppBackbone;
use self::context_adjustment::{CalConfig, ContextAdjustmentLayer};
use self::load::to_vec;
use self::ops::{CustomOps, attention_bytes_per_sequence, optimal_transport};
use self::position_encoding::Encodings;
use self::regression_head::{RegressionHead, SCALE, convex_upsample, regress};
use self::tokenizer::Tokenizer;
use self::transformer::Transformer;
use crate::error::{Error, Result};
use crate::model::{MIN_INPUT_SIZE, Trace};
use crate::weights::{StateDict, WeightTaker};

const CHANNEL_DIM: usize = 128;
const NUM_HEADS: usize = 4;
/// Bytes of attention logits, transport plans and context-adjustment bands held at once when
/// no memory limit is set.
pub const DEFAULT_CHUNK_BUDGET: usize = 1 << 30;
/// The smallest budget a memory limit sets (below it chunks get too small to be efficient).
const MIN_CHUNK_BUDGET: usize = 64 << 20;

/// The chunk budget for a memory limit: a quarter of it, between 64 MiB and 1 GiB (the rest
/// holds the weights, the feature maps and the full-resolution planes).
pub fn chunk_budget_for_limit(limit: Option<u64>) -> usize {
    match limit {
        None => DEFAULT_CHUNK_BUDGET,
        Some(bytes) => ((bytes / 4) as usize).clamp(MIN_CHUNK_BUDGET, DEFAULT_CHUNK_BUDGET),
    }
}

/// Fixed part of the peak: weights, the runtime's pools and code.
const BASE_BYTES: u64 = 256 << 20;
/// Bytes per input pixel outside the chunks: the backbone's and tokenizer's maps, the
/// full-resolution planes and the upsampling weights.
const BYTES_PER_PIXEL: u64 = 400;

/// Estimated peak memory of one burn forward pass on an `h × w` (padded) pair whose chunks hold
/// about `chunk_budget` bytes: the fixed part, the per-pixel maps, and a chunk counted twice
/// (the allocator keeps freed chunks for reuse).
pub fn estimate_peak_bytes(h: usize, w: usize, chunk_budget: usize) -> u64 {
    let pixels = (h * w) as u64;
    let cal_bytes = (h * w * context_adjustment::BYTES_PER_PIXEL) as u64;
    BASE_BYTES + BYTES_PER_PIXEL * pixels + 2 * cal_bytes.min(chunk_budget as u64)
}

/// What the model gives for a batch of pairs.
#[derive(Debug, Clone)]
pub struct CstrOutput {
    /// `[B, H, W]`, in pixels of the input.
    pub disparity: Tensor<3>,
    /// `[B, H, W]`, probability that the left pixel is occluded in the right image.
    pub occlusion: Tensor<3>,
    /// `[B, ⌈H/4⌉, ⌈W/4⌉]`, the raw (pre-upsampling) disparity, already ×4.
    pub disparity_low_res: Tensor<3>,
}

/// CSTR with the official submodules. Load it onto a device, then call [`Cstr::forward`].
#[derive(Module, Debug)]
pub struct Cstr {
    backbone: SppBackbone,
    tokenizer: Tokenizer,
    transformer: Transformer,
    regression_head: RegressionHead,
    cal: ContextAdjustmentLayer,
    /// Bytes of attention logits and transport plans held at once (rows go in chunks).
    chunk_budget: usize,
    /// Where the custom operations run: the host kernels on the CPU devices unless told.
    #[module(skip)]
    ops: CustomOps,
}

impl Cstr {
    /// Loads a `.safetensors` file with the official state-dict names (through burn-store),
    /// strictly: a missing, unknown or mis-shaped tensor is an error naming it.
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        Self::from_state_dict(&load::read_safetensors(path.as_ref())?, device)
    }

    /// Builds the model from an official state dict, as strictly as [`Cstr::load`].
    pub fn from_state_dict(dict: &StateDict, device: &Device) -> Result<Self> {
        Ok(Self::load_recording_keys(dict, device)?.0)
    }

    /// [`Cstr::from_state_dict`], also giving the burn paths the modules asked for.
    pub(crate) fn load_recording_keys(dict: &StateDict, device: &Device) -> Result<(Self, Vec<String>)> {
        // With no layer in the names (not a CSTR file at all), build one layer's worth anyway, so
        // that the taker lists every missing tensor instead of only the first.
        let layers = dict.num_attention_layers()?.max(1);
        let mut w = WeightTaker::with_key_map(dict, keys::official_key);
        let model = Self {
            backbone: SppBackbone::load(&mut w, device)?,
            tokenizer: Tokenizer::load(&mut w, CHANNEL_DIM, device)?,
            transformer: Transformer::load(&mut w, layers, CHANNEL_DIM, NUM_HEADS, device)?,
            regression_head: RegressionHead::load(&mut w, CHANNEL_DIM, device)?,
            cal: ContextAdjustmentLayer::load(&mut w, CalConfig::default(), device)?,
            chunk_budget: DEFAULT_CHUNK_BUDGET,
            ops: CustomOps::for_device(device, Isa::detected()),
        };
        let requested = w.requested().to_vec();
        w.finish()?;
        Ok((model, requested))
    }

    pub fn num_layers(&self) -> usize {
        self.transformer.num_layers()
    }

    /// Caps the bytes of attention logits and transport plans held at once; rows and attention
    /// sequences go in chunks that fit (at least one at a time).
    pub fn with_chunk_budget(mut self, bytes: usize) -> Self {
        self.chunk_budget = bytes.max(1);
        self
    }

    pub fn chunk_budget(&self) -> usize {
        self.chunk_budget
    }

    /// Runs the custom operations ([`ops`]) as `ops` says: [`CustomOps::BurnOps`] keeps every
    /// step in burn operations on any device; [`CustomOps::Host`] runs the fused host kernels at
    /// that level on a CPU device's tensors (the default there, at the detected level).
    /// `Host` on a device whose tensors are not in host memory is ignored: burn ops run there.
    pub fn with_custom_ops(mut self, ops: CustomOps) -> Self {
        self.set_custom_ops(ops);
        self
    }

    /// [`Cstr::with_custom_ops`] in place.
    pub fn set_custom_ops(&mut self, ops: CustomOps) {
        let on_host = self.devices().iter().all(ops::keeps_tensors_on_host);
        self.ops = if on_host { ops } else { CustomOps::BurnOps };
    }

    pub fn custom_ops(&self) -> CustomOps {
        self.ops
    }

    /// Normalised image pairs `[B, 3, H, W]` (H, W ≥ 121) → disparity and occlusion. Each pair is
    /// computed as if alone (the official code is only right for a batch of one).
    pub fn forward(&self, left: Tensor<4>, right: Tensor<4>) -> Result<CstrOutput> {
        let [b, c, h, w] = left.dims();
        if right.dims() != [b, c, h, w] {
            return Err(Error::InvalidInput(format!(
                "left images are {:?} but right images are {:?}; they must have one shape",
                left.dims(),
                right.dims()
            )));
        }
        if c != 3 || h < MIN_INPUT_SIZE || w < MIN_INPUT_SIZE {
            return Err(Error::InvalidInput(format!(
                "images must be [batch, 3, H, W] with H, W ≥ {MIN_INPUT_SIZE}; got {:?}",
                left.dims()
            )));
        }
        let outputs: Vec<PairOutput> = (0..b)
            .map(|i| self.forward_pair(left.clone().narrow(0, i, 1), right.clone().narrow(0, i, 1), None))
            .collect();
        let stack = |f: fn(&PairOutput) -> Tensor<3>| Tensor::cat(outputs.iter().map(f).collect(), 0);
        Ok(CstrOutput {
            disparity: stack(|o| o.disparity.clone()),
            occlusion: stack(|o| o.occlusion.clone()),
            disparity_low_res: stack(|o| o.disparity_low_res.clone()),
        })
    }

    /// Rows of the last layer's logits per chunk: the `[E, w, 2w]` attention products and the
    /// bordered `[w+1, w+1]` scores with their Sinkhorn temporaries (about six of them).
    fn rows_per_chunk(&self, h4: usize, w4: usize) -> usize {
        let per_row = attention_bytes_per_sequence(w4, NUM_HEADS) + 6 * (w4 + 1) * (w4 + 1) * 4;
        (self.chunk_budget / per_row).clamp(1, h4)
    }

    /// One pair, `[1, 3, H, W]` each; records the stages into `trace` if given.
    pub(crate) fn forward_pair(&self, left: Tensor<4>, right: Tensor<4>, mut trace: Option<&mut Trace>) -> PairOutput {
        let [_, _, h, w] = left.dims();
        let device = left.device();
        let features = self.backbone.forward(Tensor::cat(vec![left.clone(), right], 0));
        let tokens = self.tokenizer.forward(&features);
        let [_, channels, h4, w4] = tokens.main.dims();
        let (enc, tables) = Encodings::new(h4, w4, channels, &device);
        if let Some(t) = trace.as_deref_mut() {
            t.backbone = [&features.quarter, &features.eighth, &features.sixteenth].map(|f| to_vec(f.clone())).to_vec();
            t.tokens = to_vec(tokens.main.clone());
            t.tokens_ctx = to_vec(tokens.context.clone());
            [t.pos_x, t.pos_y, t.pos_x_ctx] = tables;
        }
        drop(features);
        let mask = self.regression_head.upsample_mask(tokens.main.clone().narrow(0, 0, 1));
        let last = self.transformer.forward(tokens.main, tokens.context, &enc, self.chunk_budget, self.ops);
        let positions = self.transformer.last_positions(&enc, w4, self.ops);

        // Rows are independent from the last layer's logits on: a chunk of rows goes through
        // OT and regression before the next chunk's logits exist.
        let chunk = self.rows_per_chunk(h4, w4);
        let (mut disparities, mut occlusions) = (Vec::new(), Vec::new());
        for start in (0..h4).step_by(chunk) {
            let n = chunk.min(h4 - start);
            let logits = self.transformer.last_logits(&last, &positions, start, n, self.ops);
            let plans = optimal_transport(self.ops, logits.clone(), self.regression_head.phi);
            if let Some(t) = trace.as_deref_mut() {
                t.attn_raw.extend(to_vec(logits));
                t.attn_ot.extend(to_vec(plans.clone()));
            }
            let (d, o) = regress(plans);
            disparities.push(d);
            occlusions.push(o);
        }
        let disparity_low = Tensor::cat(disparities, 0) * SCALE as f64;
        let occlusion_low = Tensor::cat(occlusions, 0);
        if let Some(t) = trace {
            t.upsample_mask = to_vec(mask.clone());
        }
        let up = convex_upsample(mask, disparity_low.clone().reshape([1, 1, h4, w4]));
        let plane = |t: Tensor<2>| resize_nearest(t, h, w).reshape([1, 1, h, w]);
        let band_rows = ContextAdjustmentLayer::band_rows(w, self.chunk_budget);
        let (disparity, occlusion) = self.cal.forward(plane(up), plane(occlusion_low), left, band_rows);
        PairOutput {
            disparity: disparity.reshape([1, h, w]),
            occlusion: occlusion.reshape([1, h, w]),
            disparity_low_res: disparity_low.reshape([1, h4, w4]),
        }
    }
}

/// One pair's outputs, `[1, ·, ·]` each.
pub(crate) struct PairOutput {
    pub disparity: Tensor<3>,
    pub occlusion: Tensor<3>,
    pub disparity_low_res: Tensor<3>,
}

/// PyTorch's `nearest` source index for each of `output` samples from `input` ones:
/// `min(⌊dst · (in/out)⌋, in−1)`, with the scale computed in f32 as PyTorch does.
pub fn nearest_indices(input: usize, output: usize) -> Vec<usize> {
    let scale = input as f32 / output as f32;
    (0..output).map(|o| ((o as f32 * scale).floor() as usize).min(input - 1)).collect()
}

/// Nearest resize (PyTorch's rule) of a `[h, w]` plane, as two index selections.
fn resize_nearest(plane: Tensor<2>, out_h: usize, out_w: usize) -> Tensor<2> {
    let [h, w] = plane.dims();
    let device = plane.device();
    let indices = |input, output| {
        let idx: Vec<i64> = nearest_indices(input, output).into_iter().map(|i| i as i64).collect();
        Tensor::<1, Int>::from_data(TensorData::new(idx, [output]), &device)
    };
    plane.select(0, indices(h, out_h)).select(1, indices(w, out_w))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_indices_floor_the_scaled_position() {
        assert_eq!(nearest_indices(3, 6), vec![0, 0, 1, 1, 2, 2]);
        assert_eq!(nearest_indices(36, 34), (0..34).map(|o| (o * 36) / 34).collect::<Vec<_>>());
        assert_eq!(nearest_indices(5, 5), vec![0, 1, 2, 3, 4]);
    }
}
