//! Context adjustment layer: refines the full-resolution disparity and occlusion with the image.
//!
//! Follows `module/context_adjustment_layer.py` (after WDSR) and the normalisation around it in
//! `module/regression_head.py`: disparity normalised by its mean and unbiased std (+1e-6) over
//! the whole map, occlusion as (o − 0.5)/0.5, each concatenated before the normalised input
//! image. Disparity head: `in_conv`, residual blocks `x + conv(relu(conv([disp, x])))`,
//! `out_conv`, residual to the normalised disparity, de-normalised. Occlusion head: four
//! weight-normed convs with ReLUs after the 2nd and 4th, a plain conv and a sigmoid.
//!
//! Everything runs on host planes (NCHW, one image). Each residual block is fused, so the
//! `[64, h, w]` inner activation — 1.5 GB at 2000×3000 — never exists: the portable path tiles
//! it by rows (with a one-row halo) in a per-thread buffer; the Winograd path (`avx2`, `avx512`
//! and `neon`, see `cstr_kernels::conv::winograd`) walks bands of rows keeping only four
//! activation rows of a column strip.

use cstr_kernels::conv::residual::residual_block;
use cstr_kernels::{Isa, buffers};

use super::blocks::{Conv2d, ConvSpec, map_in_place, relu_in_place, zip_map_in_place};
use crate::error::Result;
use crate::weights::WeightTaker;

const STD_EPS: f64 = 1e-6;

/// Architecture of the layer (official defaults: 8 blocks, 16 features, expansion 4).
#[derive(Debug, Clone, Copy)]
pub struct CalConfig {
    pub num_blocks: usize,
    pub feature_dim: usize,
    pub expansion: usize,
}

impl Default for CalConfig {
    fn default() -> Self {
        Self { num_blocks: 8, feature_dim: 16, expansion: 4 }
    }
}

/// `layers.{i}.module.{0,2}`: weight-normed 3×3 convs around a ReLU.
#[derive(Debug, Clone)]
struct ResBlock {
    module: [Conv2d; 2],
}

impl ResBlock {
    /// `x + conv(relu(conv([disp, x])))` for `x` `[f, h, w]`, `disp` `[h, w]` (fused: the inner
    /// activation is never held whole).
    fn forward(&self, x: &[f32], disp: &[f32], h: usize, w: usize) -> Vec<f32> {
        let [inner, outer] = &self.module;
        residual_block(inner.kernel(), outer.kernel(), x, disp, h, w)
    }
}

#[derive(Debug, Clone)]
pub struct ContextAdjustmentLayer {
    in_conv: Conv2d,
    layers: Vec<ResBlock>,
    out_conv: Conv2d,
    /// `occ_head.{0,1,3,4}` weight-normed, `occ_head.6` plain.
    occ_head: [Conv2d; 5],
}

/// Mean and unbiased standard deviation, in f64.
fn mean_std(values: &[f32]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = values.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, var.sqrt())
}

impl ContextAdjustmentLayer {
    pub fn load(w: &mut WeightTaker, cfg: CalConfig) -> Result<Self> {
        let p = "regression_head.cal";
        let f = cfg.feature_dim;
        let wn = |w: &mut WeightTaker, name: String, spec| Conv2d::load_weight_norm(w, &format!("{p}.{name}"), spec);
        let in_conv = Conv2d::load(w, &format!("{p}.in_conv"), ConvSpec::new(4, f, 3), true)?;
        let layers = (0..cfg.num_blocks)
            .map(|i| {
                Ok(ResBlock {
                    module: [
                        wn(w, format!("layers.{i}.module.0"), ConvSpec::new(f + 1, f * cfg.expansion, 3))?,
                        wn(w, format!("layers.{i}.module.2"), ConvSpec::new(f * cfg.expansion, f, 3))?,
                    ],
                })
            })
            .collect::<Result<_>>()?;
        let out_conv = Conv2d::load(w, &format!("{p}.out_conv"), ConvSpec::new(f, 1, 3), true)?;
        let occ_head = [
            wn(w, "occ_head.0".into(), ConvSpec::new(4, f, 3))?,
            wn(w, "occ_head.1".into(), ConvSpec::new(f, f, 3))?,
            wn(w, "occ_head.3".into(), ConvSpec::new(f, f, 3))?,
            wn(w, "occ_head.4".into(), ConvSpec::new(f, f, 3))?,
            Conv2d::load(w, &format!("{p}.occ_head.6"), ConvSpec::new(f, 1, 3), true)?,
        ];
        Ok(Self { in_conv, layers, out_conv, occ_head })
    }

    pub fn set_isa(&mut self, isa: Isa) {
        let convs = self.layers.iter_mut().flat_map(|l| &mut l.module);
        [&mut self.in_conv, &mut self.out_conv]
            .into_iter()
            .chain(&mut self.occ_head)
            .chain(convs)
            .for_each(|c| c.set_isa(isa));
    }

    /// `disparity`, `occlusion`: full-resolution `[h, w]` planes; `image`: the normalised left
    /// image `[3, h, w]`. Returns the refined (disparity, occlusion probability).
    pub fn forward(
        &self,
        disparity: &[f32],
        occlusion: &[f32],
        image: &[f32],
        h: usize,
        w: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let hw = h * w;
        let (mean, std) = mean_std(disparity);
        let std = std + STD_EPS;
        // One `[4, h, w]` input, written in place: the normalised disparity before the image for
        // the disparity head, then its first plane overwritten with the normalised occlusion
        // for the occlusion head (no separate planes, no concatenations).
        let mut input = Vec::with_capacity(4 * hw);
        buffers::extend_map(&mut input, disparity, |d| ((d as f64 - mean) / std) as f32);
        buffers::extend(&mut input, image);

        let disp_n = &input[..hw];
        let mut feat = self.in_conv.forward_host(&input, h, w);
        for layer in &self.layers {
            feat = layer.forward(&feat, disp_n, h, w);
        }
        let mut disparity = self.out_conv.forward_host(&feat, h, w);
        drop(feat);
        zip_map_in_place("cal.denormalise", &mut disparity, disp_n, |r, d| ((d + r) as f64 * std + mean) as f32);

        zip_map_in_place("cal.normalise_occlusion", &mut input[..hw], occlusion, |_, o| (o - 0.5) / 0.5);
        let [c0, c1, c3, c4, c6] = &self.occ_head;
        let mut x = c1.forward_host(&c0.forward_host(&input, h, w), h, w);
        drop(input);
        relu_in_place(&mut x);
        let mut x = c4.forward_host(&c3.forward_host(&x, h, w), h, w);
        relu_in_place(&mut x);
        let mut occlusion = c6.forward_host(&x, h, w);
        drop(x);
        map_in_place("cal.sigmoid", &mut occlusion, |v| 1.0 / (1.0 + (-v).exp()));
        (disparity, occlusion)
    }
}
