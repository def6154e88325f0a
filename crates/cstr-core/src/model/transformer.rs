//! The dual-path transformer: axial self-attention layers, cross-attention layers and the
//! path-fusion convolutions.
//!
//! Follows `module/transformer.py` of the official CSTR code. Features are host buffers,
//! channels-last `[2, h, w, C]` with the left image first ([`PairFeatures`]). Per layer:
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

use super::attention::{Axis, Mask, MultiheadAttentionRelative, ProjectedPositions, Sequences};
use super::blocks::{Conv2d, ConvSpec, LayerNorm, Linear, linear_taps};
use super::profile::{Stage, StageClock};
use cstr_kernels::gemm::Accumulate;
use cstr_kernels::{Isa, buffers};

use crate::error::Result;
use crate::precision::Precision;
use crate::weights::WeightTaker;
use cstr_kernels::par;
use rayon::prelude::*;

/// The position encodings of one forward pass, `[rows, C]` each; `*_flipped` reversed along rows
/// for the right-image update.
#[derive(Debug, Clone)]
pub struct Encodings {
    pub x: Vec<f32>,
    pub x_flipped: Vec<f32>,
    pub y: Vec<f32>,
    pub x_context: Vec<f32>,
    pub x_context_flipped: Vec<f32>,
}

/// The encodings of one input size through every attention of one layer (what its calls read).
#[derive(Debug, Clone)]
struct LayerPositions {
    /// `self_attn2` over the main columns, `self_attn1` over its rows.
    main_column: ProjectedPositions,
    main_row: ProjectedPositions,
    /// `cross_attn`: the right update (flipped encoding), then the left one.
    right: ProjectedPositions,
    left: ProjectedPositions,
    /// The context path's; the last layer has none (it stops at the main left update).
    context: Option<ContextPositions>,
}

/// The context path's projected encodings of one layer.
#[derive(Debug, Clone)]
struct ContextPositions {
    /// `self_attn4` over the context columns, `self_attn3` over its rows.
    column: ProjectedPositions,
    row: ProjectedPositions,
    /// `cross_attn1`: the right update (flipped encoding), then the left one.
    right: ProjectedPositions,
    left: ProjectedPositions,
}

impl LayerPositions {
    fn context(&self) -> &ContextPositions {
        self.context.as_ref().expect("the context path's encodings, projected for every layer but the last")
    }
}

/// Every layer's projected encodings for one input size ([`Transformer::project_positions`]).
#[derive(Debug, Clone)]
pub struct Positions {
    layers: Vec<LayerPositions>,
}

/// Channels-last features of a stereo pair: `data` is `[2, h, w, c]`, left image first.
#[derive(Debug, Clone, PartialEq)]
pub struct PairFeatures {
    pub data: Vec<f32>,
    pub h: usize,
    pub w: usize,
    pub c: usize,
}

impl PairFeatures {
    pub fn new(data: Vec<f32>, h: usize, w: usize, c: usize) -> Self {
        assert_eq!(data.len(), 2 * h * w * c, "pair features size");
        Self { data, h, w, c }
    }

    fn image_len(&self) -> usize {
        self.h * self.w * self.c
    }

    /// The sequences of one image (`images = 1`) or of both, along `axis`.
    fn sequences(&self, images: usize, axis: Axis) -> Sequences {
        Sequences { images, h: self.h, w: self.w, axis }
    }
}

/// Reusable full-size scratch buffers of the transformer (one feature map each).
#[derive(Debug, Default)]
struct Workspace {
    normed: Vec<f32>,
    tmp: Vec<f32>,
}

/// The first `len` values of `buf`, grown if needed; their contents are whatever was there
/// (every caller overwrites them). The buffer never shrinks, so going from the context size
/// back to the main one does not clear the difference again in every layer.
fn sized(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buf.len() < len {
        buffers::resize_zeroed(buf, len);
    }
    &mut buf[..len]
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

/// `feat += row(column(norm(feat)))`: column attention (sequence = height, all columns of both
/// images), then row attention on its output, then the residual add. The column attention
/// hands over its heads: its `out_proj` is folded into the row attention's token projection
/// (see `TransformerSelfAttnLayer::load`).
fn axial_attention(
    feat: &mut PairFeatures,
    norm: &LayerNorm,
    column: &MultiheadAttentionRelative,
    row: &MultiheadAttentionRelative,
    pos_x: &ProjectedPositions,
    pos_y: &ProjectedPositions,
    ws: &mut Workspace,
) {
    let n = feat.data.len();
    let normed = sized(&mut ws.normed, n);
    norm.forward_into(&feat.data, normed);
    let tmp = sized(&mut ws.tmp, n);
    column.forward_heads(feat.sequences(2, Axis::Columns), normed, None, pos_y, tmp);
    row.forward(feat.sequences(2, Axis::Rows), tmp, None, pos_x, &mut feat.data, Accumulate::Add);
}

impl TransformerSelfAttnLayer {
    fn load(w: &mut WeightTaker, p: &str, dim: usize, heads: usize) -> Result<Self> {
        let mut attn = |i: usize| MultiheadAttentionRelative::load(w, &format!("{p}.self_attn{i}"), dim, heads);
        let (mut self_attn1, self_attn2, mut self_attn3, self_attn4) = (attn(1)?, attn(2)?, attn(3)?, attn(4)?);
        // The row attentions (1, 3) read only the column attentions' (2, 4) outputs.
        self_attn1.fold_previous_output(&self_attn2);
        self_attn3.fold_previous_output(&self_attn4);
        Ok(Self {
            self_attn1,
            self_attn2,
            self_attn3,
            self_attn4,
            norm1: LayerNorm::load(w, &format!("{p}.norm1"), dim)?,
            norm2: LayerNorm::load(w, &format!("{p}.norm2"), dim)?,
        })
    }

    fn set_precision(&mut self, precision: Precision) {
        for attn in [&mut self.self_attn1, &mut self.self_attn2, &mut self.self_attn3, &mut self.self_attn4] {
            attn.set_precision(precision);
        }
    }

    fn set_isa(&mut self, isa: Isa) {
        for attn in [&mut self.self_attn1, &mut self.self_attn2, &mut self.self_attn3, &mut self.self_attn4] {
            attn.set_isa(isa);
        }
        self.norm1.set_isa(isa);
        self.norm2.set_isa(isa);
    }

    fn forward_main(&self, feat: &mut PairFeatures, pos: &LayerPositions, ws: &mut Workspace) {
        axial_attention(feat, &self.norm1, &self.self_attn2, &self.self_attn1, &pos.main_row, &pos.main_column, ws);
    }

    fn forward_context(&self, ctx: &mut PairFeatures, pos: &LayerPositions, ws: &mut Workspace) {
        let pos = pos.context();
        axial_attention(ctx, &self.norm2, &self.self_attn4, &self.self_attn3, &pos.row, &pos.column, ws);
    }
}

#[derive(Debug, Clone)]
pub struct TransformerCrossAttnLayer {
    cross_attn: MultiheadAttentionRelative,
    cross_attn1: MultiheadAttentionRelative,
    norm1: LayerNorm,
    norm2: LayerNorm,
    /// `merge.0`: 1×1 conv 2C→C with bias.
    merge0: MergeProjection,
    /// `merge.1`: 3×3 conv C→C with bias (no activation between the two).
    merge1: Conv2d,
}

/// A 1×1 convolution over `[context, main]` channels as two linear layers over one pixel's
/// channels: `context` takes inputs 0..C (and the bias), `main` inputs C..2C (zero bias).
#[derive(Debug, Clone)]
struct MergeProjection {
    context: Linear,
    main: Linear,
}

impl MergeProjection {
    fn load(w: &mut WeightTaker, p: &str, dim: usize) -> Result<Self> {
        let weight = w.take(&format!("{p}.weight"), &[dim, 2 * dim, 1, 1])?;
        let bias = w.take(&format!("{p}.bias"), &[dim])?;
        // weight[o] is [2C]: the context block, then the main one.
        let block =
            |half: usize| weight.chunks(2 * dim).flat_map(|row| &row[half * dim..(half + 1) * dim]).copied().collect();
        Ok(Self {
            context: Linear::from_parts(block(0), bias, dim, dim),
            main: Linear::from_parts(block(1), vec![0.0; dim], dim, dim),
        })
    }
}

/// `target += attn(query, kv)` along the rows `rows` of one image.
fn cross_update(
    attn: &MultiheadAttentionRelative,
    rows: Sequences,
    query: &[f32],
    kv: &[f32],
    pos: &ProjectedPositions,
    target: &mut [f32],
) {
    attn.forward(rows, query, Some(kv), pos, target, Accumulate::Add);
}

impl TransformerCrossAttnLayer {
    fn load(w: &mut WeightTaker, p: &str, dim: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            cross_attn: MultiheadAttentionRelative::load(w, &format!("{p}.cross_attn"), dim, heads)?,
            cross_attn1: MultiheadAttentionRelative::load(w, &format!("{p}.cross_attn1"), dim, heads)?,
            norm1: LayerNorm::load(w, &format!("{p}.norm1"), dim)?,
            norm2: LayerNorm::load(w, &format!("{p}.norm2"), dim)?,
            merge0: MergeProjection::load(w, &format!("{p}.merge.0"), dim)?,
            merge1: Conv2d::load(w, &format!("{p}.merge.1"), ConvSpec::new(dim, dim, 3), true)?,
        })
    }

    fn set_precision(&mut self, precision: Precision) {
        self.cross_attn.set_precision(precision);
        self.cross_attn1.set_precision(precision);
        self.merge0.context.set_bf16(precision == Precision::Bf16);
        self.merge0.main.set_bf16(precision == Precision::Bf16);
        self.merge1.set_precision(precision);
    }

    fn set_isa(&mut self, isa: Isa) {
        self.cross_attn.set_isa(isa);
        self.cross_attn1.set_isa(isa);
        self.norm1.set_isa(isa);
        self.norm2.set_isa(isa);
        self.merge0.context.set_isa(isa);
        self.merge0.main.set_isa(isa);
        self.merge1.set_isa(isa);
    }

    /// The main path up to the left update: right ← right + attn(norm(right), norm(left)); then
    /// `ws.normed` holds [norm(left), norm(new right)].
    fn update_right(&self, feat: &mut PairFeatures, pos: &LayerPositions, ws: &mut Workspace) {
        let half = feat.image_len();
        let normed = sized(&mut ws.normed, 2 * half);
        self.norm1.forward_into(&feat.data, normed);
        let (left_n, right_n) = normed.split_at_mut(half);
        let rows = feat.sequences(1, Axis::Rows);
        let right = &mut feat.data[half..];
        cross_update(&self.cross_attn, rows, right_n, left_n, &pos.right, right);
        self.norm1.forward_into(right, right_n);
    }

    /// The layer's cross-attentions on the main features and on a copy of `ctx` (the context
    /// path after its self-attention, only read: its cross-attended copy, left in `ws.tmp`,
    /// feeds [`Self::fuse`], the path itself carries on).
    fn attend(&self, feat: &mut PairFeatures, ctx: &PairFeatures, pos: &LayerPositions, ws: &mut Workspace) {
        let half = feat.image_len();
        self.update_right(feat, pos, ws);
        let (left_n, right_n) = ws.normed[..2 * half].split_at(half);
        let rows = feat.sequences(1, Axis::Rows);
        cross_update(&self.cross_attn, rows, left_n, right_n, &pos.left, &mut feat.data[..half]);

        let ctx_half = ctx.image_len();
        let ctx_n = sized(&mut ws.normed, 2 * ctx_half);
        self.norm2.forward_into(&ctx.data, ctx_n);
        let (ctx_left_n, ctx_right_n) = ctx_n.split_at(ctx_half);
        let updated = sized(&mut ws.tmp, 2 * ctx_half);
        buffers::copy(updated, &ctx.data);
        let (ctx_left, ctx_right) = updated.split_at_mut(ctx_half);
        let ctx_rows = ctx.sequences(1, Axis::Rows);
        let pos = pos.context();
        cross_update(&self.cross_attn1, ctx_rows, ctx_right_n, ctx_left_n, &pos.right, ctx_right);
        // Quirk: the context left update attends to the right features before their update.
        cross_update(&self.cross_attn1, ctx_rows, ctx_left_n, ctx_right_n, &pos.left, ctx_left);
    }

    /// The path fusion: the main features become `merge(cross-attended context in ws.tmp,
    /// main)`.
    fn fuse(&self, feat: &mut PairFeatures, ctx: &PairFeatures, ws: &mut Workspace) {
        let ctx_half = ctx.image_len();
        // Buffers reused: merge.0 into `normed`, then merge.1 over the main features, which
        // are dead once merge.0 has read them.
        let merged = sized(&mut ws.normed, feat.data.len());
        self.merge_inputs(feat, &ws.tmp[..2 * ctx_half], ctx.w, merged);
        self.merge1.forward_channels_last(merged, 1, 2 * feat.h, feat.w, &mut feat.data);
    }

    /// `merge.0` on `[context resized to w, main]` per pixel of the `2h × w` plane. As the
    /// resize is linear with weights summing to one, the context block of the 1×1 conv (with
    /// the bias) is applied at the context width first and resized after (half the work).
    fn merge_inputs(&self, main: &PairFeatures, ctx: &[f32], ctx_w: usize, out: &mut [f32]) {
        let (w, c) = (main.w, main.c);
        let taps = linear_taps(ctx_w, w);
        par::for_each_init(
            "transformer.merge_inputs",
            out.par_chunks_mut(w * c).zip(main.data.par_chunks(w * c)).zip(ctx.par_chunks(ctx_w * c)),
            Vec::new,
            |projected: &mut Vec<f32>, ((out_row, main_row), ctx_row)| {
                projected.resize(ctx_w * c, 0.0);
                self.merge0.context.forward_block(0..c, ctx_row, c, ctx_w, projected, c, Accumulate::Overwrite);
                for (px, &(i0, i1, lambda)) in out_row.chunks_mut(c).zip(&taps) {
                    let (a, b) = (&projected[i0 * c..][..c], &projected[i1 * c..][..c]);
                    let lambda = lambda as f32;
                    px.iter_mut().zip(a).zip(b).for_each(|((o, &a), &b)| *o = (1.0 - lambda) * a + lambda * b);
                }
                self.merge0.main.forward_block(0..c, main_row, c, w, out_row, c, Accumulate::Add);
            },
        );
    }

    /// The masked left-update logits of the last layer, summed over heads, `[w, w]` per image
    /// row, handed to `per_row(row, logits)`.
    fn forward_last<R: Send>(
        &self,
        feat: &mut PairFeatures,
        pos: &LayerPositions,
        ws: &mut Workspace,
        per_row: impl Fn(usize, &[f32]) -> R + Sync,
    ) -> Vec<R> {
        let half = feat.image_len();
        self.update_right(feat, pos, ws);
        let (left_n, right_n) = ws.normed[..2 * half].split_at(half);
        self.cross_attn.map_raw_logits(
            feat.sequences(1, Axis::Rows),
            left_n,
            Some(right_n),
            &pos.left,
            Mask::FutureKeys,
            per_row,
        )
    }
}

#[derive(Debug, Clone)]
pub struct Transformer {
    self_attn_layers: Vec<TransformerSelfAttnLayer>,
    cross_attn_layers: Vec<TransformerCrossAttnLayer>,
}

impl Transformer {
    pub fn load(w: &mut WeightTaker, layers: usize, dim: usize, heads: usize) -> Result<Self> {
        let self_attn_layers = (0..layers)
            .map(|i| TransformerSelfAttnLayer::load(w, &format!("transformer.self_attn_layers.{i}"), dim, heads))
            .collect::<Result<_>>()?;
        let cross_attn_layers = (0..layers)
            .map(|i| TransformerCrossAttnLayer::load(w, &format!("transformer.cross_attn_layers.{i}"), dim, heads))
            .collect::<Result<_>>()?;
        Ok(Self { self_attn_layers, cross_attn_layers })
    }

    pub fn num_layers(&self) -> usize {
        self.self_attn_layers.len()
    }

    /// Switches the attention layers and the fusion convolutions (`merge.0`, `merge.1`) to
    /// `precision`.
    pub fn set_precision(&mut self, precision: Precision) {
        self.self_attn_layers.iter_mut().for_each(|l| l.set_precision(precision));
        self.cross_attn_layers.iter_mut().for_each(|l| l.set_precision(precision));
    }

    pub fn set_isa(&mut self, isa: Isa) {
        self.self_attn_layers.iter_mut().for_each(|l| l.set_isa(isa));
        self.cross_attn_layers.iter_mut().for_each(|l| l.set_isa(isa));
    }

    /// The encodings `enc` through every attention, for main features of `h × w` and context
    /// features `context_w` wide: what [`Self::forward`] reads of them, for one input size.
    /// The projections are independent: one parallel loop over all of them.
    pub fn project_positions(&self, enc: &Encodings, h: usize, w: usize, context_w: usize) -> Positions {
        let last = self.num_layers() - 1;
        let layers = self.self_attn_layers.iter().zip(&self.cross_attn_layers).enumerate();
        let jobs: Vec<(&MultiheadAttentionRelative, &[f32], usize)> = layers
            .flat_map(|(i, (s, c))| {
                let main = [(&s.self_attn2, enc.y.as_slice(), h), (&s.self_attn1, &enc.x, w)];
                let cross = [(&c.cross_attn, enc.x_flipped.as_slice(), w), (&c.cross_attn, &enc.x, w)];
                let context = [
                    (&s.self_attn4, enc.y.as_slice(), h),
                    (&s.self_attn3, &enc.x_context, context_w),
                    (&c.cross_attn1, &enc.x_context_flipped, context_w),
                    (&c.cross_attn1, &enc.x_context, context_w),
                ];
                main.into_iter().chain(cross).chain(context.into_iter().filter(move |_| i < last))
            })
            .collect();
        let projected: Vec<ProjectedPositions> =
            par::map_collect("transformer.project_positions", jobs.par_iter(), |&(attn, table, len)| {
                attn.project_positions(table, len)
            });
        // In the order of `jobs`: four per layer, four more for the context path but in the last.
        let mut projected = projected.into_iter();
        let mut next = || projected.next().expect("a projection per job");
        let layers = (0..=last)
            .map(|i| LayerPositions {
                main_column: next(),
                main_row: next(),
                right: next(),
                left: next(),
                context: (i < last).then(|| ContextPositions {
                    column: next(),
                    row: next(),
                    right: next(),
                    left: next(),
                }),
            })
            .collect();
        Positions { layers }
    }

    /// `main`, `context`: the tokenizer's features of both images; `positions`: the encodings
    /// projected for their size ([`Self::project_positions`]). The last layer's masked
    /// cross-attention logits summed over heads (`[w, w]`, left × right, per image row) go to
    /// `per_row(row, logits)` one row at a time; returns its results in row order. `clock`
    /// charges each layer's attentions and its fusion (the last layer: with `per_row`).
    pub(crate) fn forward<R: Send>(
        &self,
        mut feat: PairFeatures,
        mut ctx: PairFeatures,
        positions: &Positions,
        clock: &mut StageClock,
        per_row: impl Fn(usize, &[f32]) -> R + Sync,
    ) -> Vec<R> {
        let mut ws = Workspace::default();
        let last = self.num_layers() - 1;
        let layers = self.self_attn_layers.iter().zip(&self.cross_attn_layers).zip(&positions.layers);
        for (i, ((self_layer, cross_layer), pos)) in layers.enumerate() {
            self_layer.forward_main(&mut feat, pos, &mut ws);
            if i == last {
                let rows = cross_layer.forward_last(&mut feat, pos, &mut ws, per_row);
                clock.lap(Stage::Attention(i));
                return rows;
            }
            self_layer.forward_context(&mut ctx, pos, &mut ws);
            cross_layer.attend(&mut feat, &ctx, pos, &mut ws);
            clock.lap(Stage::Attention(i));
            cross_layer.fuse(&mut feat, &ctx, &mut ws);
            clock.lap(Stage::PathFusion);
        }
        unreachable!("a transformer has at least one layer")
    }
}
