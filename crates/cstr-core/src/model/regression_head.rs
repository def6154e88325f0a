//! Regression head: optimal transport, raw disparity and occlusion, convex ×4 upsampling.
//!
//! Follows `module/regression_head.py` of the official CSTR code. Each image row is
//! independent from here on, so rows are processed in parallel on the host:
//! - OT: the summed-over-heads logits bordered by a dustbin row and column of `phi`, log
//!   marginals `log([1,…,1, w]/(2w))`, 10 Sinkhorn rounds (v first, then u), then
//!   `exp(S + u + v + log 2w)`.
//! - raw disparity: argmax over right positions (first on ties), a 3-wide window around it
//!   (zero outside), renormalised unless its mass is below 0.1; disparity = Σ p·max(i−j, 0),
//!   occlusion = 1 − mass.
//! - upsampling (RAFT-style): `masknet` on the tokenizer's left features gives, per low-res
//!   pixel and each of its 4×4 sub-pixels, softmax weights over the 3×3 neighbourhood of the
//!   ×4 disparity; the 4h×4w result is resized (nearest) to the input size.

use cstr_kernels::par;
use rayon::prelude::*;

use cstr_kernels::{Isa, sinkhorn};

use super::blocks::{Conv2d, ConvSpec, FeatureMap};
use crate::error::Result;
use crate::weights::WeightTaker;

pub const SINKHORN_ITERATIONS: usize = 10;
/// Disparity scale between the 1/4 feature resolution and the input.
pub const SCALE: usize = 4;
/// Mass of the 3-px window under which a pixel is taken as occluded (no renormalisation).
const MIN_WINDOW_MASS: f32 = 0.1;

/// Log-domain Sinkhorn with dustbins for one row. `logits`: `[w, w]` (left × right).
/// Returns the transport plan `[w+1, w+1]` as probabilities scaled by `2w`.
pub fn optimal_transport(isa: Isa, logits: &[f32], w: usize, phi: f32) -> Vec<f32> {
    sinkhorn::optimal_transport(isa, logits, w, phi, SINKHORN_ITERATIONS)
}

/// Raw disparity and occlusion of one row from its transport plan `[w+1, w+1]` (dustbins are
/// ignored). Disparities are in 1/4-resolution pixels.
pub fn regress_row(plan: &[f32], w: usize) -> (Vec<f32>, Vec<f32>) {
    let n = w + 1;
    let mut disparity = Vec::with_capacity(w);
    let mut occlusion = Vec::with_capacity(w);
    for i in 0..w {
        let row = &plan[i * n..i * n + w];
        let best = row.iter().enumerate().fold(0, |best, (j, &p)| if p > row[best] { j } else { best });
        let window: Vec<(usize, f32)> = (best.saturating_sub(1)..=(best + 1).min(w - 1)).map(|j| (j, row[j])).collect();
        let mass: f32 = window.iter().map(|&(_, p)| p).sum();
        let norm = if mass < MIN_WINDOW_MASS { 1.0 } else { mass };
        let d: f64 = window.iter().map(|&(j, p)| (p / norm) as f64 * i.saturating_sub(j) as f64).sum();
        disparity.push(d as f32);
        occlusion.push(1.0 - norm);
    }
    (disparity, occlusion)
}

/// Outputs of the head at 1/4 resolution for one pair.
#[derive(Debug, Clone)]
pub struct LowRes {
    pub h: usize,
    pub w: usize,
    /// `[h, w]`, already multiplied by [`SCALE`] (input pixels).
    pub disparity: Vec<f32>,
    /// `[h, w]`
    pub occlusion: Vec<f32>,
    /// `[h, w, w]` logits and `[h, w+1, w+1]` transport plans, kept only when asked for.
    pub logits: Option<Vec<f32>>,
    pub plans: Option<Vec<f32>>,
}

/// What one row gives: raw disparity (input pixels) and occlusion, and optionally the row's
/// logits and transport plan for inspection.
#[derive(Debug, Clone)]
pub struct RowResult {
    pub disparity: Vec<f32>,
    pub occlusion: Vec<f32>,
    pub logits: Option<Vec<f32>>,
    pub plan: Option<Vec<f32>>,
}

/// OT and raw regression of one row of logits `[w, w]`.
pub fn regress_logits_row(isa: Isa, logits: &[f32], w: usize, phi: f32, keep: bool) -> RowResult {
    let plan = optimal_transport(isa, logits, w, phi);
    let (disparity, occlusion) = regress_row(&plan, w);
    RowResult {
        disparity: disparity.into_iter().map(|v| v * SCALE as f32).collect(),
        occlusion,
        logits: keep.then(|| logits.to_vec()),
        plan: keep.then_some(plan),
    }
}

/// Assembles the rows (in order) into the 1/4-resolution maps.
pub fn assemble(rows: Vec<RowResult>, w: usize) -> LowRes {
    let h = rows.len();
    let keep = rows.first().is_some_and(|r| r.plan.is_some());
    let mut low = LowRes {
        h,
        w,
        disparity: Vec::with_capacity(h * w),
        occlusion: Vec::with_capacity(h * w),
        logits: keep.then(|| Vec::with_capacity(h * w * w)),
        plans: keep.then(|| Vec::with_capacity(h * (w + 1) * (w + 1))),
    };
    for row in rows {
        low.disparity.extend(row.disparity);
        low.occlusion.extend(row.occlusion);
        if let (Some(all), Some(l)) = (low.logits.as_mut(), row.logits) {
            all.extend(l);
        }
        if let (Some(all), Some(p)) = (low.plans.as_mut(), row.plan) {
            all.extend(p);
        }
    }
    low
}

/// OT and raw regression over all rows of `logits` (`[h, w, w]` row-major), in parallel.
pub fn regress(isa: Isa, logits: &[f32], h: usize, w: usize, phi: f32, keep: bool) -> LowRes {
    debug_assert_eq!(logits.len(), h * w * w);
    let rows =
        par::map_collect("regression.rows", logits.par_chunks(w * w), |row| regress_logits_row(isa, row, w, phi, keep));
    assemble(rows, w)
}

/// Convex ×4 upsampling: `mask` `[9·16, h, w]` logits, `disparity` `[h, w]` → `[4h, 4w]`.
/// Mask channel `k·16 + a·4 + b` weighs neighbour k (row-major 3×3) for sub-pixel (a, b).
pub fn convex_upsample(mask: &[f32], disparity: &[f32], h: usize, w: usize) -> Vec<f32> {
    let plane = h * w;
    let (uh, uw) = (SCALE * h, SCALE * w);
    let mut out = vec![0f32; uh * uw];
    par::for_each("regression.convex_upsample", out.par_chunks_mut(SCALE * uw).enumerate(), |(y, band)| {
        for x in 0..w {
            let neighbours: [f32; 9] = std::array::from_fn(|k| {
                let (yy, xx) = (y as isize + (k / 3) as isize - 1, x as isize + (k % 3) as isize - 1);
                if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                    0.0
                } else {
                    disparity[yy as usize * w + xx as usize]
                }
            });
            for sub in 0..SCALE * SCALE {
                let logit = |k: usize| mask[(k * SCALE * SCALE + sub) * plane + y * w + x];
                let max = (0..9).map(logit).fold(f32::NEG_INFINITY, f32::max);
                let weights: [f64; 9] = std::array::from_fn(|k| ((logit(k) - max) as f64).exp());
                let total: f64 = weights.iter().sum();
                let value: f64 = weights.iter().zip(&neighbours).map(|(&e, &d)| e / total * d as f64).sum();
                let (a, b) = (sub / SCALE, sub % SCALE);
                band[a * uw + SCALE * x + b] = value as f32;
            }
        }
    });
    out
}

#[derive(Debug, Clone)]
pub struct RegressionHead {
    /// Dustbin score.
    pub phi: f32,
    /// `masknet.0` (3×3, 128→256) and `masknet.2` (1×1, 256→144), ReLU between.
    masknet: [Conv2d; 2],
}

impl RegressionHead {
    pub fn load(w: &mut WeightTaker, dim: usize) -> Result<Self> {
        let phi = w.take("regression_head.phi", &[])?[0];
        let masknet = [
            Conv2d::load(w, "regression_head.masknet.0", ConvSpec::new(dim, 2 * dim, 3), true)?,
            Conv2d::load(w, "regression_head.masknet.2", ConvSpec::new(2 * dim, 9 * SCALE * SCALE, 1), true)?,
        ];
        Ok(Self { phi, masknet })
    }

    pub fn set_isa(&mut self, isa: Isa) {
        self.masknet.iter_mut().for_each(|c| c.set_isa(isa));
    }

    /// Upsampling mask logits `[1, 144, h, w]` from the tokenizer's left features `[1, C, h, w]`.
    /// The convex-upsampling logits `[144, h, w]` from the left image's tokens `[C, h, w]`.
    pub fn upsample_mask(&self, left_tokens: &FeatureMap) -> Vec<f32> {
        let (h, w) = (left_tokens.h, left_tokens.w);
        let hidden = self.masknet[0].forward_map_relu(left_tokens);
        self.masknet[1].forward_host(&hidden.data, h, w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sinkhorn_rows_match_the_left_marginal() {
        // After a final u-update every row of the plan sums to 2w·μ_i: 1 inside, w for the bin.
        let w = 6;
        let logits: Vec<f32> = (0..w * w).map(|k| ((k * 37 % 11) as f32 - 5.0) * 0.3).collect();
        let plan = optimal_transport(Isa::portable(), &logits, w, 0.37);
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
        let (d, o) = regress_row(&plan, w);
        let want = (0.2 * 2.0 + 0.5 * 1.0 + 0.1 * 0.0) / 0.8;
        assert!((d[2] - want).abs() < 1e-6, "{} vs {want}", d[2]);
        assert!((o[2] - (1.0 - 0.8)).abs() < 1e-6);
        // Rows with no mass: norm forced to 1, occlusion 0, disparity 0.
        assert_eq!((d[0], o[0]), (0.0, 0.0));
    }

    #[test]
    fn convex_upsampling_of_a_constant_is_constant_inside() {
        let (h, w) = (3, 4);
        let disparity = vec![2.5f32; h * w];
        let mask: Vec<f32> = (0..144 * h * w).map(|k| (k % 7) as f32 * 0.1).collect();
        let up = convex_upsample(&mask, &disparity, h, w);
        // The centre low-res pixel (1, 1) has all 9 neighbours inside: every sub-pixel is 2.5.
        for a in 0..4 {
            for b in 0..4 {
                let v = up[(4 + a) * 16 + 4 + b];
                assert!((v - 2.5).abs() < 1e-5, "{v}");
            }
        }
    }
}
