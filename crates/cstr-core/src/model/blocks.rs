//! Building blocks shared by the model parts: convolutions with BatchNorm or weight-norm folded
//! in at load time, per-channel affine maps, LayerNorm, linear maps (run by `cstr-kernels`), and the exact index maths of
//! PyTorch's `interpolate` (bilinear / linear with `align_corners=False`, and `nearest`).
//!
//! Nothing here imports from the model parts above it.

use cstr_kernels::par;
use rayon::prelude::*;

use cstr_kernels::conv::layer::Conv;
pub use cstr_kernels::conv::layer::ConvSpec;
pub use cstr_kernels::linear::Linear;
use cstr_kernels::{Isa, buffers, layer_norm};

use crate::error::Result;
use crate::precision::Precision;
use crate::weights::WeightTaker;

/// Fewest values per task of an elementwise pass: below it a task costs more to hand out than
/// to run.
const MIN_ELEMENTWISE_CHUNK: usize = 1 << 12;

/// Values per task of an elementwise pass over `len` values: about four tasks per thread the
/// loop is split for ([`par::threads`]).
pub fn elementwise_chunk(len: usize) -> usize {
    len.div_ceil(4 * par::threads()).max(MIN_ELEMENTWISE_CHUNK)
}

/// `x = f(x)` elementwise, in parallel chunks, as region `name`.
pub fn map_in_place(name: &'static str, x: &mut [f32], f: impl Fn(f32) -> f32 + Sync + Send) {
    let chunk = elementwise_chunk(x.len());
    par::for_each(name, x.par_chunks_mut(chunk), |c| c.iter_mut().for_each(|v| *v = f(*v)));
}

/// `x = f(x, y)` elementwise over two slices of one length, in parallel chunks, as region
/// `name`.
pub fn zip_map_in_place(name: &'static str, x: &mut [f32], y: &[f32], f: impl Fn(f32, f32) -> f32 + Sync + Send) {
    assert_eq!(x.len(), y.len(), "{name}: slices of one length");
    let chunk = elementwise_chunk(x.len());
    par::for_each(name, x.par_chunks_mut(chunk).zip(y.par_chunks(chunk)), |(x, y)| {
        x.iter_mut().zip(y).for_each(|(x, &y)| *x = f(*x, y));
    });
}

/// `x = max(x, 0)` elementwise, in parallel chunks.
pub fn relu_in_place(x: &mut [f32]) {
    map_in_place("blocks.relu", x, |v| v.max(0.0));
}

/// BatchNorm and LayerNorm epsilon of every norm in the official model.
pub const NORM_EPS: f64 = 1e-5;

/// The feature planes `[C, h, w]` of one image.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureMap {
    pub data: Vec<f32>,
    pub h: usize,
    pub w: usize,
}

impl FeatureMap {
    pub fn hw(&self) -> usize {
        self.h * self.w
    }

    pub fn channels(&self) -> usize {
        self.data.len() / self.hw()
    }

    /// The last `n` channels.
    pub fn last_channels(mut self, n: usize) -> Self {
        let start = (self.channels() - n) * self.hw();
        self.data.drain(..start);
        self
    }
}

/// `y = x·scale + shift` per channel of host planes: BatchNorm with running statistics.
#[derive(Debug, Clone)]
pub struct Affine {
    scale: Vec<f32>,
    shift: Vec<f32>,
}

/// BatchNorm folded to a per-channel (scale, shift), computed in f64 (both engines fold with it).
pub fn batch_norm_scale_shift(w: &mut WeightTaker, prefix: &str, channels: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    let shape = [channels];
    let gamma = w.take(&format!("{prefix}.weight"), &shape)?;
    let beta = w.take(&format!("{prefix}.bias"), &shape)?;
    let mean = w.take(&format!("{prefix}.running_mean"), &shape)?;
    let var = w.take(&format!("{prefix}.running_var"), &shape)?;
    let scale: Vec<f64> = (0..channels).map(|c| gamma[c] as f64 / (var[c] as f64 + NORM_EPS).sqrt()).collect();
    let shift = (0..channels).map(|c| beta[c] as f64 - mean[c] as f64 * scale[c]).collect();
    Ok((scale, shift))
}

/// The folded weight `g·v/‖v‖` (norm per output channel over the other three axes, in f64)
/// and the bias of the weight-normalised convolution `prefix` (both engines fold with it).
pub fn take_weight_norm(w: &mut WeightTaker, prefix: &str, spec: ConvSpec) -> Result<(Vec<f32>, Vec<f32>)> {
    let g = w.take(&format!("{prefix}.weight_g"), &[spec.out_channels, 1, 1, 1])?;
    let v = w.take(&format!("{prefix}.weight_v"), &spec.weight_shape())?;
    let bias = w.take(&format!("{prefix}.bias"), &[spec.out_channels])?;
    let per_out = v.len() / spec.out_channels;
    let mut weight = Vec::with_capacity(v.len());
    for (o, chunk) in v.chunks(per_out).enumerate() {
        let norm = chunk.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt();
        let factor = g[o] as f64 / norm;
        weight.extend(chunk.iter().map(|&x| (x as f64 * factor) as f32));
    }
    Ok((weight, bias))
}

impl Affine {
    pub fn load_batch_norm(w: &mut WeightTaker, prefix: &str, channels: usize) -> Result<Self> {
        let (scale, shift) = batch_norm_scale_shift(w, prefix, channels)?;
        let to = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
        Ok(Self { scale: to(scale), shift: to(shift) })
    }

    /// `relu(x·scale + shift)` of one image `[C, hw]`, planes in parallel.
    /// `relu(x·scale + shift)` of the channel planes `planes` (one per channel, `hw` values each:
    /// a concatenation that is never built) into `out` (`[C, hw]`, every value overwritten).
    pub fn forward_relu_into(&self, planes: &[&[f32]], out: &mut [f32]) {
        assert_eq!(planes.len(), self.scale.len(), "affine input channels");
        let hw = out.len() / planes.len().max(1);
        assert!(out.len() == planes.len() * hw && planes.iter().all(|p| p.len() == hw), "affine input size");
        par::for_each(
            "blocks.affine_relu",
            out.par_chunks_mut(hw).zip(planes.par_iter()).zip(self.scale.par_iter().zip(&self.shift)),
            |((o, x), (&a, &b))| {
                o.iter_mut().zip(x.iter()).for_each(|(o, &x)| *o = (x * a + b).max(0.0));
            },
        );
    }
}

/// A 2-D convolution (PyTorch weight layout `[out, in, k, k]`), square kernel and stride,
/// loaded from the state dict; the kernel crate's [`Conv`] runs it.
#[derive(Debug, Clone)]
pub struct Conv2d {
    conv: Conv,
}

impl Conv2d {
    pub fn from_parts(spec: ConvSpec, weight: Vec<f32>, bias: Option<Vec<f32>>) -> Self {
        Self { conv: Conv::new(spec, weight, bias) }
    }

    pub fn set_isa(&mut self, isa: Isa) {
        self.conv.set_isa(isa);
    }

    /// bf16 packs the weight for [`Self::forward_channels_last`] where the level's bf16 kernel takes
    /// it; f32 drops the packed copy. The caller checks that the level runs the precision.
    pub fn set_precision(&mut self, precision: Precision) {
        self.conv.set_bf16(precision == Precision::Bf16);
    }

    /// `{prefix}.weight` and, if `bias`, `{prefix}.bias`.
    pub fn load(w: &mut WeightTaker, prefix: &str, spec: ConvSpec, bias: bool) -> Result<Self> {
        let weight = w.take(&format!("{prefix}.weight"), &spec.weight_shape())?;
        let bias = match bias {
            true => Some(w.take(&format!("{prefix}.bias"), &[spec.out_channels])?),
            false => None,
        };
        Ok(Self::from_parts(spec, weight, bias))
    }

    /// A bias-free convolution followed by the BatchNorm `bn_prefix`, folded into one conv.
    pub fn load_with_batch_norm(w: &mut WeightTaker, prefix: &str, bn_prefix: &str, spec: ConvSpec) -> Result<Self> {
        let weight = w.take(&format!("{prefix}.weight"), &spec.weight_shape())?;
        let (scale, shift) = batch_norm_scale_shift(w, bn_prefix, spec.out_channels)?;
        let per_out = weight.len() / spec.out_channels;
        let folded = weight.iter().enumerate().map(|(i, &v)| (v as f64 * scale[i / per_out]) as f32).collect();
        let bias = shift.into_iter().map(|b| b as f32).collect();
        Ok(Self::from_parts(spec, folded, Some(bias)))
    }

    /// A weight-normalised convolution (`weight_g`, `weight_v`, `bias`): `w = g·v/‖v‖`, the norm
    /// taken per output channel over the other three axes, computed in f64.
    pub fn load_weight_norm(w: &mut WeightTaker, prefix: &str, spec: ConvSpec) -> Result<Self> {
        let (weight, bias) = take_weight_norm(w, prefix, spec)?;
        Ok(Self::from_parts(spec, weight, Some(bias)))
    }

    /// `[batch, cin, h, w]` on the host; returns `[batch, cout, oh, ow]` and (oh, ow).
    pub fn forward_batch(&self, x: &[f32], batch: usize, h: usize, w: usize) -> (Vec<f32>, usize, usize) {
        self.conv.forward_batch(x, batch, h, w)
    }

    /// One image `[cin, h, w]` → `[cout, oh, ow]`.
    pub fn forward_map(&self, x: &FeatureMap) -> FeatureMap {
        let (data, h, w) = self.forward_batch(&x.data, 1, x.h, x.w);
        FeatureMap { data, h, w }
    }

    /// [`Self::forward_map`] followed by a ReLU.
    pub fn forward_map_relu(&self, x: &FeatureMap) -> FeatureMap {
        let mut y = self.forward_map(x);
        relu_in_place(&mut y.data);
        y
    }

    /// The convolution over channels-last images `[batch, h, w, cin]` into `out`
    /// (`[batch, h, w, cout]`); stride-1, same-padded convolutions only.
    pub fn forward_channels_last(&self, x: &[f32], batch: usize, h: usize, w: usize, out: &mut [f32]) {
        self.conv.forward_channels_last(x, batch, h, w, out);
    }

    /// A stride-1 "same" convolution of one host image `[cin, h, w]` into `out` (`[cout, h, w]`,
    /// every value overwritten), clamped at zero as it is written where `relu`.
    pub fn forward_same_into(&self, x: &[f32], h: usize, w: usize, relu: bool, out: &mut [f32]) {
        self.conv.forward_same_into(x, 1, h, w, relu, out);
    }

    /// A stride-1 "same" convolution over one host image `[cin, h, w]`, giving `[cout, h, w]`.
    pub fn forward_host(&self, x: &[f32], h: usize, w: usize) -> Vec<f32> {
        assert!(self.spec().is_same(), "forward_host keeps the size: stride-1, same-padded convolutions only");
        self.forward_batch(x, 1, h, w).0
    }

    pub fn spec(&self) -> ConvSpec {
        self.conv.spec()
    }

    /// The PyTorch-layout weight and bias.
    pub fn weights(&self) -> (&[f32], Option<&[f32]>) {
        self.conv.weights()
    }

    /// The kernel crate's layer, for the kernels that fuse convolutions.
    pub fn kernel(&self) -> &Conv {
        &self.conv
    }
}

/// LayerNorm over the channels of host token rows (`weight`, `bias`), in f32 like PyTorch.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    isa: Isa,
}

impl LayerNorm {
    pub fn load(w: &mut WeightTaker, prefix: &str, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: w.take(&format!("{prefix}.weight"), &[dim])?,
            bias: w.take(&format!("{prefix}.bias"), &[dim])?,
            isa: Isa::detected(),
        })
    }

    pub fn set_isa(&mut self, isa: Isa) {
        self.isa = isa;
    }

    /// Normalises each row of `dim` channels of `x` into `out` (same length), rows in parallel.
    pub fn forward_into(&self, x: &[f32], out: &mut [f32]) {
        layer_norm::layer_norm(self.isa, x, out, &self.weight, &self.bias, NORM_EPS as f32);
    }
}

/// Source taps of PyTorch's linear interpolation with `align_corners=False` from `input` to
/// `output` samples: for each output index, `(i0, i1, λ)` with value `(1−λ)·x[i0] + λ·x[i1]`.
pub fn linear_taps(input: usize, output: usize) -> Vec<(usize, usize, f64)> {
    let scale = input as f64 / output as f64;
    (0..output)
        .map(|o| {
            let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            (i0, i1, src - i0 as f64)
        })
        .collect()
}

/// PyTorch's `nearest` source index for each of `output` samples from `input` ones:
/// `min(⌊dst · (in/out)⌋, in−1)`, with the scale computed in f32 as PyTorch does.
pub fn nearest_indices(input: usize, output: usize) -> Vec<usize> {
    let scale = input as f32 / output as f32;
    (0..output).map(|o| ((o as f32 * scale).floor() as usize).min(input - 1)).collect()
}

/// Nearest resize of a row-major `[h, w]` plane, bands of output rows in parallel (each row a
/// gather from one source row: no sums, so any split gives the same values).
pub fn resize_nearest(plane: &[f32], h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<f32> {
    if out_h == 0 || out_w == 0 {
        return Vec::new();
    }
    let (rows, cols) = (nearest_indices(h, out_h), nearest_indices(w, out_w));
    let mut out = buffers::zeros(out_h * out_w);
    let band = out_h.div_ceil(4 * par::threads());
    par::for_each(
        "blocks.resize_nearest",
        out.par_chunks_mut(band * out_w).zip(rows.par_chunks(band)),
        |(out, rows)| {
            for (row, &r) in out.chunks_mut(out_w).zip(rows) {
                let src = &plane[r * w..(r + 1) * w];
                row.iter_mut().zip(&cols).for_each(|(o, &c)| *o = src[c]);
            }
        },
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_taps_match_pytorch_half_pixel_rule() {
        // Upsampling 2 → 4: PyTorch gives sources 0, 0.25, 0.75, 1 (clamped at both ends).
        let taps = linear_taps(2, 4);
        let value = |(i0, i1, l): (usize, usize, f64)| [10.0, 20.0][i0] * (1.0 - l) + [10.0, 20.0][i1] * l;
        let got: Vec<f64> = taps.into_iter().map(value).collect();
        assert_eq!(got, vec![10.0, 12.5, 17.5, 20.0]);
    }

    /// Every band split (one thread's, 64 threads' in a recording) gives the naive gather.
    #[test]
    fn nearest_resize_is_the_gather_of_the_nearest_indices_on_any_split() {
        for (h, w, out_h, out_w) in [(94, 311, 375, 1242), (3, 5, 7, 2), (1, 1, 4, 3), (6, 9, 1, 1), (4, 4, 0, 3)] {
            let plane: Vec<f32> = (0..h * w).map(|i| i as f32 * 0.5 - 3.0).collect();
            let (rows, cols) = (nearest_indices(h, out_h), nearest_indices(w, out_w));
            let want: Vec<f32> =
                rows.iter().flat_map(|&r| cols.iter().map(|&c| plane[r * w + c]).collect::<Vec<_>>()).collect();
            let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
            assert_eq!(one.install(|| resize_nearest(&plane, h, w, out_h, out_w)), want, "{h}x{w} -> {out_h}x{out_w}");
            let (many, _) = par::record(64, || resize_nearest(&plane, h, w, out_h, out_w));
            assert_eq!(many, want, "{h}x{w} -> {out_h}x{out_w}, split for 64 threads");
        }
    }

    #[test]
    fn nearest_indices_floor_the_scaled_position() {
        assert_eq!(nearest_indices(3, 6), vec![0, 0, 1, 1, 2, 2]);
        assert_eq!(nearest_indices(36, 34), (0..34).map(|o| (o * 36) / 34).collect::<Vec<_>>());
        assert_eq!(nearest_indices(5, 5), vec![0, 1, 2, 3, 4]);
    }
}
