//! Building blocks shared by the model parts: convolutions with BatchNorm or weight-norm folded
//! in at load time, per-channel affine maps, LayerNorm, linear maps, and the exact index maths of
//! PyTorch's `interpolate` (bilinear / linear with `align_corners=False`, and `nearest`).
//!
//! Nothing here imports from the model parts above it.

use std::ops::Range;

use rayon::prelude::*;

use super::buffers;
use super::conv_kernel::{ConvShape, conv_output_size, conv2d_same, conv2d_same_nhwc, conv2d_strided};
use super::fast_math::multiversion;
use super::matmul::{Accumulate, Operand, matmul};
#[cfg(amx)]
use super::matmul_amx;
#[cfg(target_arch = "x86_64")]
use super::{linear_avx2, linear_avx512, winograd, winograd_nhwc, winograd_nhwc_avx2};
use crate::error::Result;
use crate::precision::Precision;
use crate::weights::WeightTaker;

/// `x = max(x, 0)` elementwise, in parallel chunks.
pub fn relu_in_place(x: &mut [f32]) {
    x.par_chunks_mut(1 << 16).for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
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

/// BatchNorm folded to a per-channel (scale, shift), computed in f64.
fn batch_norm_scale_shift(w: &mut WeightTaker, prefix: &str, channels: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    let shape = [channels];
    let gamma = w.take(&format!("{prefix}.weight"), &shape)?;
    let beta = w.take(&format!("{prefix}.bias"), &shape)?;
    let mean = w.take(&format!("{prefix}.running_mean"), &shape)?;
    let var = w.take(&format!("{prefix}.running_var"), &shape)?;
    let scale: Vec<f64> = (0..channels).map(|c| gamma[c] as f64 / (var[c] as f64 + NORM_EPS).sqrt()).collect();
    let shift = (0..channels).map(|c| beta[c] as f64 - mean[c] as f64 * scale[c]).collect();
    Ok((scale, shift))
}

impl Affine {
    pub fn load_batch_norm(w: &mut WeightTaker, prefix: &str, channels: usize) -> Result<Self> {
        let (scale, shift) = batch_norm_scale_shift(w, prefix, channels)?;
        let to = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
        Ok(Self { scale: to(scale), shift: to(shift) })
    }

    /// `relu(x·scale + shift)` of one image `[C, hw]`, planes in parallel.
    pub fn forward_relu(&self, x: &[f32], hw: usize) -> Vec<f32> {
        assert_eq!(x.len(), self.scale.len() * hw, "affine input size");
        let mut out = buffers::zeros(x.len());
        out.par_chunks_mut(hw).zip(x.par_chunks(hw)).zip(self.scale.par_iter().zip(&self.shift)).for_each(
            |((o, x), (&a, &b))| {
                o.iter_mut().zip(x).for_each(|(o, &x)| *o = (x * a + b).max(0.0));
            },
        );
        out
    }
}

/// A 2-D convolution (PyTorch weight layout `[out, in, k, k]`), square kernel and stride, run
/// by the host kernels of `conv_kernel.rs`: stride-1 "same" convolutions tiled from row
/// patches (bounded memory at any size), the strided ones from im2col tiles.
#[derive(Debug, Clone)]
pub struct Conv2d {
    spec: ConvSpec,
    weight: Vec<f32>,
    bias: Option<Vec<f32>>,
    /// The weight packed for the AMX channels-last 3×3 kernel, in bf16 precision only.
    #[cfg(amx)]
    bf16: Option<matmul_amx::PackedConv3x3>,
    /// The Winograd-transformed weight in each layout, made on first use (a convolution
    /// runs in one of them only).
    #[cfg(target_arch = "x86_64")]
    winograd: std::sync::OnceLock<Option<winograd::Filters>>,
    #[cfg(target_arch = "x86_64")]
    winograd_nhwc: std::sync::OnceLock<Option<winograd_nhwc::Filters>>,
}

/// Shape of one convolution as the state dict stores it.
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec {
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvSpec {
    pub const fn new(in_channels: usize, out_channels: usize, kernel: usize) -> Self {
        Self { in_channels, out_channels, kernel, stride: 1, padding: kernel / 2 }
    }

    /// Stride 1 and padding k/2: the output keeps the input's size.
    pub fn is_same(&self) -> bool {
        self.stride == 1 && self.kernel % 2 == 1 && self.padding == self.kernel / 2
    }

    pub const fn stride(mut self, stride: usize) -> Self {
        self.stride = stride;
        self
    }

    fn weight_shape(&self) -> [usize; 4] {
        [self.out_channels, self.in_channels, self.kernel, self.kernel]
    }
}

impl Conv2d {
    pub(crate) fn from_parts(spec: ConvSpec, weight: Vec<f32>, bias: Option<Vec<f32>>) -> Self {
        Self {
            spec,
            weight,
            bias,
            #[cfg(amx)]
            bf16: None,
            #[cfg(target_arch = "x86_64")]
            winograd: Default::default(),
            #[cfg(target_arch = "x86_64")]
            winograd_nhwc: Default::default(),
        }
    }

    /// bf16 packs the weight for [`Self::forward_channels_last`] where the AMX kernel takes
    /// it (stride-1 3×3, input channels a multiple of 32); f32 drops the packed copy.
    pub fn set_precision(&mut self, precision: Precision) {
        #[cfg(amx)]
        {
            let s = self.spec;
            let takes =
                self.is_same() && s.kernel == 3 && matmul_amx::PackedConv3x3::takes(s.in_channels, s.out_channels);
            self.bf16 = (precision == Precision::Bf16 && takes)
                .then(|| matmul_amx::PackedConv3x3::new(&self.weight, s.in_channels, s.out_channels));
        }
        #[cfg(not(amx))]
        assert_eq!(precision, Precision::F32, "bf16 needs the AMX kernel");
    }

    fn is_same(&self) -> bool {
        self.spec.is_same()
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
        Ok(Self::from_parts(spec, weight, Some(bias)))
    }

    /// `[batch, cin, h, w]` on the host; returns `[batch, cout, oh, ow]` and (oh, ow). The
    /// stride-1 3×3 ones run as Winograd on AVX-512 CPUs where they have enough outputs.
    pub fn forward_batch(&self, x: &[f32], batch: usize, h: usize, w: usize) -> (Vec<f32>, usize, usize) {
        let s = self.spec;
        let shape = ConvShape { batch, cin: s.in_channels, cout: s.out_channels, h, w, kernel: s.kernel };
        #[cfg(target_arch = "x86_64")]
        if let Some(filters) = self.winograd_filters() {
            return (winograd::conv2d_same(x, filters, self.bias.as_deref(), batch, h, w), h, w);
        }
        if self.is_same() {
            (conv2d_same(x, &self.weight, self.bias.as_deref(), shape), h, w)
        } else {
            let (oh, ow) = (
                conv_output_size(h, s.kernel, s.stride, s.padding),
                conv_output_size(w, s.kernel, s.stride, s.padding),
            );
            (conv2d_strided(x, &self.weight, self.bias.as_deref(), shape, s.stride, s.padding), oh, ow)
        }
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
        let s = self.spec;
        let shape = ConvShape { batch, cin: s.in_channels, cout: s.out_channels, h, w, kernel: s.kernel };
        assert!(self.is_same(), "channels-last convolutions are stride-1 and same-padded");
        #[cfg(amx)]
        if let Some(packed) = &self.bf16 {
            let zeros;
            let bias = match &self.bias {
                Some(b) => b.as_slice(),
                None => {
                    zeros = vec![0.0; s.out_channels];
                    &zeros
                }
            };
            return matmul_amx::conv3x3_channels_last(packed, bias, x, batch, h, w, out);
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(filters) = self.winograd_nhwc_filters() {
            let zeros = vec![0.0; s.out_channels];
            let bias = self.bias.as_deref().unwrap_or(&zeros);
            if winograd_nhwc::takes(s.in_channels, s.out_channels) {
                return winograd_nhwc::conv2d_same(x, filters, bias, batch, h, w, out);
            }
            return winograd_nhwc_avx2::conv2d_same(x, filters, bias, batch, h, w, out);
        }
        conv2d_same_nhwc(x, &self.weight, self.bias.as_deref(), shape, out);
    }

    /// A stride-1 "same" convolution over one host image `[cin, h, w]`, giving `[cout, h, w]`.
    pub fn forward_host(&self, x: &[f32], h: usize, w: usize) -> Vec<f32> {
        assert!(self.is_same(), "forward_host keeps the size: stride-1, same-padded convolutions only");
        self.forward_batch(x, 1, h, w).0
    }

    pub fn spec(&self) -> ConvSpec {
        self.spec
    }

    /// The PyTorch-layout weight and bias.
    pub fn weights(&self) -> (&[f32], Option<&[f32]>) {
        (&self.weight, self.bias.as_deref())
    }

    #[cfg(target_arch = "x86_64")]
    fn is_winograd_3x3(&self) -> bool {
        self.spec.is_same() && self.spec.kernel == 3
    }

    /// The Winograd-transformed weight (NCHW kernel), on CPUs and convolutions that take that
    /// path: 3×3 "same" with at least `WINOGRAD_MIN_OUTPUTS` outputs.
    #[cfg(target_arch = "x86_64")]
    pub fn winograd_filters(&self) -> Option<&winograd::Filters> {
        let s = self.spec;
        let takes = self.is_winograd_3x3() && s.out_channels >= WINOGRAD_MIN_OUTPUTS && winograd::available();
        self.winograd
            .get_or_init(|| takes.then(|| winograd::Filters::new(&self.weight, s.in_channels, s.out_channels)))
            .as_ref()
    }

    /// The Winograd-transformed weight for the channels-last kernel, where it takes this conv.
    #[cfg(target_arch = "x86_64")]
    fn winograd_nhwc_filters(&self) -> Option<&winograd_nhwc::Filters> {
        let s = self.spec;
        let takes = self.is_winograd_3x3()
            && (winograd_nhwc::takes(s.in_channels, s.out_channels)
                || winograd_nhwc_avx2::takes(s.in_channels, s.out_channels));
        self.winograd_nhwc
            .get_or_init(|| takes.then(|| winograd_nhwc::Filters::new(&self.weight, s.in_channels, s.out_channels)))
            .as_ref()
    }
}

/// Fewer output channels than one register block (8) would waste most of the Winograd
/// kernel's products; the direct kernel wastes the same, but without the transforms.
#[cfg(target_arch = "x86_64")]
const WINOGRAD_MIN_OUTPUTS: usize = 8;

/// LayerNorm over the channels of host token rows (`weight`, `bias`), in f32 like PyTorch.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl LayerNorm {
    pub fn load(w: &mut WeightTaker, prefix: &str, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: w.take(&format!("{prefix}.weight"), &[dim])?,
            bias: w.take(&format!("{prefix}.bias"), &[dim])?,
        })
    }

    /// Normalises each row of `dim` channels of `x` into `out` (same length), rows in parallel.
    pub fn forward_into(&self, x: &[f32], out: &mut [f32]) {
        let dim = self.weight.len();
        assert_eq!(x.len(), out.len(), "layer norm buffers");
        const ROWS_PER_TASK: usize = 256;
        out.par_chunks_mut(dim * ROWS_PER_TASK)
            .zip(x.par_chunks(dim * ROWS_PER_TASK))
            .for_each(|(out, x)| normalize_rows(x, out, &self.weight, &self.bias));
    }
}

/// Σ of `values` in 16 lane sums (a serial f32 sum would not vectorise).
#[inline(always)]
fn lane_sum(values: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks = values.chunks_exact(16);
    for chunk in &mut chunks {
        lanes.iter_mut().zip(chunk).for_each(|(l, &v)| *l += f(v));
    }
    chunks.remainder().iter().map(|&v| f(v)).sum::<f32>() + lanes.iter().sum::<f32>()
}

multiversion! {
/// LayerNorm of each `weight.len()`-channel row of `x` into `out`.
fn normalize_rows(x: &[f32], out: &mut [f32], weight: &[f32], bias: &[f32]) {
    let dim = weight.len();
    for (o, row) in out.chunks_mut(dim).zip(x.chunks(dim)) {
        let n = dim as f32;
        let mean = lane_sum(row, |v| v) / n;
        let var = lane_sum(row, |v| (v - mean) * (v - mean)) / n;
        let inv = 1.0 / (var + NORM_EPS as f32).sqrt();
        for (((o, &v), &g), &b) in o.iter_mut().zip(row).zip(weight).zip(bias) {
            *o = (v - mean) * inv * g + b;
        }
    }
}
}

/// `y = x·Wᵀ + b` on host token rows; `weight` kept in PyTorch layout `[out, in]` and read
/// transposed through strides. Any block of consecutive outputs can be computed on its own
/// (the q, k, v blocks of an attention in-projection).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Vec<f32>,
    bias: Vec<f32>,
    in_dim: usize,
    /// The weight rounded and packed for the AMX kernel, in bf16 precision only.
    #[cfg(amx)]
    bf16: Option<matmul_amx::PackedWeight>,
    /// The weight packed for the AVX-512 f32 kernel, made on first use.
    #[cfg(target_arch = "x86_64")]
    f32_packed: std::sync::OnceLock<Option<linear_avx512::PackedWeight>>,
}

impl Linear {
    pub fn from_parts(weight: Vec<f32>, bias: Vec<f32>, out_dim: usize, in_dim: usize) -> Self {
        assert_eq!(weight.len(), out_dim * in_dim, "linear weight size");
        assert_eq!(bias.len(), out_dim, "linear bias size");
        Self {
            weight,
            bias,
            in_dim,
            #[cfg(amx)]
            bf16: None,
            #[cfg(target_arch = "x86_64")]
            f32_packed: Default::default(),
        }
    }

    /// Packs the weight for bf16 products, or drops the packed copy for f32. The caller
    /// checks that the precision is supported.
    pub fn set_precision(&mut self, precision: Precision) {
        #[cfg(amx)]
        {
            self.bf16 = (precision == Precision::Bf16)
                .then(|| matmul_amx::PackedWeight::new(&self.weight, self.out_dim(), self.in_dim));
        }
        #[cfg(not(amx))]
        assert_eq!(precision, Precision::F32, "bf16 needs the AMX kernel");
    }

    pub fn out_dim(&self) -> usize {
        self.bias.len()
    }

    /// The weight `[out, in]` and bias `[out]`.
    pub fn parts(&self) -> (&[f32], &[f32]) {
        (&self.weight, &self.bias)
    }

    /// `self ∘ inner`: one layer computing `self(inner(x))` (sums in f64, rounded once).
    pub fn after(&self, inner: &Linear) -> Linear {
        let (n, mid, k) = (self.out_dim(), self.in_dim, inner.in_dim);
        assert_eq!(inner.out_dim(), mid, "composed linear layers' sizes");
        let mut weight = vec![0f32; n * k];
        let mut bias = vec![0f32; n];
        // One output row at a time, the sum over m outermost: the same order of f64 additions
        // per element as a dot product, but over contiguous rows of `inner` (vectorised).
        weight.par_chunks_mut(k).zip(bias.par_iter_mut()).enumerate().for_each(|(o, (out, b))| {
            let row = &self.weight[o * mid..(o + 1) * mid];
            let mut acc = vec![0f64; k];
            for (&w, inner_row) in row.iter().zip(inner.weight.chunks_exact(k)) {
                acc.iter_mut().zip(inner_row).for_each(|(a, &x)| *a += w as f64 * x as f64);
            }
            out.iter_mut().zip(&acc).for_each(|(o, &a)| *o = a as f32);
            *b = (row.iter().zip(&inner.bias).map(|(&w, &b)| w as f64 * b as f64).sum::<f64>() + self.bias[o] as f64)
                as f32;
        });
        Linear::from_parts(weight, bias, n, k)
    }

    /// Multiplies the weights and bias of outputs `outputs` by `factor` (folds a scaling that
    /// the official code applies after the projection).
    pub fn scale_outputs(&mut self, outputs: Range<usize>, factor: f64) {
        #[cfg(amx)]
        assert!(self.bf16.is_none(), "scale a linear layer before packing it");
        let scale = |v: &mut f32| *v = (*v as f64 * factor) as f32;
        self.weight[outputs.start * self.in_dim..outputs.end * self.in_dim].iter_mut().for_each(scale);
        self.bias[outputs].iter_mut().for_each(scale);
        #[cfg(target_arch = "x86_64")]
        {
            self.f32_packed = Default::default();
        }
    }

    #[cfg(target_arch = "x86_64")]
    fn packed_f32(&self) -> Option<&linear_avx512::PackedWeight> {
        let packed = || {
            (linear_avx512::available() || linear_avx2::available())
                .then(|| linear_avx512::PackedWeight::new(&self.weight, self.out_dim(), self.in_dim))
                .flatten()
        };
        self.f32_packed.get_or_init(packed).as_ref()
    }

    /// For `rows` rows of `x` (row stride `x_stride`), writes or adds outputs `outputs` into
    /// `y` (row stride `y_stride`, `outputs.len()` columns used). Single-threaded.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_block(
        &self,
        outputs: Range<usize>,
        x: &[f32],
        x_stride: usize,
        rows: usize,
        y: &mut [f32],
        y_stride: usize,
        acc: Accumulate,
    ) {
        let (k, n) = (self.in_dim, outputs.len());
        if rows == 0 {
            return;
        }
        assert!(outputs.end <= self.out_dim() && x_stride >= k && y_stride >= n);
        assert!(x.len() >= (rows - 1) * x_stride + k && y.len() >= (rows - 1) * y_stride + n, "linear buffers");
        let bias = &self.bias[outputs.clone()];
        #[cfg(amx)]
        if let Some(packed) = self.bf16.as_ref().filter(|_| matmul_amx::takes_outputs(&outputs)) {
            matmul_amx::linear(packed, outputs, bias, x, x_stride, rows, y, y_stride, acc);
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(packed) = self.packed_f32().filter(|_| linear_avx512::takes_outputs(&outputs)) {
            if linear_avx512::available() {
                linear_avx512::linear(packed, outputs, bias, x, x_stride, rows, y, y_stride, acc);
            } else {
                linear_avx2::linear(packed, outputs, bias, x, x_stride, rows, y, y_stride, acc);
            }
            return;
        }
        for row in y.chunks_mut(y_stride).take(rows) {
            match acc {
                Accumulate::Overwrite => row[..n].copy_from_slice(bias),
                Accumulate::Add => row[..n].iter_mut().zip(bias).for_each(|(o, b)| *o += b),
            }
        }
        let w = Operand::transposed(&self.weight[outputs.start * k..], k);
        // SAFETY: x and y bounds are asserted above; w reads rows outputs of the [out, in] weight.
        unsafe { matmul(rows, n, k, y.as_mut_ptr(), y_stride, Operand::rows(x, x_stride), w, Accumulate::Add) };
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

/// Nearest resize of a row-major `[h, w]` plane.
pub fn resize_nearest(plane: &[f32], h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<f32> {
    let rows = nearest_indices(h, out_h);
    let cols = nearest_indices(w, out_w);
    let mut out = Vec::with_capacity(out_h * out_w);
    for &r in &rows {
        let src = &plane[r * w..(r + 1) * w];
        out.extend(cols.iter().map(|&c| src[c]));
    }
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

    /// `forward_block` against f64 sums, for output ranges the packed kernel takes (whole
    /// vectors) and ranges it leaves to the `gemm` path, overwriting and accumulating.
    fn check_linear(layer: &Linear, weight: &[f32], bias: &[f32], in_dim: usize, x: &[f32], rows: usize) {
        for outputs in [0..48, 16..48, 0..8, 8..40] {
            let n = outputs.len();
            let start = crate::testing::noise(rows * n, 7);
            for acc in [Accumulate::Overwrite, Accumulate::Add] {
                let mut got = start.clone();
                layer.forward_block(outputs.clone(), x, in_dim, rows, &mut got, n, acc);
                for (i, &g) in got.iter().enumerate() {
                    let (r, o) = (i / n, outputs.start + i % n);
                    let dot: f64 = (0..in_dim).map(|t| x[r * in_dim + t] as f64 * weight[o * in_dim + t] as f64).sum();
                    let want = dot + bias[o] as f64 + if acc == Accumulate::Add { start[i] as f64 } else { 0.0 };
                    assert!((g as f64 - want).abs() < 1e-5, "outputs {outputs:?} {acc:?} at ({r}, {o}): {g} vs {want}");
                }
            }
        }
    }

    #[test]
    fn linear_blocks_match_naive_sums_on_both_paths_and_after_scaling() {
        let (out_dim, in_dim, rows) = (48, 37, 11);
        let weight = crate::testing::noise(out_dim * in_dim, 1);
        let bias = crate::testing::noise(out_dim, 2);
        let x = crate::testing::noise(rows * in_dim, 3);
        let mut layer = Linear::from_parts(weight.clone(), bias.clone(), out_dim, in_dim);
        check_linear(&layer, &weight, &bias, in_dim, &x, rows);
        // Scaling after a first use must reach the packed copy as well.
        layer.scale_outputs(8..24, 0.5);
        let (mut weight, mut bias) = (weight, bias);
        weight[8 * in_dim..24 * in_dim].iter_mut().for_each(|v| *v = (*v as f64 * 0.5) as f32);
        bias[8..24].iter_mut().for_each(|v| *v = (*v as f64 * 0.5) as f32);
        check_linear(&layer, &weight, &bias, in_dim, &x, rows);
    }

    #[test]
    fn nearest_indices_floor_the_scaled_position() {
        assert_eq!(nearest_indices(3, 6), vec![0, 0, 1, 1, 2, 2]);
        assert_eq!(nearest_indices(36, 34), (0..34).map(|o| (o * 36) / 34).collect::<Vec<_>>());
        assert_eq!(nearest_indices(5, 5), vec![0, 1, 2, 3, 4]);
    }
}
