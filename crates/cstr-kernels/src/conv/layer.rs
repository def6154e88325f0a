//! A convolution layer's weights and the choice of kernel for each call: Winograd (both
//! layouts, at `avx2`, `avx512` and `neon`), the direct 3×3 kernel (AVX-512 or AVX2), AMX tiles
//! (bf16), or the portable GEMM-based tiles, by the layer's [`Isa`] and shape.

use std::sync::OnceLock;

use super::{
    ConvShape, bf16 as pairs, conv_output_size, conv2d_same_into, conv2d_same_nhwc, conv2d_strided, winograd,
    winograd_nhwc,
};
use crate::buffers;
use crate::isa::Isa;
#[cfg(amx)]
use crate::x86_64::amx;

/// Shape of one convolution as PyTorch stores it: square kernel and stride, zero padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvSpec {
    /// Stride 1, padding k/2.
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

    /// `[out, in, k, k]`
    pub fn weight_shape(&self) -> [usize; 4] {
        [self.out_channels, self.in_channels, self.kernel, self.kernel]
    }

    fn shape(&self, batch: usize, h: usize, w: usize) -> ConvShape {
        ConvShape { batch, cin: self.in_channels, cout: self.out_channels, h, w, kernel: self.kernel }
    }
}

/// Fewer output channels than one filter block (8) would waste most of the Winograd
/// kernel's products; the direct kernel wastes the same, but without the transforms.
const WINOGRAD_MIN_OUTPUTS: usize = 8;

/// A 2-D convolution (PyTorch weight layout `[out, in, k, k]`) run at its [`Isa`].
#[derive(Debug, Clone)]
pub struct Conv {
    spec: ConvSpec,
    weight: Vec<f32>,
    bias: Option<Vec<f32>>,
    isa: Isa,
    /// bf16 products asked for ([`Conv::set_bf16`]): the packed copy follows the level.
    bf16: bool,
    /// The weight packed for the AMX channels-last 3×3 kernel, in bf16 at `amx` only.
    #[cfg(amx)]
    amx_bf16: Option<amx::PackedConv3x3>,
    /// The weight rounded to bf16 pairs per tap for [`pairs::conv3x3_channels_last_on`], in
    /// bf16 at a level with AVX512-BF16 or FEAT_BF16.
    bf16_pairs: Option<pairs::PackedConv3x3>,
    /// The Winograd-transformed weight in each layout, made on first use (a convolution
    /// runs in one of them only).
    winograd: OnceLock<winograd::Filters>,
    winograd_nhwc: OnceLock<winograd_nhwc::Filters>,
}

impl Conv {
    /// Panics unless `weight` is `[out, in, k, k]` and `bias` (if any) `[out]`. Runs at the
    /// detected level until [`Conv::set_isa`].
    pub fn new(spec: ConvSpec, weight: Vec<f32>, bias: Option<Vec<f32>>) -> Self {
        assert_eq!(weight.len(), spec.weight_shape().iter().product::<usize>(), "conv weight size for {spec:?}");
        assert!(bias.as_ref().is_none_or(|b| b.len() == spec.out_channels), "conv bias size for {spec:?}");
        Self {
            spec,
            weight,
            bias,
            isa: Isa::detected(),
            bf16: false,
            #[cfg(amx)]
            amx_bf16: None,
            bf16_pairs: None,
            winograd: OnceLock::new(),
            winograd_nhwc: OnceLock::new(),
        }
    }

    /// Runs at `isa`; in bf16, repacks the weight for the new level's bf16 dot product (a level
    /// without one drops bf16: the callers check [`Isa::bf16_dot`] first).
    pub fn set_isa(&mut self, isa: Isa) {
        self.isa = isa;
        self.bf16 &= isa.bf16_dot().is_some();
        self.pack_bf16();
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// With `bf16` (a level with a bf16 dot product, [`Isa::bf16_dot`]), packs the weight for
    /// the level's bf16 kernel of [`Conv::forward_channels_last`] where it takes this
    /// convolution (stride-1 3×3; AMX: input channels a multiple of 32; AVX512-BF16: outputs a
    /// multiple of 16); without, drops the packed copy.
    pub fn set_bf16(&mut self, bf16: bool) {
        assert!(!bf16 || self.isa.bf16_dot().is_some(), "bf16 needs a bf16 dot product, which {} lacks", self.isa);
        self.bf16 = bf16;
        self.pack_bf16();
    }

    /// The bf16 packed copy for the level's bf16 dot product, or none in f32.
    fn pack_bf16(&mut self) {
        let path = self.isa.bf16_dot().filter(|_| self.bf16);
        let (s, three) = (self.spec, self.is_winograd_3x3());
        #[cfg(amx)]
        {
            let takes = three && amx::PackedConv3x3::takes(s.in_channels, s.out_channels);
            self.amx_bf16 = (path == Some(crate::isa::Bf16Dot::Amx) && takes)
                .then(|| amx::PackedConv3x3::new(&self.weight, s.in_channels, s.out_channels));
        }
        let pair_dot = path.and_then(pairs::kernel).is_some();
        self.bf16_pairs = (pair_dot && three)
            .then(|| pairs::PackedConv3x3::new(&self.weight, s.in_channels, s.out_channels))
            .flatten();
    }

    /// The bias, or zeros.
    fn bias_or_zeros(&self) -> std::borrow::Cow<'_, [f32]> {
        match &self.bias {
            Some(b) => std::borrow::Cow::Borrowed(b),
            None => std::borrow::Cow::Owned(vec![0.0; self.spec.out_channels]),
        }
    }

    pub fn spec(&self) -> ConvSpec {
        self.spec
    }

    /// The PyTorch-layout weight and bias.
    pub fn weights(&self) -> (&[f32], Option<&[f32]>) {
        (&self.weight, self.bias.as_deref())
    }

    /// `[batch, cin, h, w]`; returns `[batch, cout, oh, ow]` and (oh, ow). The stride-1 3×3
    /// ones run as Winograd at the levels that have it where they have enough outputs.
    pub fn forward_batch(&self, x: &[f32], batch: usize, h: usize, w: usize) -> (Vec<f32>, usize, usize) {
        let s = self.spec;
        if s.is_same() {
            let mut out = buffers::zeros(batch * s.out_channels * h * w);
            self.forward_same_into(x, batch, h, w, false, &mut out);
            (out, h, w)
        } else {
            let (oh, ow) = (
                conv_output_size(h, s.kernel, s.stride, s.padding),
                conv_output_size(w, s.kernel, s.stride, s.padding),
            );
            let shape = s.shape(batch, h, w);
            (conv2d_strided(self.isa, x, &self.weight, self.bias.as_deref(), shape, s.stride, s.padding), oh, ow)
        }
    }

    /// A stride-1 "same" convolution of `[batch, cin, h, w]` into a caller's buffer `out`
    /// (`[batch, cout, h, w]`, every value overwritten), each output clamped at zero as it is
    /// written where `relu`: the same values as [`Self::forward_batch`] and a separate ReLU pass,
    /// without that pass or a fresh buffer.
    pub fn forward_same_into(&self, x: &[f32], batch: usize, h: usize, w: usize, relu: bool, out: &mut [f32]) {
        let s = self.spec;
        assert!(s.is_same(), "forward_same_into: stride-1, same-padded convolutions only");
        match self.winograd_filters() {
            Some(filters) => {
                let kernel = self.winograd_pair_kernel();
                winograd::conv2d_same_into(kernel, x, filters, self.bias.as_deref(), batch, h, w, relu, out)
            }
            None => conv2d_same_into(self.isa, x, &self.weight, self.bias.as_deref(), s.shape(batch, h, w), relu, out),
        }
    }

    /// The convolution over channels-last images `[batch, h, w, cin]` into `out`
    /// (`[batch, h, w, cout]`); stride-1, same-padded convolutions only.
    pub fn forward_channels_last(&self, x: &[f32], batch: usize, h: usize, w: usize, out: &mut [f32]) {
        let s = self.spec;
        assert!(s.is_same(), "channels-last convolutions are stride-1 and same-padded");
        #[cfg(amx)]
        if let Some(packed) = &self.amx_bf16 {
            return amx::conv3x3_channels_last(packed, &self.bias_or_zeros(), x, batch, h, w, out);
        }
        if let Some(packed) = &self.bf16_pairs {
            let kernel =
                self.isa.bf16_dot().and_then(pairs::kernel).expect("bf16 pairs packed for a level with a kernel");
            return kernel(packed, &self.bias_or_zeros(), x, batch, h, w, out);
        }
        if let Some((kernel, filters)) = self.winograd_nhwc() {
            let zeros = vec![0.0; s.out_channels];
            let bias = self.bias.as_deref().unwrap_or(&zeros);
            return kernel(x, filters, bias, batch, h, w, out);
        }
        conv2d_same_nhwc(self.isa, x, &self.weight, self.bias.as_deref(), s.shape(batch, h, w), out);
    }

    fn is_winograd_3x3(&self) -> bool {
        self.spec.is_same() && self.spec.kernel == 3
    }

    /// The Winograd-transformed weight (NCHW kernel), where this level and shape take that
    /// path: 3×3 "same" at a level with a Winograd kernel ([`winograd::pair_kernel`]) with at
    /// least `WINOGRAD_MIN_OUTPUTS` outputs.
    pub(crate) fn winograd_filters(&self) -> Option<&winograd::Filters> {
        let s = self.spec;
        let takes = self.is_winograd_3x3() && s.out_channels >= WINOGRAD_MIN_OUTPUTS;
        let takes = takes && winograd::pair_kernel(self.isa).is_some();
        takes.then(|| self.winograd.get_or_init(|| winograd::Filters::new(&self.weight, s.in_channels, s.out_channels)))
    }

    /// The Winograd row-pair kernel of this level (with [`Conv::winograd_filters`]).
    pub(crate) fn winograd_pair_kernel(&self) -> winograd::PairFn {
        winograd::pair_kernel(self.isa).expect("Winograd at a level without its kernel")
    }

    /// The channels-last Winograd kernel of this level and its transformed weight, where that
    /// kernel takes this convolution's channels ([`winograd_nhwc::kernel`]).
    fn winograd_nhwc(&self) -> Option<(winograd_nhwc::ConvFn, &winograd_nhwc::Filters)> {
        let s = self.spec;
        let kernel =
            winograd_nhwc::kernel(self.isa, s.in_channels, s.out_channels).filter(|_| self.is_winograd_3x3())?;
        let filters =
            self.winograd_nhwc.get_or_init(|| winograd_nhwc::Filters::new(&self.weight, s.in_channels, s.out_channels));
        Some((kernel, filters))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::{reference, reference_strided};
    use crate::testing::noise;

    /// Every path a layer takes at every level, both layouts, against the naive twin.
    #[test]
    fn layers_match_the_naive_reference_at_every_level() {
        // (cin, cout, k, stride, h, w): Winograd-sized (≥ 8 outputs, 16-multiple inputs for the
        // channels-last kernel at x86 levels, 4-multiple inputs and 16-multiple outputs at
        // neon), too few outputs, 1×1, strided, tiny and odd sizes.
        let cases = [
            (16, 16, 3, 1, 9, 13),
            (3, 4, 3, 1, 5, 7),
            (32, 8, 1, 1, 3, 5),
            (5, 6, 3, 2, 9, 11),
            (16, 32, 3, 1, 1, 1),
            (16, 64, 3, 1, 3, 5),
            (4, 16, 3, 1, 2, 3),
        ];
        for (seed, (cin, cout, k, stride, h, w)) in cases.into_iter().enumerate() {
            let seed = seed as u64 * 10;
            let spec = ConvSpec::new(cin, cout, k).stride(stride);
            let (weight, bias) = (noise(cout * cin * k * k, seed), noise(cout, seed + 1));
            let x = noise(2 * cin * h * w, seed + 2);
            let s = spec.shape(2, h, w);
            let want = reference_strided(&x, &weight, Some(&bias), s, stride, k / 2);
            for isa in Isa::available() {
                let mut conv = Conv::new(spec, weight.clone(), Some(bias.clone()));
                conv.set_isa(isa);
                let (got, _, _) = conv.forward_batch(&x, 2, h, w);
                let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs() / (1.0 + w.abs())).fold(0f32, f32::max);
                assert!(got.len() == want.len() && worst < 1e-5, "{isa} {spec:?} {h}x{w}: {worst}");
                if spec.is_same() {
                    let mut into = vec![f32::NAN; want.len()];
                    for relu in [false, true] {
                        conv.forward_same_into(&x, 2, h, w, relu, &mut into);
                        let clamped = |g: f32| if relu { g.max(0.0) } else { g };
                        let same = into.iter().zip(&got).all(|(i, &g)| i.to_bits() == clamped(g).to_bits());
                        assert!(
                            same,
                            "{isa} {spec:?} {h}x{w}: forward_same_into relu={relu} differs from forward_batch"
                        );
                    }
                    let hw = h * w;
                    let nhwc = |v: &[f32], c: usize| -> Vec<f32> {
                        (0..2 * hw * c).map(|i| v[((i / (hw * c)) * c + i % c) * hw + (i / c) % hw]).collect()
                    };
                    let mut out = vec![0f32; 2 * hw * cout];
                    conv.forward_channels_last(&nhwc(&x, cin), 2, h, w, &mut out);
                    let want = nhwc(&reference(&x, &weight, Some(&bias), s), cout);
                    let worst =
                        out.iter().zip(&want).map(|(g, w)| (g - w).abs() / (1.0 + w.abs())).fold(0f32, f32::max);
                    assert!(worst < 1e-5, "{isa} channels-last {spec:?} {h}x{w}: {worst}");
                }
            }
        }
    }
}
