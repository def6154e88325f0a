//! Regression head: optimal transport, raw disparity and occlusion, convex ×4 upsampling.
//!
//! Follows `module/regression_head.py` of the official CSTR code, on burn tensors. Image rows
//! are independent from the last layer's logits on, so they go through here in chunks of rows:
//! - OT: the summed-over-heads logits bordered by a dustbin row and column of `phi`, log
//!   marginals `log([1,…,1, w]/(2w))`, 10 Sinkhorn rounds in log space (v first, then u), then
//!   `exp(S + u + v + log 2w)`.
//! - raw disparity: the dustbins dropped, argmax over right positions (first on ties), a 3-wide
//!   window around it (zero outside), renormalised unless its mass is below 0.1;
//!   disparity = Σ p·max(i−j, 0), occlusion = 1 − mass (0 where it was not renormalised).
//! - upsampling (RAFT-style): `masknet` on the tokenizer's left features gives, per low-res
//!   pixel and each of its 4×4 sub-pixels, softmax weights over the 3×3 neighbourhood
//!   (`unfold4d`) of the ×4 disparity.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::{relu, softmax};
use burn::tensor::module::unfold4d;
use burn::tensor::ops::UnfoldOptions;
use burn::tensor::{Device, Int, Tensor};

use super::load::{ConvSpec, conv};
use crate::error::Result;
use crate::weights::WeightTaker;

pub const SINKHORN_ITERATIONS: usize = 10;
/// Disparity scale between the 1/4 feature resolution and the input.
pub const SCALE: usize = 4;
/// Mass of the 3-px window under which a pixel is taken as occluded (no renormalisation).
const MIN_WINDOW_MASS: f32 = 0.1;

/// `log Σ exp(x)` along `dim`, kept as a size-1 axis. The maximum is subtracted first; it is
/// clamped to the lowest finite f32 so that an all-`−inf` slice gives `−inf`, not NaN.
pub fn logsumexp<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    let max = x.clone().max_dim(dim).clamp_min(f32::MIN);
    (x - max.clone()).exp().sum_dim(dim).log() + max
}

/// Log-domain Sinkhorn with dustbins for `n` rows. `logits`: `[n, w, w]` (left × right).
/// Returns the transport plans `[n, w+1, w+1]` as probabilities scaled by `2w`.
pub fn optimal_transport(logits: Tensor<3>, phi: f32) -> Tensor<3> {
    let [n, w, _] = logits.dims();
    let device = logits.device();
    let bin_column = Tensor::<3>::full([n, w, 1], phi, &device);
    let bin_row = Tensor::<3>::full([n, 1, w + 1], phi, &device);
    let scores = Tensor::cat(vec![Tensor::cat(vec![logits, bin_column], 2), bin_row], 1);
    // log μ = log ν = log([1, …, 1, w] / 2w)
    let log_marginal = || {
        let inner = Tensor::<1>::full([w], (1.0 / (2.0 * w as f64)).ln() as f32, &device);
        let bin = Tensor::<1>::full([1], 0.5f64.ln() as f32, &device);
        Tensor::cat(vec![inner, bin], 0)
    };
    let log_mu: Tensor<3> = log_marginal().reshape([1, w + 1, 1]);
    let log_nu: Tensor<3> = log_marginal().reshape([1, 1, w + 1]);
    let mut u = Tensor::<3>::zeros([n, w + 1, 1], &device);
    let mut v = Tensor::<3>::zeros([n, 1, w + 1], &device);
    for _ in 0..SINKHORN_ITERATIONS {
        v = log_nu.clone() - logsumexp(scores.clone() + u.clone(), 1);
        u = log_mu.clone() - logsumexp(scores.clone() + v.clone(), 2);
    }
    (scores + u + v + (2.0 * w as f64).ln()).exp()
}

/// Raw disparity (in 1/4-resolution pixels) and occlusion, `[n, w]` each, from transport plans
/// `[n, w+1, w+1]` (the dustbins are ignored).
pub fn regress(plans: Tensor<3>) -> (Tensor<2>, Tensor<2>) {
    let [n, p, _] = plans.dims();
    let w = p - 1;
    let device = plans.device();
    let matches = plans.narrow(1, 0, w).narrow(2, 0, w);
    let best = matches.clone().argmax(2);
    // Left position i of each entry, as a float `[1, w, 1]`.
    let left = Tensor::<1, Int>::arange(0..w as i64, &device).float().reshape([1, w, 1]);
    let mut mass = Tensor::<3>::zeros([n, w, 1], &device);
    let mut moment = Tensor::<3>::zeros([n, w, 1], &device);
    for offset in [-1i64, 0, 1] {
        let right = best.clone() + offset;
        let inside = right.clone().greater_equal_elem(0).bool_and(right.clone().lower_elem(w as i64));
        let weight = matches.clone().gather(2, right.clone().clamp(0, w as i64 - 1)).mask_fill(inside.bool_not(), 0.0);
        let distance = (left.clone() - right.float()).clamp_min(0.0);
        moment = moment + weight.clone() * distance;
        mass = mass + weight;
    }
    let norm = mass.clone().mask_fill(mass.lower_elem(MIN_WINDOW_MASS), 1.0);
    let disparity = (moment / norm.clone()).reshape([n, w]);
    let occlusion = (norm.neg() + 1.0).reshape([n, w]);
    (disparity, occlusion)
}

/// Convex ×4 upsampling: `mask` `[1, 9·16, h, w]` logits, `disparity` `[1, 1, h, w]` → `[4h, 4w]`.
/// Mask channel `k·16 + a·4 + b` weighs neighbour k (row-major 3×3) for sub-pixel (a, b).
pub fn convex_upsample(mask: Tensor<4>, disparity: Tensor<4>) -> Tensor<2> {
    let [_, _, h, w] = disparity.dims();
    let subpixels = SCALE * SCALE;
    let weights = softmax(mask.reshape([9, subpixels, h, w]), 0);
    let neighbours = unfold4d(disparity, [3, 3], UnfoldOptions::new([1, 1], [1, 1], [1, 1])).reshape([9, 1, h, w]);
    let up = (weights * neighbours).sum_dim(0).reshape([SCALE, SCALE, h, w]);
    // [a, b, y, x] → [y, a, x, b] → [4h, 4w]
    up.permute([2, 0, 3, 1]).reshape([SCALE * h, SCALE * w])
}

#[derive(Module, Debug)]
pub struct RegressionHead {
    /// Dustbin score.
    pub phi: f32,
    /// Official `masknet.0` (3×3, 128→256) and `masknet.2` (1×1, 256→144), ReLU between.
    masknet: Vec<Conv2d>,
}

impl RegressionHead {
    pub fn load(w: &mut WeightTaker, dim: usize, device: &Device) -> Result<Self> {
        let phi = w.take("regression_head.phi", &[])?[0];
        let masknet = vec![
            conv(w, "regression_head.masknet.0", ConvSpec::new(dim, 2 * dim, 3), true, device)?,
            conv(w, "regression_head.masknet.1", ConvSpec::new(2 * dim, 9 * SCALE * SCALE, 1), true, device)?,
        ];
        Ok(Self { phi, masknet })
    }

    /// Upsampling mask logits `[1, 144, h, w]` from the tokenizer's left features `[1, C, h, w]`.
    pub fn upsample_mask(&self, left_tokens: Tensor<4>) -> Tensor<4> {
        self.masknet[1].forward(relu(self.masknet[0].forward(left_tokens)))
    }
}

#[cfg(test)]
mod tests {
    use super::super::load::{tensor, to_vec};
    use super::*;

    #[test]
    fn logsumexp_is_exact_on_small_and_infinite_inputs() {
        let device = Device::flex();
        let x = tensor(vec![0.0, 1.0, f32::NEG_INFINITY, f32::NEG_INFINITY], [2, 2], &device);
        let got = to_vec(logsumexp(x, 1));
        assert!((got[0] - (1f64.exp() + 1.0).ln() as f32).abs() < 1e-6, "{}", got[0]);
        assert_eq!(got[1], f32::NEG_INFINITY);
    }

    #[test]
    fn sinkhorn_rows_match_the_left_marginal() {
        // After a final u-update every row of the plan sums to 2w·μ_i: 1 inside, w for the bin.
        let w = 6;
        let logits: Vec<f32> = (0..w * w).map(|k| ((k * 37 % 11) as f32 - 5.0) * 0.3).collect();
        let plan = to_vec(optimal_transport(tensor(logits, [1, w, w], &Device::flex()), 0.37));
        for i in 0..=w {
            let sum: f32 = plan[i * (w + 1)..(i + 1) * (w + 1)].iter().sum();
            let want = if i < w { 1.0 } else { w as f32 };
            assert!((sum - want).abs() < 1e-4, "row {i} sums to {sum}");
        }
    }

    #[test]
    fn regression_uses_a_three_pixel_window() {
        // Row 2 of a 4-wide plan peaks at j=1: window j=0..2, weights .2 .5 .1 (mass .8).
        let w = 4;
        let mut plan = vec![0f32; (w + 1) * (w + 1)];
        plan[2 * (w + 1)..2 * (w + 1) + w].copy_from_slice(&[0.2, 0.5, 0.1, 0.05]);
        let (d, o) = regress(tensor(plan, [1, w + 1, w + 1], &Device::flex()));
        let (d, o) = (to_vec(d), to_vec(o));
        let want = (0.2 * 2.0 + 0.5 * 1.0 + 0.1 * 0.0) / 0.8;
        assert!((d[2] - want).abs() < 1e-6, "{} vs {want}", d[2]);
        assert!((o[2] - (1.0 - 0.8)).abs() < 1e-6);
        // Rows with no mass: norm forced to 1, occlusion 0, disparity 0.
        assert_eq!((d[0], o[0]), (0.0, 0.0));
    }

    #[test]
    fn convex_upsampling_of_a_constant_is_constant_inside() {
        let (h, w) = (3, 4);
        let device = Device::flex();
        let disparity = tensor(vec![2.5f32; h * w], [1, 1, h, w], &device);
        let mask = tensor((0..144 * h * w).map(|k| (k % 7) as f32 * 0.1).collect(), [1, 144, h, w], &device);
        let up = to_vec(convex_upsample(mask, disparity));
        // The centre low-res pixel (1, 1) has all 9 neighbours inside: every sub-pixel is 2.5.
        for a in 0..4 {
            for b in 0..4 {
                let v = up[(4 + a) * 16 + 4 + b];
                assert!((v - 2.5).abs() < 1e-5, "{v}");
            }
        }
    }
}
