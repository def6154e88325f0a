//! Linear layers `y = x·Wᵀ + b` on host token rows, at the layer's [`Isa`]: the packed f32
//! kernel of [`driver`] for whole 16-output blocks (one driver, instantiated at `avx512`,
//! `avx2` and `neon`, all on the same packed copy), in bf16 the same driver's pair-dot kernel
//! (AVX512-BF16) or AMX tiles, or `gemm` reading the PyTorch `[out, in]` weight transposed
//! through strides (`portable`, and outputs the packed kernels do not take).
//!
//! The level dispatch is in one place, [`Linear::forward_block`]; a level's kernel is its
//! [`driver::LinearLevel`] impl (see [`driver`] for how to add one).

pub mod driver;

use std::ops::Range;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use std::sync::OnceLock;

use rayon::prelude::*;

use crate::par;

#[cfg(target_arch = "aarch64")]
use crate::aarch64::neon::linear::Neon;
use crate::gemm::{Accumulate, Operand, matmul};
use crate::isa::Isa;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use crate::isa::Level;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use crate::linear::driver::{PackedWeight, bf16_kernel, linear_on, takes_outputs};
#[cfg(amx)]
use crate::x86_64::amx;
#[cfg(target_arch = "x86_64")]
use crate::x86_64::avx2::linear::Avx2;
#[cfg(target_arch = "x86_64")]
use crate::x86_64::avx512::linear::Avx512;

/// `y = x·Wᵀ + b`, weight kept in PyTorch layout `[out, in]`. Any block of consecutive outputs
/// can be computed on its own (the q, k, v blocks of an attention in-projection).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Vec<f32>,
    bias: Vec<f32>,
    in_dim: usize,
    isa: Isa,
    /// bf16 products asked for ([`Linear::set_bf16`]): the packed copy follows the level.
    bf16: bool,
    /// The weight rounded and packed for the AMX kernel, in bf16 at `amx` only.
    #[cfg(amx)]
    amx_bf16: Option<amx::PackedWeight>,
    /// The weight rounded to bf16 pairs for the driver's pair-dot kernel, in bf16 at a level
    /// with [`crate::isa::Bf16Dot::Avx512Bf16`] or [`crate::isa::Bf16Dot::NeonBf16`].
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    bf16_pairs: Option<PackedWeight<u32>>,
    /// The weight packed for the f32 kernel of [`driver`] (every level's), made on first use.
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    f32_packed: OnceLock<Option<PackedWeight>>,
}

impl Linear {
    /// Runs at the detected level until [`Linear::set_isa`].
    pub fn from_parts(weight: Vec<f32>, bias: Vec<f32>, out_dim: usize, in_dim: usize) -> Self {
        assert_eq!(weight.len(), out_dim * in_dim, "linear weight size");
        assert_eq!(bias.len(), out_dim, "linear bias size");
        Self {
            weight,
            bias,
            in_dim,
            isa: Isa::detected(),
            bf16: false,
            #[cfg(amx)]
            amx_bf16: None,
            #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
            bf16_pairs: None,
            #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
            f32_packed: OnceLock::new(),
        }
    }

    /// Runs at `isa`; in bf16, repacks the weight for the new level's bf16 dot product (a level
    /// without one drops bf16: the callers check [`Isa::bf16_dot`] first).
    pub fn set_isa(&mut self, isa: Isa) {
        self.isa = isa;
        self.bf16 &= isa.bf16_dot().is_some();
        self.pack_bf16();
    }

    /// With `bf16` (a level with a bf16 dot product, [`Isa::bf16_dot`]), rounds and packs the
    /// weight for bf16 products (the rounding of [`crate::bf16`]); without, drops the packed
    /// copy.
    pub fn set_bf16(&mut self, bf16: bool) {
        assert!(!bf16 || self.isa.bf16_dot().is_some(), "bf16 needs a bf16 dot product, which {} lacks", self.isa);
        self.bf16 = bf16;
        self.pack_bf16();
    }

    /// The bf16 packed copy for the level's bf16 dot product, or none in f32.
    fn pack_bf16(&mut self) {
        let path = self.isa.bf16_dot().filter(|_| self.bf16);
        #[cfg(amx)]
        {
            self.amx_bf16 = (path == Some(crate::isa::Bf16Dot::Amx))
                .then(|| amx::PackedWeight::new(&self.weight, self.out_dim(), self.in_dim));
        }
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        {
            let pairs = path.and_then(bf16_kernel).is_some();
            self.bf16_pairs = pairs.then(|| PackedWeight::bf16(&self.weight, self.out_dim(), self.in_dim)).flatten();
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        let _ = path;
    }

    pub fn out_dim(&self) -> usize {
        self.bias.len()
    }

    /// Whether [`Linear::forward_block`] runs `outputs` on the packed kernel of this crate
    /// (f32, or bf16 pairs), which sums each output of each row on its own in input order: then
    /// any cut of the rows, or of the outputs into whole packed blocks, gives the same values.
    /// The `gemm` crate's path and the AMX tiles promise no such thing (`false`).
    pub fn sums_outputs_alone(&self, outputs: &Range<usize>) -> bool {
        #[cfg(amx)]
        if self.amx_bf16.is_some() {
            return false;
        }
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        if takes_outputs(outputs) && outputs.end <= self.out_dim() {
            return self.bf16_pairs.is_some() || self.packed_f32().is_some();
        }
        let _ = outputs;
        false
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
        par::for_each(
            "linear.compose",
            weight.par_chunks_mut(k).zip(bias.par_iter_mut()).enumerate(),
            |(o, (out, b))| {
                let row = &self.weight[o * mid..(o + 1) * mid];
                let mut acc = vec![0f64; k];
                for (&w, inner_row) in row.iter().zip(inner.weight.chunks_exact(k)) {
                    acc.iter_mut().zip(inner_row).for_each(|(a, &x)| *a += w as f64 * x as f64);
                }
                out.iter_mut().zip(&acc).for_each(|(o, &a)| *o = a as f32);
                *b = (row.iter().zip(&inner.bias).map(|(&w, &b)| w as f64 * b as f64).sum::<f64>()
                    + self.bias[o] as f64) as f32;
            },
        );
        let mut composed = Linear::from_parts(weight, bias, n, k);
        composed.set_isa(self.isa);
        composed
    }

    /// Multiplies the weights and bias of outputs `outputs` by `factor` (folds a scaling that
    /// the official code applies after the projection).
    pub fn scale_outputs(&mut self, outputs: Range<usize>, factor: f64) {
        assert!(!self.bf16, "scale a linear layer before packing it in bf16");
        let scale = |v: &mut f32| *v = (*v as f64 * factor) as f32;
        self.weight[outputs.start * self.in_dim..outputs.end * self.in_dim].iter_mut().for_each(scale);
        self.bias[outputs].iter_mut().for_each(scale);
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        {
            self.f32_packed = OnceLock::new();
        }
    }

    /// The packed weight, at a level with a packed kernel (`avx2` and above, `neon`) and for
    /// whole blocks of outputs.
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    fn packed_f32(&self) -> Option<&PackedWeight> {
        if !(self.isa.has(Level::Avx2) || self.isa.has(Level::Neon)) {
            return None;
        }
        let packed = || PackedWeight::new(&self.weight, self.out_dim(), self.in_dim);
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
        assert!(outputs.end <= self.out_dim() && x_stride >= k && y_stride >= n, "linear block {outputs:?}");
        assert!(x.len() >= (rows - 1) * x_stride + k && y.len() >= (rows - 1) * y_stride + n, "linear buffers");
        let bias = &self.bias[outputs.clone()];
        #[cfg(amx)]
        if let Some(packed) = self.amx_bf16.as_ref().filter(|_| amx::takes_outputs(&outputs)) {
            amx::linear(packed, outputs, bias, x, x_stride, rows, y, y_stride, acc);
            return;
        }
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        if let Some(packed) = self.bf16_pairs.as_ref().filter(|_| takes_outputs(&outputs)) {
            let kernel =
                self.isa.bf16_dot().and_then(bf16_kernel).expect("bf16 pairs packed for a level with a kernel");
            kernel(packed, outputs, bias, x, x_stride, rows, y, y_stride, acc);
            return;
        }
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        if let Some(packed) = self.packed_f32().filter(|_| takes_outputs(&outputs)) {
            #[cfg(target_arch = "x86_64")]
            match self.isa.has(Level::Avx512) {
                true => linear_on::<Avx512>(packed, outputs, bias, x, x_stride, rows, y, y_stride, acc),
                false => linear_on::<Avx2>(packed, outputs, bias, x, x_stride, rows, y, y_stride, acc),
            }
            #[cfg(target_arch = "aarch64")]
            linear_on::<Neon>(packed, outputs, bias, x, x_stride, rows, y, y_stride, acc);
            return;
        }
        for row in y.chunks_mut(y_stride).take(rows) {
            match acc {
                Accumulate::Overwrite => row[..n].copy_from_slice(bias),
                Accumulate::Add => row[..n].iter_mut().zip(bias).for_each(|(o, b)| *o += b),
            }
        }
        let w = Operand::transposed(&self.weight[outputs.start * k..], k);
        matmul(self.isa, rows, n, k, y, y_stride, Operand::rows(x, x_stride), w, Accumulate::Add);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    /// `forward_block` against f64 sums, for output ranges the packed kernel takes (whole
    /// vectors) and ranges it leaves to the `gemm` path, overwriting and accumulating.
    fn check_linear(layer: &Linear, weight: &[f32], bias: &[f32], in_dim: usize, x: &[f32], rows: usize) {
        for outputs in [0..48, 16..48, 0..8, 8..40] {
            let n = outputs.len();
            let start = noise(rows * n, 7);
            for acc in [Accumulate::Overwrite, Accumulate::Add] {
                let mut got = start.clone();
                layer.forward_block(outputs.clone(), x, in_dim, rows, &mut got, n, acc);
                for (i, &g) in got.iter().enumerate() {
                    let (r, o) = (i / n, outputs.start + i % n);
                    let dot: f64 = (0..in_dim).map(|t| x[r * in_dim + t] as f64 * weight[o * in_dim + t] as f64).sum();
                    let want = dot + bias[o] as f64 + if acc == Accumulate::Add { start[i] as f64 } else { 0.0 };
                    let isa = layer.isa;
                    assert!(
                        (g as f64 - want).abs() < 1e-5,
                        "{isa} outputs {outputs:?} {acc:?} at ({r}, {o}): {g} vs {want}"
                    );
                }
            }
        }
    }

    /// In bf16, at every level with a bf16 dot product: whole blocks against the naive twin
    /// (rounded inputs, f64 sums), the rest on the f32 path; a level change repacks.
    #[test]
    fn bf16_blocks_match_their_naive_twin_at_every_level_with_a_bf16_dot_product() {
        use crate::bf16::{round, sum_tolerance};
        let levels: Vec<Isa> = Isa::available().into_iter().filter(|isa| isa.bf16_dot().is_some()).collect();
        if levels.is_empty() {
            eprintln!("skipped: no bf16 dot product on this CPU (AVX512-BF16, AMX-BF16 or FEAT_BF16)");
        }
        let (out_dim, in_dim, rows) = (48, 37, 11);
        let (weight, bias, x) = (noise(out_dim * in_dim, 4), noise(out_dim, 5), noise(rows * in_dim, 6));
        for isa in levels {
            let mut layer = Linear::from_parts(weight.clone(), bias.clone(), out_dim, in_dim);
            layer.set_isa(isa);
            layer.set_bf16(true);
            for outputs in [0..48, 16..48] {
                let n = outputs.len();
                let mut got = vec![f32::NAN; rows * n];
                layer.forward_block(outputs.clone(), &x, in_dim, rows, &mut got, n, Accumulate::Overwrite);
                for (i, &g) in got.iter().enumerate() {
                    let (r, o) = (i / n, outputs.start + i % n);
                    let terms: Vec<f64> = (0..in_dim)
                        .map(|t| round(x[r * in_dim + t]) as f64 * round(weight[o * in_dim + t]) as f64)
                        .collect();
                    let want = terms.iter().sum::<f64>() + bias[o] as f64;
                    let abs = terms.iter().map(|t| t.abs()).sum::<f64>() + bias[o].abs() as f64;
                    assert!(
                        (g as f64 - want).abs() <= sum_tolerance(in_dim, abs),
                        "{isa} bf16 ({r}, {o}): {g} vs {want}"
                    );
                    // and not the f32 result: the bf16 path ran
                    let exact: f64 =
                        (0..in_dim).map(|t| x[r * in_dim + t] as f64 * weight[o * in_dim + t] as f64).sum();
                    assert!(i > 0 || (g as f64 - exact - bias[o] as f64).abs() > 1e-6, "{isa}: the f32 path ran");
                }
            }
            // Back to f32: the f32 kernel's results again.
            layer.set_bf16(false);
            check_linear(&layer, &weight, &bias, in_dim, &x, rows);
        }
    }

    /// Where [`Linear::sums_outputs_alone`] says so, every cut of the rows (odd ones, single
    /// rows) and of the outputs into whole blocks gives the bytes of the whole call, in f32 and
    /// bf16; the portable level (the `gemm` crate) and ranges of part blocks say no.
    #[test]
    fn outputs_summed_alone_are_the_same_bytes_however_the_call_is_cut() {
        let (out_dim, in_dim, rows) = (96, 128, 13);
        let (weight, bias, x) = (noise(out_dim * in_dim, 4), noise(out_dim, 5), noise(rows * in_dim, 6));
        for isa in Isa::available() {
            for bf16 in [false, true].into_iter().filter(|&b| !b || isa.bf16_dot().is_some()) {
                let mut layer = Linear::from_parts(weight.clone(), bias.clone(), out_dim, in_dim);
                layer.set_isa(isa);
                layer.set_bf16(bf16);
                assert!(!layer.sums_outputs_alone(&(0..8)) && !layer.sums_outputs_alone(&(8..40)));
                if !layer.sums_outputs_alone(&(0..out_dim)) {
                    assert!(!(isa.has(Level::Avx2) || isa.has(Level::Neon)), "{isa}: the packed kernel runs");
                    continue;
                }
                let mut whole = vec![0f32; rows * out_dim];
                layer.forward_block(0..out_dim, &x, in_dim, rows, &mut whole, out_dim, Accumulate::Overwrite);
                let mut cut = vec![0f32; rows * out_dim];
                for (r0, r1) in [(0, 1), (1, 6), (6, 13)] {
                    for outputs in [0..32, 32..48, 48..96] {
                        let y = &mut cut[r0 * out_dim + outputs.start..];
                        layer.forward_block(
                            outputs,
                            &x[r0 * in_dim..],
                            in_dim,
                            r1 - r0,
                            y,
                            out_dim,
                            Accumulate::Overwrite,
                        );
                    }
                }
                let same = whole.iter().zip(&cut).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{isa} bf16 {bf16}: a cut call differs");
            }
        }
    }

    #[test]
    fn linear_blocks_match_naive_sums_at_every_level_and_after_scaling() {
        // Odd depths, one row, rows past one and two register blocks of 6.
        for (out_dim, in_dim, rows) in [(48, 37, 11), (48, 1, 1), (48, 128, 7), (64, 3, 13), (48, 2, 5)] {
            let weight = noise(out_dim * in_dim, 1);
            let bias = noise(out_dim, 2);
            let x = noise(rows * in_dim, 3);
            for isa in Isa::available() {
                let mut layer = Linear::from_parts(weight.clone(), bias.clone(), out_dim, in_dim);
                layer.set_isa(isa);
                check_linear(&layer, &weight, &bias, in_dim, &x, rows);
                // Scaling after a first use must reach the packed copy as well.
                layer.scale_outputs(8..24, 0.5);
                let (mut weight, mut bias) = (weight.clone(), bias.clone());
                weight[8 * in_dim..24 * in_dim].iter_mut().for_each(|v| *v = (*v as f64 * 0.5) as f32);
                bias[8..24].iter_mut().for_each(|v| *v = (*v as f64 * 0.5) as f32);
                check_linear(&layer, &weight, &bias, in_dim, &x, rows);
            }
        }
    }
}
