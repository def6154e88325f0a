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
//! - last layer: only the main path up to the inputs of the masked left-update logits, which
//!   are all the regression head uses (the official code also computes a fusion, a context
//!   cross-attention and an attention output there, and drops them). The head asks for those
//!   logits a chunk of rows at a time.

use burn::module::Module;
use burn::nn::LayerNorm;
use burn::nn::conv::Conv2d;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};

use super::attention::MultiheadAttentionRelative;
use super::load::{ConvSpec, conv, layer_norm};
use super::ops::{CustomOps, Mask, PositionProjections};
use super::position_encoding::Encodings;
use crate::error::Result;
use crate::weights::WeightTaker;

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

#[derive(Module, Debug)]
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
    budget: usize,
    ops: CustomOps,
) -> Tensor<4> {
    let [n, h, w, c] = x.dims();
    // [n, h, w, C] → [n·w, h, C]: one sequence per column
    let cols = x.swap_dims(1, 2).reshape([n * w, h, c]);
    let cols = column.forward(cols.clone(), cols, pos_y, budget, ops);
    // back to [n, h, w, C], then [n·h, w, C]: one sequence per row
    let rows = cols.reshape([n, w, h, c]).swap_dims(1, 2).reshape([n * h, w, c]);
    row.forward(rows.clone(), rows, pos_x, budget, ops).reshape([n, h, w, c])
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
            norm1: layer_norm(w, &format!("{p}.norm1"), dim, device)?,
            norm2: layer_norm(w, &format!("{p}.norm2"), dim, device)?,
        })
    }

    fn forward_main(&self, feat: Tensor<4>, enc: &Encodings, budget: usize, ops: CustomOps) -> Tensor<4> {
        let normed = self.norm1.forward(feat.clone());
        feat + axial_attention(normed, &self.self_attn2, &self.self_attn1, enc.x.clone(), enc.y.clone(), budget, ops)
    }

    fn forward_context(&self, ctx: Tensor<4>, enc: &Encodings, budget: usize, ops: CustomOps) -> Tensor<4> {
        let normed = self.norm2.forward(ctx.clone());
        ctx + axial_attention(
            normed,
            &self.self_attn4,
            &self.self_attn3,
            enc.x_context.clone(),
            enc.y.clone(),
            budget,
            ops,
        )
    }
}

#[derive(Module, Debug)]
pub struct TransformerCrossAttnLayer {
    cross_attn: MultiheadAttentionRelative,
    cross_attn1: MultiheadAttentionRelative,
    norm1: LayerNorm,
    norm2: LayerNorm,
    /// `merge.0` (1×1, 256→128) and `merge.1` (3×3, 128→128), both with bias, no activation.
    merge: Vec<Conv2d>,
}

/// What the last layer's masked left update needs: the normalised left features (queries) and
/// the normalised updated right features (keys), `[h, w, C]` each.
#[derive(Debug, Clone)]
pub struct LastLayerInputs {
    pub query: Tensor<3>,
    pub kv: Tensor<3>,
}

impl TransformerCrossAttnLayer {
    fn load(w: &mut WeightTaker, p: &str, dim: usize, heads: usize, device: &Device) -> Result<Self> {
        Ok(Self {
            cross_attn: MultiheadAttentionRelative::load(w, &format!("{p}.cross_attn"), dim, heads, device)?,
            cross_attn1: MultiheadAttentionRelative::load(w, &format!("{p}.cross_attn1"), dim, heads, device)?,
            norm1: layer_norm(w, &format!("{p}.norm1"), dim, device)?,
            norm2: layer_norm(w, &format!("{p}.norm2"), dim, device)?,
            merge: vec![
                conv(w, &format!("{p}.merge.0"), ConvSpec::new(2 * dim, dim, 1), true, device)?,
                conv(w, &format!("{p}.merge.1"), ConvSpec::new(dim, dim, 3), true, device)?,
            ],
        })
    }

    /// The right update of the main path: returns (left, normalised left, updated right).
    fn update_right(
        &self,
        feat: Tensor<4>,
        enc: &Encodings,
        budget: usize,
        ops: CustomOps,
    ) -> (Tensor<3>, Tensor<3>, Tensor<3>) {
        let (left, right) = split_pair(feat);
        let left_n = self.norm1.forward(left.clone());
        let right_n = self.norm1.forward(right.clone());
        let right = right + self.cross_attn.forward(right_n, left_n.clone(), enc.x_flipped.clone(), budget, ops);
        (left, left_n, right)
    }

    fn forward(&self, feat: Tensor<4>, ctx: Tensor<4>, enc: &Encodings, budget: usize, ops: CustomOps) -> Tensor<4> {
        let (left, left_n, right) = self.update_right(feat, enc, budget, ops);
        let right_n = self.norm1.forward(right.clone());
        let left = left + self.cross_attn.forward(left_n, right_n, enc.x.clone(), budget, ops);

        let (ctx_left, ctx_right) = split_pair(ctx);
        let ctx_left_n = self.norm2.forward(ctx_left.clone());
        let ctx_right_n = self.norm2.forward(ctx_right.clone());
        let ctx_right = ctx_right
            + self.cross_attn1.forward(
                ctx_right_n.clone(),
                ctx_left_n.clone(),
                enc.x_context_flipped.clone(),
                budget,
                ops,
            );
        // Quirk: the context left update attends to the right features before their update.
        let ctx_left = ctx_left + self.cross_attn1.forward(ctx_left_n, ctx_right_n, enc.x_context.clone(), budget, ops);

        self.fuse(join_pair(left, right), join_pair(ctx_left, ctx_right))
    }

    fn forward_last(&self, feat: Tensor<4>, enc: &Encodings, budget: usize, ops: CustomOps) -> LastLayerInputs {
        let (_, left_n, right) = self.update_right(feat, enc, budget, ops);
        LastLayerInputs { query: left_n, kv: self.norm1.forward(right) }
    }

    /// `merge` over `[context resized to w, main]` on the `2h × w` plane. Both inputs and the
    /// output are `[2, h, ·, C]`.
    fn fuse(&self, main: Tensor<4>, ctx: Tensor<4>) -> Tensor<4> {
        let [n, h, w, c] = main.dims();
        // [2, h, w, C] → [C, 2, h, w] → [1, C, 2h, w]
        let main_img = main.permute([3, 0, 1, 2]).reshape([1, c, n * h, w]);
        let wc = ctx.dims()[2];
        let ctx_img = ctx.permute([3, 0, 1, 2]).reshape([1, c, n * h, wc]);
        // Linear along the width only: the plane keeps its 2h rows.
        let resize =
            InterpolateOptions::new(InterpolateMode::Bilinear).with_align_corners(false).with_output_size([n * h, w]);
        let ctx_img = interpolate(ctx_img, resize);
        let merged = self.merge[0].forward(Tensor::cat(vec![ctx_img, main_img], 1));
        let fused = self.merge[1].forward(merged);
        // [1, C, 2h, w] → [C, 2, h, w] → [2, h, w, C]
        fused.reshape([c, n, h, w]).permute([1, 2, 3, 0])
    }
}

#[derive(Module, Debug)]
pub struct Transformer {
    self_attn_layers: Vec<TransformerSelfAttnLayer>,
    cross_attn_layers: Vec<TransformerCrossAttnLayer>,
}

impl Transformer {
    pub fn load(w: &mut WeightTaker, layers: usize, dim: usize, heads: usize, device: &Device) -> Result<Self> {
        let self_attn_layers = (0..layers)
            .map(|i| {
                TransformerSelfAttnLayer::load(w, &format!("transformer.self_attn_layers.{i}"), dim, heads, device)
            })
            .collect::<Result<_>>()?;
        let cross_attn_layers = (0..layers)
            .map(|i| {
                TransformerCrossAttnLayer::load(w, &format!("transformer.cross_attn_layers.{i}"), dim, heads, device)
            })
            .collect::<Result<_>>()?;
        Ok(Self { self_attn_layers, cross_attn_layers })
    }

    pub fn num_layers(&self) -> usize {
        self.self_attn_layers.len()
    }

    /// `main`: `[2, C, h, w]`, `context`: `[2, C, h, wc]` (left, right). Runs every layer up to
    /// the inputs of the last layer's masked left update. Attention chunks keep their logits
    /// within `budget` bytes.
    pub fn forward(
        &self,
        main: Tensor<4>,
        context: Tensor<4>,
        enc: &Encodings,
        budget: usize,
        ops: CustomOps,
    ) -> LastLayerInputs {
        let mut feat = main.permute([0, 2, 3, 1]);
        let mut ctx = context.permute([0, 2, 3, 1]);
        let last = self.num_layers() - 1;
        for (self_layer, cross_layer) in self.self_attn_layers.iter().zip(&self.cross_attn_layers).take(last) {
            feat = self_layer.forward_main(feat, enc, budget, ops);
            ctx = self_layer.forward_context(ctx, enc, budget, ops);
            feat = cross_layer.forward(feat, ctx.clone(), enc, budget, ops);
        }
        feat = self.self_attn_layers[last].forward_main(feat, enc, budget, ops);
        self.cross_attn_layers[last].forward_last(feat, enc, budget, ops)
    }

    /// The last layer's relative positions (the unflipped x encoding).
    pub fn last_positions(&self, enc: &Encodings, width: usize, ops: CustomOps) -> PositionProjections {
        self.last_attention().project_positions(enc.x.clone(), width, ops)
    }

    /// The last layer's masked logits summed over heads for rows `start .. start + n`:
    /// `[n, w, w]` (left × right).
    pub fn last_logits(
        &self,
        inputs: &LastLayerInputs,
        pos: &PositionProjections,
        start: usize,
        n: usize,
        ops: CustomOps,
    ) -> Tensor<3> {
        let rows = |t: &Tensor<3>| t.clone().narrow(0, start, n);
        self.last_attention().raw_logits(rows(&inputs.query), rows(&inputs.kv), pos, Mask::FutureKeys, ops)
    }

    fn last_attention(&self) -> &MultiheadAttentionRelative {
        &self.cross_attn_layers[self.num_layers() - 1].cross_attn
    }
}
