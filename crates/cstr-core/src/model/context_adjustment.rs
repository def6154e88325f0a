//! Context adjustment layer: refines the full-resolution disparity and occlusion with the image.
//!
//! Follows `module/context_adjustment_layer.py` (after WDSR) and the normalisation around it in
//! `module/regression_head.py`: disparity normalised by its mean and unbiased std (+1e-6) over
//! the whole map, occlusion as (o − 0.5)/0.5, each concatenated before the normalised input
//! image. Disparity head: `in_conv`, residual blocks `x + conv(relu(conv([disp, x])))`,
//! `out_conv`, residual to the normalised disparity, de-normalised. Occlusion head: four
//! weight-normed convs with ReLUs after the 2nd and 4th, a plain conv and a sigmoid.
//!
//! Everything runs on host planes (NCHW, one image). Each residual block is fused and tiled by
//! rows: a tile computes its 64-channel inner activation (with a one-row halo) in a per-thread
//! buffer, so the `[64, h, w]` plane — 1.5 GB at 2000×3000 — never exists. With the AVX-512
//! direct 3×3 kernel that buffer is already the zero-bordered layout the outer conv reads.

use rayon::prelude::*;

use super::blocks::{relu_in_place, Conv2d, ConvSpec};
#[cfg(target_arch = "x86_64")]
use super::conv_kernel::{conv3x3_padded, direct_3x3_available, fill_padded, pack_3x3, PaddedShape};
use super::conv_kernel::{conv_rows, ConvScratch, ConvShape, Planes};
use super::matmul::SharedMut;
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

/// Output pixels per residual-block tile (whole rows, at least [`MIN_TILE_ROWS`]).
const TILE_PIXELS: usize = 16384;
/// Fewer rows would spend most of the inner conv on the two halo rows.
const MIN_TILE_ROWS: usize = 8;

impl ResBlock {
    /// `x + conv(relu(conv([disp, x])))` for `x` `[f, h, w]`, `disp` `[h, w]`.
    fn forward(&self, x: &[f32], disp: &[f32], h: usize, w: usize) -> Vec<f32> {
        #[cfg(target_arch = "x86_64")]
        if direct_3x3_available() {
            return self.forward_direct(x, disp, h, w);
        }
        self.forward_tiled(x, disp, h, w)
    }

    /// Rows per tile and the tiles' first rows.
    fn tiles(h: usize, w: usize) -> (usize, Vec<usize>) {
        let rows_per_tile = (TILE_PIXELS / w).max(MIN_TILE_ROWS).min(h);
        (rows_per_tile, (0..h).step_by(rows_per_tile).collect())
    }

    /// [`ResBlock::forward`] through the AVX-512 direct 3×3 kernel: per tile, the inner conv
    /// writes `relu(conv + bias)` straight into the zero-bordered planes the outer conv reads,
    /// and the outer conv's rows go straight into the output, so the 64-channel activation is
    /// never copied.
    #[cfg(target_arch = "x86_64")]
    fn forward_direct(&self, x: &[f32], disp: &[f32], h: usize, w: usize) -> Vec<f32> {
        let [inner, outer] = &self.module;
        let ((w1, b1), (w2, b2)) = (inner.weights(), outer.weights());
        let (b1, b2) = (b1.expect("residual convs have a bias"), b2.expect("residual convs have a bias"));
        let (cin, mid, cout) = (inner.spec().in_channels, inner.spec().out_channels, outer.spec().out_channels);
        let hw = h * w;
        let (rows_per_tile, tiles) = Self::tiles(h, w);
        let (mut packed1, mut packed2) = (Vec::new(), Vec::new());
        pack_3x3(w1, cin, mid, &mut packed1);
        pack_3x3(w2, mid, cout, &mut packed2);
        // Every tile writes x + update for its own rows.
        let mut out = vec![0f32; x.len()];
        let out_ptr = SharedMut(out.as_mut_ptr());
        let planes: Vec<&[f32]> = std::iter::once(disp).chain(x.chunks(hw)).collect();
        tiles.par_iter().for_each_init(
            || (Vec::new(), Vec::new(), Vec::new()),
            |(input, act, tile): &mut (Vec<f32>, Vec<f32>, Vec<f32>), &y0| {
                let out_ptr = out_ptr;
                let rows = rows_per_tile.min(h - y0);
                // Inner rows a..b: the tile's rows plus one halo row each side inside the image.
                let (a, b) = (y0.saturating_sub(1), (y0 + rows + 1).min(h));
                // The inner conv's input: image rows a−1 ..= b (zero outside the image).
                let input_shape = PaddedShape { channels: cin, rows: b - a + 2, w };
                fill_padded(Planes::Split(&planes), h, a, input_shape, input);
                // Inner rows a..b; their zero border is the outer conv's padding exactly where
                // the image ends (elsewhere the halo rows are real).
                let act_shape = PaddedShape { channels: mid, rows: b - a, w };
                // Every image row of `act` is written by the inner conv below.
                act.resize(act_shape.buffer_len(), 0.0);
                act_shape.zero_border(act);
                conv3x3_padded(input, input_shape, &packed1, mid, 1, b - a, tile, |co, r, values| {
                    let at = act_shape.index(co, r - 1, 0);
                    act[at..at + w].iter_mut().zip(values).for_each(|(o, v)| *o = (v + b1[co]).max(0.0));
                });
                conv3x3_padded(act, act_shape, &packed2, cout, y0 - a, rows, tile, |co, r, values| {
                    let at = co * hw + (a + r) * w;
                    // SAFETY: row a + r ∈ y0..y0+rows of plane co belongs to this tile only.
                    let dst = unsafe { std::slice::from_raw_parts_mut(out_ptr.0.add(at), w) };
                    for ((o, &skip), &v) in dst.iter_mut().zip(&x[at..at + w]).zip(values) {
                        *o = skip + (v + b2[co]);
                    }
                });
            },
        );
        out
    }

    /// [`ResBlock::forward`] through [`conv_rows`] on any CPU.
    fn forward_tiled(&self, x: &[f32], disp: &[f32], h: usize, w: usize) -> Vec<f32> {
        let [inner, outer] = &self.module;
        let (w1, b1) = inner.weights();
        let (w2, b2) = outer.weights();
        let (cin, mid, cout) = (inner.spec().in_channels, inner.spec().out_channels, outer.spec().out_channels);
        let hw = h * w;
        let (rows_per_tile, tiles) = Self::tiles(h, w);
        // Every tile writes x + update for its own rows.
        let mut out = vec![0f32; x.len()];
        let out_ptr = SharedMut(out.as_mut_ptr());
        // The inner conv's input, [disp, x], as planes: never concatenated.
        let planes: Vec<&[f32]> = std::iter::once(disp).chain(x.chunks(hw)).collect();
        tiles.par_iter().for_each_init(
            || (ConvScratch::default(), Vec::new(), Vec::new()),
            |(patch, inner_act, update): &mut (ConvScratch, Vec<f32>, Vec<f32>), &y0| {
                let out_ptr = out_ptr;
                let rows = rows_per_tile.min(h - y0);
                // Inner rows a..b: the tile's rows plus one halo row each side inside the image.
                let (a, b) = (y0.saturating_sub(1), (y0 + rows + 1).min(h));
                let s1 = ConvShape { batch: 1, cin, cout: mid, h, w, kernel: 3 };
                inner_act.resize(mid * (b - a) * w, 0.0);
                // SAFETY: inner_act holds `mid` planes of (b−a)·w values.
                unsafe { conv_rows(Planes::Split(&planes), w1, b1, s1, a, b - a, patch, inner_act.as_mut_ptr(), (b - a) * w) };
                inner_act.iter_mut().for_each(|v| *v = v.max(0.0));
                // The inner rows form an image of b−a rows whose edges are zero-padded exactly
                // where the real image ends (elsewhere the halo rows are real).
                let s2 = ConvShape { batch: 1, cin: mid, cout, h: b - a, w, kernel: 3 };
                update.resize(cout * rows * w, 0.0);
                // SAFETY: update holds `cout` planes of rows·w values.
                unsafe { conv_rows(Planes::Image(inner_act), w2, b2, s2, y0 - a, rows, patch, update.as_mut_ptr(), rows * w) };
                for (c, delta) in update.chunks(rows * w).enumerate() {
                    // SAFETY: rows y0..y0+rows of each plane of `out` belong to this tile only.
                    let dst = unsafe { std::slice::from_raw_parts_mut(out_ptr.0.add(c * hw + y0 * w), rows * w) };
                    let skip = &x[c * hw + y0 * w..][..rows * w];
                    dst.iter_mut().zip(skip).zip(delta).for_each(|((o, x), d)| *o = x + d);
                }
            },
        );
        out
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
        Ok(Self {
            in_conv,
            layers,
            out_conv,
            occ_head,
        })
    }

    /// `disparity`, `occlusion`: full-resolution `[h, w]` planes; `image`: the normalised left
    /// image `[3, h, w]`. Returns the refined (disparity, occlusion probability).
    pub fn forward(&self, disparity: &[f32], occlusion: &[f32], image: &[f32], h: usize, w: usize) -> (Vec<f32>, Vec<f32>) {
        let (mean, std) = mean_std(disparity);
        let std = std + STD_EPS;
        let disp_n: Vec<f32> = disparity.iter().map(|&d| ((d as f64 - mean) / std) as f32).collect();
        let occ_n: Vec<f32> = occlusion.iter().map(|&o| (o - 0.5) / 0.5).collect();

        let mut feat = self.in_conv.forward_host(&[&disp_n, image].concat(), h, w);
        for layer in &self.layers {
            feat = layer.forward(&feat, &disp_n, h, w);
        }
        let residual = self.out_conv.forward_host(&feat, h, w);
        drop(feat);
        let disparity = disp_n.iter().zip(&residual).map(|(&d, &r)| ((d + r) as f64 * std + mean) as f32).collect();

        let [c0, c1, c3, c4, c6] = &self.occ_head;
        let mut x = c1.forward_host(&c0.forward_host(&[&occ_n, image].concat(), h, w), h, w);
        relu_in_place(&mut x);
        let mut x = c4.forward_host(&c3.forward_host(&x, h, w), h, w);
        relu_in_place(&mut x);
        let logits = c6.forward_host(&x, h, w);
        let occlusion = logits.into_iter().map(|v| 1.0 / (1.0 + (-v).exp())).collect();
        (disparity, occlusion)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn direct_residual_block_matches_the_tiled_one() {
        if !direct_3x3_available() {
            return;
        }
        let (f, mid) = (3, 8);
        let conv = |cin, cout, seed| Conv2d::from_parts(ConvSpec::new(cin, cout, 3), noise(cout * cin * 9, seed), Some(noise(cout, seed + 1)));
        let block = ResBlock { module: [conv(f + 1, mid, 1), conv(mid, f, 3)] };
        // One tile, several tiles (rows below and above MIN_TILE_ROWS), one-pixel-wide rows.
        for (seed, (h, w)) in [(5, 7), (70, 300), (40, 1), (9, 2100)].into_iter().enumerate() {
            let (x, disp) = (noise(f * h * w, 10 + seed as u64), noise(h * w, 20 + seed as u64));
            let (direct, tiled) = (block.forward_direct(&x, &disp, h, w), block.forward_tiled(&x, &disp, h, w));
            let worst = direct.iter().zip(&tiled).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0f32, f32::max);
            assert!(worst < 1e-5, "{h}x{w}: max relative |Δ| {worst}");
        }
    }
}
