//! The user-facing engine: load weights once, then predict disparity and occlusion for pairs.

use std::path::Path;

use image::DynamicImage;
use rayon::prelude::*;

use crate::backend::Backend;
use crate::error::Result;
use crate::input::{check_pair, crop, padded_size, NormalizedImage};
use crate::model::{Cstr, RawOutput, Trace};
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
}

/// A loaded CSTR model on one backend.
#[derive(Debug, Clone)]
pub struct Model {
    net: Cstr,
    backend: Backend,
}

impl Model {
    /// Loads a `.safetensors` file with the official state-dict names.
    pub fn load(path: impl AsRef<Path>, backend: Backend) -> Result<Self> {
        let dict = StateDict::from_safetensors_file(path.as_ref())?;
        Self::from_state_dict(&dict, backend)
    }

    pub fn from_state_dict(dict: &StateDict, backend: Backend) -> Result<Self> {
        Ok(Self {
            net: Cstr::from_state_dict(dict, &backend.device())?,
            backend,
        })
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub fn num_layers(&self) -> usize {
        self.net.config().num_attn_layers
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
        }
        // Pairs run one after another: each forward pass already uses every thread.
        pairs.iter().map(|(l, r)| self.run(l, r, None)).collect()
    }

    /// Like [`Model::predict_batch`], but runs pairs concurrently (useful for many small images).
    pub fn predict_batch_parallel(&self, pairs: &[(NormalizedImage, NormalizedImage)]) -> Result<Vec<Prediction>> {
        pairs.par_iter().map(|(l, r)| self.run(l, r, None)).collect()
    }

    fn run(&self, left: &NormalizedImage, right: &NormalizedImage, trace: Option<&mut Trace>) -> Result<Prediction> {
        check_pair(left, right)?;
        let (h, w) = (left.height, left.width);
        let (ph, pw) = padded_size(h, w);
        let (left_p, right_p) = (left.pad_to(ph, pw), right.pad_to(ph, pw));
        let out = self.net.forward(&left_p.data, &right_p.data, ph, pw, trace);
        Ok(crop_prediction(out, ph, pw, h, w))
    }
}

fn crop_prediction(out: RawOutput, ph: usize, pw: usize, h: usize, w: usize) -> Prediction {
    let (lh, lw) = (h.div_ceil(4), w.div_ceil(4));
    let cropped = (ph, pw) != (h, w);
    let full = |v: Vec<f32>| if cropped { crop(&v, pw, h, w) } else { v };
    Prediction {
        width: w,
        height: h,
        disparity: full(out.disparity),
        occlusion: full(out.occlusion),
        disparity_low_res: if cropped { crop(&out.disparity_low_res, out.low_res_w, lh, lw) } else { out.disparity_low_res },
        low_res_width: lw,
        low_res_height: lh,
    }
}
