//! The dual-path transformer: axial self-attention layers, cross-attention layers and the
//! path-fusion convolutions.
//!
//! Follows `module/transformer.py` of the official CSTR code. Features are held channels-last,
//! `[2, h, w, C]` with the left image at index 0 and the right at 1. Per layer:
//! - self: one LayerNorm, column attention (sequence = height, all columns of both images
//!   batched), then row attention on its output, then one residual add — for the main path
//!   (`norm1`, `self_attn2`, `self_attn1`) and the context path (`norm2`, `self_attn4`,
//!   `self_attn3`);
//! - cross: right ← right + attn(norm(right), norm(left)) with the flipped encoding, then
//!   left ← left + attn(norm(left), norm(new right)). The context path does the same with
//!   `cross_attn1`/`norm2`, except that its left update reads the context right features
//!   *before* their update (official quirk). Then `merge`: the context features linearly
//!   resized to the main width, put before the main ones on channels, 1×1 conv then 3×3 conv
//!   over the `2h × w` plane of left rows then right rows. That output replaces the main path;
//!   the context path carries on from its self-attention output.
//! - last layer: only the main path up to the masked left-update logits, which are all the
//!   regression head uses (the official code also computes a fusion, a context cross-attention
//!   and an attention output there, and drops them).

use burn::tensor::{Device, Tensor};

use super::attention::{Mask, MultiheadAttentionRelative};
use super::blocks::{linear_interpolation_matrix, tensor, Conv2d, ConvSpec, LayerNorm};
use crate::error::Result;
use crate::weights::WeightTaker;

/// The position encodings of one forward pass, `[rows, C]` each; `*_flipped` reversed along rows
/// for the right-image update.
#[derive(Debug, Clone)]
pub struct Encodings {
    pub x: Tensor<2>,
    pub x_flipped: Tensor<2>,
    pub y: Tensor<2>,
    pub x_context: Tensor<2>,
    pub x_context_flipped: Tensor<2>,
}

/// Left (`[h, w, C]`) and right halves of a `[2, h, w, C]` feature tensor.
fn split_pair(feat: Tensor<4>) -> (Tensor<3>, Tensor<3>) {
    let [_, h, w, c] = feat.dims();
    let left = feat.clone().narrow(0, 0, 1).reshape([h, w, c]);
    let right = feat.narrow(0, 1, 1).reshape([h, w, c]);
    (left, right)
}

fn join_pair(left: Tensor<3>, right: Tensor<3>) -> Tensor<4> {
    Tensor::stack(vec![left, right], 0)
}

#[derive(Debug, Clone)]
pub struct TransformerSelfAttnLayer {
    self_attn1: MultiheadAttentionRelative,
    self_attn2: MultiheadAttentionRelative,
    self_attn3: MultiheadAttentionRelative,
    self_attn4: MultiheadAttentionRelative,
    norm1: LayerNorm,
    norm2: LayerNorm,
}

/// Column attention, then row attention on its output. `x`: `[n, h, w, C]`.
fn axial_attention(
    x: Tensor<4>,
    column: &MultiheadAttentionRelative,
    row: &MultiheadAttentionRelative,
    pos_x: Tensor<2>,
    pos_y: Tensor<2>,
) -> Tensor<4> {
    let [n, h, w, c] = x.dims();
    // [n, h, w, C] → [n·w, h, C]: one sequence per column
    let cols = x.swap_dims(1, 2).reshape([n * w, h, c]);
    let cols = column.forward(cols.clone(), cols, pos_y);
    // back to [n, h, w, C], then [n·h, w, C]: one sequence per row
    let rows = cols.reshape([n, w, h, c]).swap_dims(1, 2).reshape([n * h, w, c]);
    row.forward(rows.clone(), rows, pos_x).reshape([n, h, w, c])
}

impl TransformerSelfAttnLayer {
    fn load(w: &mut WeightTaker, p: &str, dim: usize, heads: usize, device: &Device) -> Result<Self> {
        let mut attn = |i: usize| MultiheadAttentionRelative::load(w, &format!("{p}.self_attn{i}"), dim, heads, device);
        let (self_attn1, self_attn2, self_attn3, self_attn4) = (attn(1)?, attn(2)?, attn(3)?, attn(4)?);
        Ok(Self {
            self_attn1,
            self_attn2,
            self_attn3,
            self_attn4,
            norm1: LayerNorm::load(w, &format!("{p}.norm1"), dim, device)?,
            norm2: LayerNorm::load(w, &format!("{p}.norm2"), dim, device)?,
        })
    }

    fn forward_main(&self, feat: Tensor<4>, enc: &Encodings) -> Tensor<4> {
        let update = axial_attention(self.norm1.forward(feat.clone()), &self.self_attn2, &self.self_attn1, enc.x.clone(), enc.y.clone());
        feat + update
    }

    fn forward_context(&self, ctx: Tensor<4>, enc: &Encodings) -> Tensor<4> {
        let update = axial_attention(
            self.norm2.forward(ctx.clone()),
            &self.self_attn4,
            &self.self_attn3,
            enc.x_context.clone(),
            enc.y.clone(),
        );
        ctx + update
    }
}

#[derive(Debug, Clone)]
pub struct TransformerCrossAttnLayer {
    cross_attn: MultiheadAttentionRelative,
    cross_attn1: MultiheadAttentionRelative,
    norm1: LayerNorm,
    norm2: LayerNorm,
    /// `merge.0` (1×1, 256→128) and `merge.1` (3×3, 128→128), both with bias, no activation.
    merge: [Conv2d; 2],
}

impl TransformerCrossAttnLayer {
    fn load(w: &mut WeightTaker, p: &str, dim: usize, heads: usize, device: &Device) -> Result<Self> {
        Ok(Self {
            cross_attn: MultiheadAttentionRelative::load(w, &format!("{p}.cross_attn"), dim, heads, device)?,
            cross_attn1: MultiheadAttentionRelative::load(w, &format!("{p}.cross_attn1"), dim, heads, device)?,
            norm1: LayerNorm::load(w, &format!("{p}.norm1"), dim, device)?,
            norm2: LayerNorm::load(w, &format!("{p}.norm2"), dim, device)?,
            merge: [
                Conv2d::load(w, &format!("{p}.merge.0"), ConvSpec::new(2 * dim, dim, 1), true, device)?,
                Conv2d::load(w, &format!("{p}.merge.1"), ConvSpec::new(dim, dim, 3), true, device)?,
            ],
        })
    }

    /// The right update of the main path: returns (normalised left, updated right).
    fn update_right(&self, feat: Tensor<4>, enc: &Encodings) -> (Tensor<3>, Tensor<3>, Tensor<3>) {
        let (left, right) = split_pair(feat);
        let left_n = self.norm1.forward(left.clone());
        let right_n = self.norm1.forward(right.clone());
        let right = right + self.cross_attn.forward(right_n, left_n.clone(), enc.x_flipped.clone());
        (left, left_n, right)
    }

    fn forward(&self, feat: Tensor<4>, ctx: Tensor<4>, enc: &Encodings) -> Tensor<4> {
        let (left, left_n, right) = self.update_right(feat, enc);
        let left = left + self.cross_attn.forward(left_n, self.norm1.forward(right.clone()), enc.x.clone());

        let (ctx_left, ctx_right) = split_pair(ctx);
        let ctx_left_n = self.norm2.forward(ctx_left.clone());
        let ctx_right_n = self.norm2.forward(ctx_right.clone());
        let ctx_right = ctx_right + self.cross_attn1.forward(ctx_right_n.clone(), ctx_left_n.clone(), enc.x_context_flipped.clone());
        // Quirk: the context left update attends to the right features before their update.
        let ctx_left = ctx_left + self.cross_attn1.forward(ctx_left_n, ctx_right_n, enc.x_context.clone());

        self.fuse(join_pair(left, right), join_pair(ctx_left, ctx_right))
    }

    /// The masked left-update logits of the last layer, summed over heads, `[w, w]` per image
    /// row, handed to `per_row(row, logits)`.
    fn forward_last<R: Send>(&self, feat: Tensor<4>, enc: &Encodings, per_row: impl Fn(usize, &[f32]) -> R + Sync) -> Vec<R> {
        let (_, left_n, right) = self.update_right(feat, enc);
        self.cross_attn.map_raw_logits(left_n, self.norm1.forward(right), enc.x.clone(), Mask::FutureKeys, per_row)
    }

    /// `merge` over `[context resized to w, main]` on the `2h × w` plane. Both inputs and the
    /// output are `[2, h, ·, C]`.
    fn fuse(&self, main: Tensor<4>, ctx: Tensor<4>) -> Tensor<4> {
        let [n, h, w, c] = main.dims();
        let wc = ctx.dims()[2];
        let device = main.device();
        // [2, h, w, C] → [C, 2, h, w] → [1, C, 2h, w]
        let main_img = main.permute([3, 0, 1, 2]).reshape([1, c, n * h, w]);
        // [2, h, wc, C] → [C·2h, wc] · [wc, w] → [1, C, 2h, w]
        let resize = tensor(linear_interpolation_matrix(wc, w), [wc, w], &device);
        let ctx_img = ctx.permute([3, 0, 1, 2]).reshape([c * n * h, wc]).matmul(resize).reshape([1, c, n * h, w]);
        let fused = self.merge[1].forward(self.merge[0].forward(Tensor::cat(vec![ctx_img, main_img], 1)));
        // [1, C, 2h, w] → [C, 2, h, w] → [2, h, w, C]
        fused.reshape([c, n, h, w]).permute([1, 2, 3, 0])
    }
}

#[derive(Debug, Clone)]
pub struct Transformer {
    self_attn_layers: Vec<TransformerSelfAttnLayer>,
    cross_attn_layers: Vec<TransformerCrossAttnLayer>,
}

impl Transformer {
    pub fn load(w: &mut WeightTaker, layers: usize, dim: usize, heads: usize, device: &Device) -> Result<Self> {
        let self_attn_layers = (0..layers)
            .map(|i| TransformerSelfAttnLayer::load(w, &format!("transformer.self_attn_layers.{i}"), dim, heads, device))
            .collect::<Result<_>>()?;
        let cross_attn_layers = (0..layers)
            .map(|i| TransformerCrossAttnLayer::load(w, &format!("transformer.cross_attn_layers.{i}"), dim, heads, device))
            .collect::<Result<_>>()?;
        Ok(Self {
            self_attn_layers,
            cross_attn_layers,
        })
    }

    pub fn num_layers(&self) -> usize {
        self.self_attn_layers.len()
    }

    /// `main`: `[2, C, h, w]`, `context`: `[2, C, h, wc]` (left, right). The last layer's
    /// masked cross-attention logits summed over heads (`[w, w]`, left × right, per image row)
    /// go to `per_row(row, logits)` one row at a time; returns its results in row order.
    pub fn forward<R: Send>(&self, main: Tensor<4>, context: Tensor<4>, enc: &Encodings, per_row: impl Fn(usize, &[f32]) -> R + Sync) -> Vec<R> {
        let mut feat = main.permute([0, 2, 3, 1]);
        let mut ctx = context.permute([0, 2, 3, 1]);
        let last = self.num_layers() - 1;
        for (i, (self_layer, cross_layer)) in self.self_attn_layers.iter().zip(&self.cross_attn_layers).enumerate() {
            feat = self_layer.forward_main(feat, enc);
            if i == last {
                return cross_layer.forward_last(feat, enc, per_row);
            }
            ctx = self_layer.forward_context(ctx, enc);
            feat = cross_layer.forward(feat, ctx.clone(), enc);
        }
        unreachable!("a transformer has at least one layer")
    }
}
