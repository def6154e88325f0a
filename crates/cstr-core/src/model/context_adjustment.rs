//! Context adjustment layer: refines the full-resolution disparity and occlusion with the image.
//!
//! Follows `module/context_adjustment_layer.py` (after WDSR) and the normalisation around it in
//! `module/regression_head.py`: disparity normalised by its mean and unbiased std (+1e-6) over
//! the whole map, occlusion as (o − 0.5)/0.5, each concatenated before the normalised input
//! image. Disparity head: `in_conv`, residual blocks `x + conv(relu(conv([disp, x])))`,
//! `out_conv`, residual to the normalised disparity, de-normalised. Occlusion head: four
//! weight-normed convs with ReLUs after the 2nd and 4th, a plain conv and a sigmoid.

use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::{Device, Tensor};

use super::blocks::{tensor, to_vec, Conv2d, ConvSpec};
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
        Self {
            num_blocks: 8,
            feature_dim: 16,
            expansion: 4,
        }
    }
}

/// `layers.{i}.module.{0,2}`: weight-normed 3×3 convs around a ReLU.
#[derive(Debug, Clone)]
struct ResBlock {
    module: [Conv2d; 2],
}

impl ResBlock {
    fn forward(&self, x: Tensor<4>, disp: Tensor<4>) -> Tensor<4> {
        let inner = self.module[0].forward_relu(Tensor::cat(vec![disp, x.clone()], 1));
        x + self.module[1].forward(inner)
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
    pub fn load(w: &mut WeightTaker, cfg: CalConfig, device: &Device) -> Result<Self> {
        let p = "regression_head.cal";
        let f = cfg.feature_dim;
        let wn = |w: &mut WeightTaker, name: String, spec| Conv2d::load_weight_norm(w, &format!("{p}.{name}"), spec, device);
        let in_conv = Conv2d::load(w, &format!("{p}.in_conv"), ConvSpec::new(4, f, 3), true, device)?;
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
        let out_conv = Conv2d::load(w, &format!("{p}.out_conv"), ConvSpec::new(f, 1, 3), true, device)?;
        let occ_head = [
            wn(w, "occ_head.0".into(), ConvSpec::new(4, f, 3))?,
            wn(w, "occ_head.1".into(), ConvSpec::new(f, f, 3))?,
            wn(w, "occ_head.3".into(), ConvSpec::new(f, f, 3))?,
            wn(w, "occ_head.4".into(), ConvSpec::new(f, f, 3))?,
            Conv2d::load(w, &format!("{p}.occ_head.6"), ConvSpec::new(f, 1, 3), true, device)?,
        ];
        Ok(Self {
            in_conv,
            layers,
            out_conv,
            occ_head,
        })
    }

    /// `disparity`, `occlusion`: full-resolution `[h, w]` planes; `image`: the normalised left
    /// image `[1, 3, h, w]`. Returns the refined (disparity, occlusion probability).
    pub fn forward(&self, disparity: &[f32], occlusion: &[f32], image: Tensor<4>) -> (Vec<f32>, Vec<f32>) {
        let [_, _, h, w] = image.dims();
        let device = image.device();
        let (mean, std) = mean_std(disparity);
        let std = std + STD_EPS;
        let plane = |v: Vec<f32>| tensor(v, [1, 1, h, w], &device);
        let disp_n = plane(disparity.iter().map(|&d| ((d as f64 - mean) / std) as f32).collect());
        let occ_n = plane(occlusion.iter().map(|&o| (o - 0.5) / 0.5).collect());

        let mut feat = self.in_conv.forward(Tensor::cat(vec![disp_n.clone(), image.clone()], 1));
        for layer in &self.layers {
            feat = layer.forward(feat, disp_n.clone());
        }
        let refined = to_vec(disp_n + self.out_conv.forward(feat));
        let disparity = refined.into_iter().map(|d| (d as f64 * std + mean) as f32).collect();

        let [c0, c1, c3, c4, c6] = &self.occ_head;
        let x = c1.forward(c0.forward(Tensor::cat(vec![occ_n, image], 1)));
        let x = c4.forward(c3.forward(relu(x)));
        let occlusion = to_vec(sigmoid(c6.forward(relu(x))));
        (disparity, occlusion)
    }
}
