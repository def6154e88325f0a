//! Relative sine position encoding.
//!
//! Follows `module/pos_encoder.py`: one row per relative distance, `row k = enc(n−1−k)` for
//! k = 0 … 2n−2, with DETR-style frequencies `10000^(2⌊i/2⌋/C)` and sin on even / cos on odd
//! channels. The table depends only on the size: it is the native engine's host table (f64,
//! rounded once), uploaded to the device.

use burn::tensor::{Device, Tensor};

use super::load::tensor;
pub use crate::model::position_encoding::{context_encoding_width, relative_sine_encoding};

/// The encodings of one forward pass, `[2n−1, C]` each; `*_flipped` reversed along rows, for
/// the right-image updates of the cross-attention.
#[derive(Debug, Clone)]
pub struct Encodings {
    pub x: Tensor<2>,
    pub x_flipped: Tensor<2>,
    pub y: Tensor<2>,
    pub x_context: Tensor<2>,
    pub x_context_flipped: Tensor<2>,
}

impl Encodings {
    /// For 1/4-resolution features of `h4 × w4` with `channels` channels. Also returns the host
    /// tables (x, y, context x) for traces.
    pub fn new(h4: usize, w4: usize, channels: usize, device: &Device) -> (Self, [Vec<f32>; 3]) {
        let wc = context_encoding_width(w4);
        let (x, y, xc) = (
            relative_sine_encoding(w4, channels),
            relative_sine_encoding(h4, channels),
            relative_sine_encoding(wc, channels),
        );
        let t = |v: &[f32], n: usize| tensor(v.to_vec(), [2 * n - 1, channels], device);
        let enc = Self {
            x: t(&x, w4),
            x_flipped: t(&x, w4).flip([0]),
            y: t(&y, h4),
            x_context: t(&xc, wc),
            x_context_flipped: t(&xc, wc).flip([0]),
        };
        (enc, [x, y, xc])
    }
}
