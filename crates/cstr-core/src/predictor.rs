//! The user-facing engine: load weights once, then predict disparity and occlusion for pairs.

use std::path::Path;

#[cfg(feature = "burn")]
use burn::tensor::Device;
use cstr_kernels::{Isa, Level};
use image::DynamicImage;

use crate::backend::Backend;
#[cfg(feature = "burn")]
use crate::burn_engine::{self, ops::CustomOps};
use crate::error::{Error, Result};
use crate::input::{NormalizedImage, check_pair, crop, padded_size};
use crate::model::{Cstr, RawOutput, Trace};
use crate::precision::{BF16_DOT_NEEDS, Precision};
use crate::weights::StateDict;

/// What the model predicts for one pair, at the input's size.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    pub width: usize,
    pub height: usize,
    /// `[height, width]` row-major, in pixels of the input.
    pub disparity: Vec<f32>,
    /// `[height, width]`, probability that the left pixel is occluded in the right image.
    pub occlusion: Vec<f32>,
    /// `[low_res_height, low_res_width]`, the raw (pre-upsampling) disparity, already ×4.
    pub disparity_low_res: Vec<f32>,
    pub low_res_width: usize,
    pub low_res_height: usize,
    /// The engine that computed it: [`Backend::Native`] for the host kernels, else the burn
    /// backend whose device ran the burn engine.
    pub engine: Backend,
}

/// The network a [`Model`] runs: the native engine's or the burn engine's on a burn device
/// (in builds with the `burn` feature).
#[derive(Debug, Clone)]
enum Engine {
    Native(Box<Cstr>),
    #[cfg(feature = "burn")]
    Burn(Box<burn_engine::Cstr>, Device),
}

impl Engine {
    #[cfg(feature = "burn")]
    fn new(dict: &StateDict, backend: Backend, isa: Isa) -> Result<Self> {
        Ok(match backend.burn_device()? {
            None => Engine::Native(Box::new(Cstr::from_state_dict(dict, isa)?)),
            Some(device) => {
                // The custom operations run the host kernels at the model's level on a CPU device.
                let net = burn_engine::Cstr::from_state_dict(dict, &device)?.with_custom_ops(CustomOps::Host(isa));
                Engine::Burn(Box::new(net), device)
            }
        })
    }

    /// The native engine: a build without the `burn` feature refuses every other backend.
    #[cfg(not(feature = "burn"))]
    fn new(dict: &StateDict, backend: Backend, isa: Isa) -> Result<Self> {
        backend.check_built()?;
        Ok(Engine::Native(Box::new(Cstr::from_state_dict(dict, isa)?)))
    }
}

/// A loaded CSTR model on one backend.
#[derive(Debug, Clone)]
pub struct Model {
    engine: Engine,
    backend: Backend,
    precision: Precision,
    max_memory: Option<u64>,
    random_weights: Option<String>,
}

/// Fixed part of the peak memory: weights, code, per-thread scratch.
const BASE_BYTES: u64 = 128 << 20;
/// Peak bytes per pixel of the (padded) input: the 1/4-resolution transformer features (four
/// `[2, h/4, w/4, 128]` buffers at the fusion step) and the 16-channel full-resolution
/// context-adjustment planes. Fitted, rounded up, to the peak RSS with 6 layers on flex and 2
/// threads: 63 MiB at 136×212 and up to 260 MiB at 375×1242 (`cstr-cli predict`; it varies by
/// ~10 % between sessions), 97 MiB at 188×621 and 1847 MiB at 1988×2964
/// (`examples/time_forward`).
const BYTES_PER_PIXEL: u64 = 320;

/// Estimated peak memory of one forward pass on an `h × w` pair.
pub fn estimate_peak_bytes(h: usize, w: usize) -> u64 {
    let (ph, pw) = padded_size(h, w);
    BASE_BYTES + BYTES_PER_PIXEL * (ph as u64) * (pw as u64)
}

impl Model {
    /// Loads a `.safetensors` file with the official state-dict names. The kernels run at the
    /// highest instruction-set level this CPU has, capped by `CSTR_ISA` (see [`Model::with_isa`]).
    /// An error naming the missing cargo feature where this build lacks `backend`
    /// ([`Backend::is_built`]).
    pub fn load(path: impl AsRef<Path>, backend: Backend) -> Result<Self> {
        backend.check_built()?;
        #[cfg(feature = "burn")]
        if backend.is_burn() {
            // The burn engine reads weights through burn-store.
            return Self::from_state_dict(&burn_engine::load::read_safetensors(path.as_ref())?, backend);
        }
        Self::from_state_dict(&StateDict::from_safetensors_file(path.as_ref())?, backend)
    }

    pub fn from_state_dict(dict: &StateDict, backend: Backend) -> Result<Self> {
        // A misspelt or unavailable CSTR_ISA is an error on every engine, not only where it is read.
        let isa = Isa::from_env()?;
        let engine = Engine::new(dict, backend, isa)?;
        let random_weights = dict.random_weights().map(str::to_owned);
        Ok(Self { engine, backend, precision: Precision::F32, max_memory: None, random_weights })
    }

    /// Runs the forward pass in `precision` (f32 on loading). An error, and no change, where
    /// this machine cannot run it.
    pub fn with_precision(mut self, precision: Precision) -> Result<Self> {
        if precision != Precision::F32 && self.backend.is_burn() {
            return Err(Error::InvalidInput(format!(
                "{precision} precision runs on the native engine only (its bf16 kernels); the {} backend runs f32",
                self.backend
            )));
        }
        if !precision.is_supported() {
            return Err(Error::UnsupportedPrecision { precision: precision.name(), needs: BF16_DOT_NEEDS });
        }
        if let Some(net) = self.native_mut() {
            if !precision.runs_at(net.isa()) {
                return Err(Error::UnsupportedPrecision {
                    precision: precision.name(),
                    needs: "an instruction-set level with a bf16 dot product (amx, avx512 with AVX512-BF16, or \
                            neon with FEAT_BF16), not the one in use (see --isa / CSTR_ISA)",
                });
            }
            net.set_precision(precision);
        }
        self.precision = precision;
        Ok(self)
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The random-weights marker of the weights' file ([`crate::weights::RANDOM_WEIGHTS_KEY`]):
    /// `Some` means the outputs check the pipeline and are not depth. Callers warn with it.
    pub fn random_weights(&self) -> Option<&str> {
        self.random_weights.as_deref()
    }

    /// Runs the host kernels at instruction-set `level` (for this model only, as `CSTR_ISA`
    /// caps it for all): the native engine's, or the burn engine's custom operations on a CPU
    /// device. An error, and no change, where this CPU lacks the level (naming what is missing),
    /// where bf16 precision is set and `level` has no bf16 dot product, or on a burn device that runs no
    /// host kernels (wgpu).
    pub fn with_isa(mut self, level: Level) -> Result<Self> {
        let isa = Isa::new(level)?;
        // A burn engine runs f32 only (see `with_precision`), which runs at every level.
        if !self.precision.runs_at(isa) {
            return Err(Error::UnsupportedPrecision {
                precision: self.precision.name(),
                needs: "a level with a bf16 dot product (amx, avx512 with AVX512-BF16, or neon with FEAT_BF16)",
            });
        }
        match &mut self.engine {
            Engine::Native(net) => net.set_isa(isa),
            #[cfg(feature = "burn")]
            Engine::Burn(net, _) => {
                if !matches!(net.custom_ops(), CustomOps::Host(_)) {
                    return Err(Error::InvalidInput(format!(
                        "an instruction-set level selects the host kernels; this {} model runs burn ops only",
                        self.backend
                    )));
                }
                net.set_custom_ops(CustomOps::Host(isa));
            }
        }
        Ok(self)
    }

    /// Where the burn engine's custom operations run ([`burn_engine::ops`]):
    /// [`CustomOps::BurnOps`] keeps every step in burn operations (what every non-CPU device
    /// runs), [`CustomOps::Host`] runs the fused host kernels on a CPU device (the default
    /// there). An error on the native engine, which has no burn operations.
    #[cfg(feature = "burn")]
    pub fn with_custom_ops(mut self, ops: CustomOps) -> Result<Self> {
        match &mut self.engine {
            // An `Isa` value exists only where this CPU has its level; the burn engine runs f32.
            Engine::Burn(net, _) => net.set_custom_ops(ops),
            Engine::Native(_) => {
                return Err(Error::InvalidInput(
                    "custom operations belong to the burn engine, not the native one".into(),
                ));
            }
        }
        Ok(self)
    }

    /// The native engine's network; `None` on a burn engine.
    fn native_mut(&mut self) -> Option<&mut Cstr> {
        match &mut self.engine {
            Engine::Native(net) => Some(net),
            #[cfg(feature = "burn")]
            Engine::Burn(..) => None,
        }
    }

    /// The instruction-set level the host kernels run at: the native engine's, or the burn
    /// engine's custom operations' on a CPU device; `None` on a burn device that runs none.
    pub fn isa(&self) -> Option<Isa> {
        match &self.engine {
            Engine::Native(net) => Some(net.isa()),
            #[cfg(feature = "burn")]
            Engine::Burn(net, _) => match net.custom_ops() {
                CustomOps::Host(isa) => Some(isa),
                CustomOps::BurnOps => None,
            },
        }
    }

    /// Refuses inputs whose estimated peak memory ([`estimate_peak_bytes`]) is over `bytes`,
    /// before any work starts. `None` removes the limit.
    /// On the burn engine the limit also sizes the chunks of rows and bands it computes at once
    /// (`burn_engine::chunk_budget_for_limit`).
    pub fn with_max_memory(mut self, bytes: Option<u64>) -> Self {
        self.max_memory = bytes;
        #[cfg(feature = "burn")]
        if let Engine::Burn(net, device) = self.engine {
            let net = net.with_chunk_budget(burn_engine::chunk_budget_for_limit(bytes));
            self.engine = Engine::Burn(Box::new(net), device);
        }
        self
    }

    pub fn max_memory(&self) -> Option<u64> {
        self.max_memory
    }

    /// Estimated peak memory of one forward pass on an `h × w` pair on this model's engine.
    pub fn estimate_peak_bytes(&self, h: usize, w: usize) -> u64 {
        match &self.engine {
            Engine::Native(_) => estimate_peak_bytes(h, w),
            #[cfg(feature = "burn")]
            Engine::Burn(net, _) => {
                let (ph, pw) = padded_size(h, w);
                burn_engine::estimate_peak_bytes(ph, pw, net.chunk_budget())
            }
        }
    }

    fn check_memory(&self, h: usize, w: usize) -> Result<()> {
        let needed = self.estimate_peak_bytes(h, w);
        match self.max_memory {
            Some(limit) if needed > limit => Err(Error::OverMemoryLimit {
                width: w,
                height: h,
                needed_mb: needed.div_ceil(1 << 20),
                limit_mb: limit >> 20,
            }),
            _ => Ok(()),
        }
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub fn num_layers(&self) -> usize {
        match &self.engine {
            Engine::Native(net) => net.config().num_attn_layers,
            #[cfg(feature = "burn")]
            Engine::Burn(net, _) => net.num_layers(),
        }
    }

    /// Predicts one pair of decoded images (any colour type or depth; see
    /// [`NormalizedImage::from_image`]).
    pub fn predict(&self, left: &DynamicImage, right: &DynamicImage) -> Result<Prediction> {
        self.predict_normalized(&NormalizedImage::from_image(left), &NormalizedImage::from_image(right))
    }

    /// Predicts one pair of already normalised images.
    pub fn predict_normalized(&self, left: &NormalizedImage, right: &NormalizedImage) -> Result<Prediction> {
        self.run(left, right, None)
    }

    /// Predicts one pair and records every intermediate stage (for parity checks).
    pub fn trace_normalized(&self, left: &NormalizedImage, right: &NormalizedImage) -> Result<(Prediction, Trace)> {
        let mut trace = Trace::default();
        let prediction = self.run(left, right, Some(&mut trace))?;
        Ok((prediction, trace))
    }

    /// Predicts several pairs; each result is the one the pair would get alone.
    pub fn predict_batch(&self, pairs: &[(NormalizedImage, NormalizedImage)]) -> Result<Vec<Prediction>> {
        for (l, r) in pairs {
            check_pair(l, r)?;
            self.check_memory(l.height, l.width)?;
        }
        // Pairs run one after another: each forward pass already uses every thread.
        pairs.iter().map(|(l, r)| self.run(l, r, None)).collect()
    }

    fn run(&self, left: &NormalizedImage, right: &NormalizedImage, trace: Option<&mut Trace>) -> Result<Prediction> {
        check_pair(left, right)?;
        let (h, w) = (left.height, left.width);
        self.check_memory(h, w)?;
        let (ph, pw) = padded_size(h, w);
        let (left_p, right_p) = (left.pad_to(ph, pw), right.pad_to(ph, pw));
        let out = match &self.engine {
            Engine::Native(net) => net.forward(&left_p.data, &right_p.data, ph, pw, trace),
            #[cfg(feature = "burn")]
            Engine::Burn(net, device) => {
                let image = |img: NormalizedImage| burn_engine::load::tensor(img.data, [1, 3, ph, pw], device);
                let out = net.forward_pair(image(left_p), image(right_p), trace);
                let [_, low_res_h, low_res_w] = out.disparity_low_res.dims();
                RawOutput {
                    disparity: burn_engine::load::to_vec(out.disparity),
                    occlusion: burn_engine::load::to_vec(out.occlusion),
                    disparity_low_res: burn_engine::load::to_vec(out.disparity_low_res),
                    low_res_h,
                    low_res_w,
                }
            }
        };
        let engine = match self.engine {
            Engine::Native(_) => Backend::Native,
            #[cfg(feature = "burn")]
            Engine::Burn(..) => self.backend,
        };
        Ok(crop_prediction(out, ph, pw, h, w, engine))
    }
}

fn crop_prediction(out: RawOutput, ph: usize, pw: usize, h: usize, w: usize, engine: Backend) -> Prediction {
    let (lh, lw) = (h.div_ceil(4), w.div_ceil(4));
    let cropped = (ph, pw) != (h, w);
    let full = |v: Vec<f32>| if cropped { crop(&v, pw, h, w) } else { v };
    Prediction {
        width: w,
        height: h,
        disparity: full(out.disparity),
        occlusion: full(out.occlusion),
        disparity_low_res: if cropped {
            crop(&out.disparity_low_res, out.low_res_w, lh, lw)
        } else {
            out.disparity_low_res
        },
        low_res_width: lw,
        low_res_height: lh,
        engine,
    }
}
