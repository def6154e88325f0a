//! Context adjustment layer: refines the full-resolution disparity and occlusion with the image.
//!
//! Follows `module/context_adjustment_layer.py` (after WDSR) and the normalisation around it in
//! `module/regression_head.py`: disparity normalised by its mean and unbiased std (+1e-6) over
//! the whole map, occlusion as (o − 0.5)/0.5, each concatenated before the normalised input
//! image. Disparity head: `in_conv`, residual blocks `x + conv(relu(conv([disp, x])))`,
//! `out_conv`, residual to the normalised disparity, de-normalised. Occlusion head: four
//! weight-normed convs with ReLUs after the 2nd and 4th, a plain conv and a sigmoid. Weight norm
//! is folded into the convolutions at load time.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::{Device, Tensor};

use super::load::{ConvSpec, conv, conv_weight_norm};
use crate::error::Result;
pub use crate::model::context_adjustment::CalConfig;
use crate::weights::WeightTaker;

const STD_EPS: f64 = 1e-6;
/// Rows a band needs above and below it to be exact: the receptive-field radius of the deeper
/// head (`in_conv`, 8 blocks of two convs, `out_conv`: eighteen 3×3 convs).
pub const BAND_HALO: usize = 18;
/// Bytes per full-resolution pixel the layer holds at its peak: the 64-channel block
/// activations and the convolutions' patch matrices (fitted to flex's peak, rounded up).
pub const BYTES_PER_PIXEL: usize = 3072;

/// Official `layers.{i}.module.{0,2}`: weight-normed 3×3 convs around a ReLU.
#[derive(Module, Debug)]
struct ResBlock {
    module: Vec<Conv2d>,
}

impl ResBlock {
    fn forward(&self, x: Tensor<4>, disp: Tensor<4>) -> Tensor<4> {
        let inner = relu(self.module[0].forward(Tensor::cat(vec![disp, x.clone()], 1)));
        x + self.module[1].forward(inner)
    }
}

#[derive(Module, Debug)]
pub struct ContextAdjustmentLayer {
    in_conv: Conv2d,
    layers: Vec<ResBlock>,
    out_conv: Conv2d,
    /// Official `occ_head.{0,1,3,4}` weight-normed, `occ_head.6` plain.
    occ_head: Vec<Conv2d>,
}

impl ContextAdjustmentLayer {
    pub fn load(w: &mut WeightTaker, cfg: CalConfig, device: &Device) -> Result<Self> {
        let p = "cal";
        let f = cfg.feature_dim;
        let wn = |w: &mut WeightTaker, name: &str, spec| conv_weight_norm(w, &format!("{p}.{name}"), spec, device);
        let in_conv = conv(w, &format!("{p}.in_conv"), ConvSpec::new(4, f, 3), true, device)?;
        let layers = (0..cfg.num_blocks)
            .map(|i| {
                let first = wn(w, &format!("layers.{i}.module.0"), ConvSpec::new(f + 1, f * cfg.expansion, 3))?;
                let second = wn(w, &format!("layers.{i}.module.1"), ConvSpec::new(f * cfg.expansion, f, 3))?;
                Ok(ResBlock { module: vec![first, second] })
            })
            .collect::<Result<_>>()?;
        let out_conv = conv(w, &format!("{p}.out_conv"), ConvSpec::new(f, 1, 3), true, device)?;
        let occ_head = vec![
            wn(w, "occ_head.0", ConvSpec::new(4, f, 3))?,
            wn(w, "occ_head.1", ConvSpec::new(f, f, 3))?,
            wn(w, "occ_head.2", ConvSpec::new(f, f, 3))?,
            wn(w, "occ_head.3", ConvSpec::new(f, f, 3))?,
            conv(w, &format!("{p}.occ_head.4"), ConvSpec::new(f, 1, 3), true, device)?,
        ];
        Ok(Self { in_conv, layers, out_conv, occ_head })
    }

    /// Rows per band so that a band with its halo holds about `budget` bytes, for rows `w` wide.
    pub fn band_rows(w: usize, budget: usize) -> usize {
        (budget / (w * BYTES_PER_PIXEL).max(1)).saturating_sub(2 * BAND_HALO).max(BAND_HALO)
    }

    /// `disparity`, `occlusion`: full-resolution `[1, 1, h, w]`; `image`: the normalised left
    /// image `[1, 3, h, w]`. Returns the refined (disparity, occlusion probability), `[1, 1, h, w]`.
    /// The heads run on bands of `band_rows` rows (each with [`BAND_HALO`] rows of context above
    /// and below, then cropped), which gives the same values as one pass over the whole image.
    pub fn forward(
        &self,
        disparity: Tensor<4>,
        occlusion: Tensor<4>,
        image: Tensor<4>,
        band_rows: usize,
    ) -> (Tensor<4>, Tensor<4>) {
        let [_, _, h, w] = disparity.dims();
        // Unbiased variance, as torch.std, over the whole map (not per band).
        let (var, mean) = disparity.clone().reshape([h * w]).var_mean(0);
        let (mean, std) = (mean.reshape([1, 1, 1, 1]), (var.sqrt() + STD_EPS).reshape([1, 1, 1, 1]));
        let disp_n = (disparity - mean.clone()) / std.clone();
        let occ_n = (occlusion - 0.5) / 0.5;
        if band_rows >= h {
            let (refined, occlusion) = self.heads(disp_n, occ_n, image);
            return (refined * std + mean, occlusion);
        }
        let (mut refined, mut occlusion) = (Vec::new(), Vec::new());
        for start in (0..h).step_by(band_rows) {
            let rows = band_rows.min(h - start);
            let (lo, hi) = (start.saturating_sub(BAND_HALO), (start + rows + BAND_HALO).min(h));
            let band = |t: &Tensor<4>| t.clone().narrow(2, lo, hi - lo);
            let (d, o) = self.heads(band(&disp_n), band(&occ_n), band(&image));
            refined.push(d.narrow(2, start - lo, rows));
            occlusion.push(o.narrow(2, start - lo, rows));
        }
        (Tensor::cat(refined, 2) * std + mean, Tensor::cat(occlusion, 2))
    }

    /// Both heads on normalised inputs: (normalised refined disparity, occlusion probability).
    fn heads(&self, disp_n: Tensor<4>, occ_n: Tensor<4>, image: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let mut feat = self.in_conv.forward(Tensor::cat(vec![disp_n.clone(), image.clone()], 1));
        for layer in &self.layers {
            feat = layer.forward(feat, disp_n.clone());
        }
        let refined = disp_n + self.out_conv.forward(feat);

        let [c0, c1, c3, c4, c6] = [0, 1, 2, 3, 4].map(|i| &self.occ_head[i]);
        let x = c1.forward(c0.forward(Tensor::cat(vec![occ_n, image], 1)));
        let x = c4.forward(c3.forward(relu(x)));
        (refined, sigmoid(c6.forward(relu(x))))
    }
}
