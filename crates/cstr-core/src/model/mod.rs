//! CSTR: Context-Enhanced Stereo Transformer (Guo et al., ECCV 2022), inference only.
//!
//! Follows `module/cstr.py` of the official code: backbone → tokenizer → relative position
//! encodings → dual-path transformer → regression head (OT, raw regression, convex upsampling)
//! → context adjustment. One module per official submodule, layered bottom-up: `blocks` ←
//! `backbone`, `tokenizer`, `position_encoding`, `attention` ← `transformer` ←
//! `regression_head`, `context_adjustment` ← this file. They say what is computed; the
//! kernels that compute it, and the instruction-set level they run at ([`Isa`]), are
//! `cstr-kernels`'.
#![forbid(unsafe_code)]

pub mod attention;
pub mod backbone;
pub mod blocks;
pub mod context_adjustment;
pub mod flops;
pub mod position_encoding;
pub mod profile;
pub mod regression_head;
pub mod tokenizer;
pub mod transformer;

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use cstr_kernels::Isa;
use cstr_kernels::par;
use cstr_kernels::par::replay::{Step, steps_between};

use self::backbone::SppBackbone;
use self::blocks::resize_nearest;
use self::context_adjustment::{CalConfig, ContextAdjustmentLayer};
use self::position_encoding::{SizeCache, context_encoding_width, relative_sine_encoding};
use self::profile::StageClock;
pub use self::profile::{Profile, Stage};
use self::regression_head::{RegressionHead, SCALE, assemble, convex_upsample, regress_logits_row};
use self::tokenizer::Tokenizer;
use self::transformer::{Encodings, Positions, Transformer};
use crate::error::Result;
use crate::precision::Precision;
use crate::weights::{StateDict, WeightTaker};

/// Smallest height and width the official network accepts: below it the 1/8 map is smaller
/// than the 16×16 SPP pool (⌈121/8⌉ = 16).
pub const MIN_INPUT_SIZE: usize = 121;

/// Architecture hyper-parameters (official defaults; the layer count comes from the weights).
#[derive(Debug, Clone, Copy)]
pub struct CstrConfig {
    pub channel_dim: usize,
    pub num_heads: usize,
    pub num_attn_layers: usize,
    pub cal: CalConfig,
}

impl CstrConfig {
    pub fn with_layers(num_attn_layers: usize) -> Self {
        Self { channel_dim: 128, num_heads: 4, num_attn_layers, cal: CalConfig::default() }
    }
}

/// Intermediate results of one forward pass, for stage-by-stage checks against the official
/// code. Tensors are row-major host copies, shapes as in the official code (batch of one pair).
#[derive(Debug, Clone, Default)]
pub struct Trace {
    /// `[2, 64, h/4, w/4]`, `[2, 128, h/8, w/8]`, `[2, 128, h/16, w/16]`
    pub backbone: Vec<Vec<f32>>,
    /// `[2, 128, h4, w4]`
    pub tokens: Vec<f32>,
    /// `[2, 128, h4, ⌊w4/2⌋]`
    pub tokens_ctx: Vec<f32>,
    pub pos_x: Vec<f32>,
    pub pos_y: Vec<f32>,
    pub pos_x_ctx: Vec<f32>,
    /// `[h4, w4, w4]`
    pub attn_raw: Vec<f32>,
    /// `[h4, w4+1, w4+1]`
    pub attn_ot: Vec<f32>,
    /// `[144, h4, w4]`
    pub upsample_mask: Vec<f32>,
}

/// A task trace cut into stages, in running order: each stage's serial and parallel steps.
pub type StageSteps = Vec<(Stage, Vec<Step>)>;

/// Full-resolution and 1/4-resolution outputs for one pair.
#[derive(Debug, Clone, PartialEq)]
pub struct RawOutput {
    pub disparity: Vec<f32>,
    pub occlusion: Vec<f32>,
    pub disparity_low_res: Vec<f32>,
    pub low_res_h: usize,
    pub low_res_w: usize,
}

#[derive(Debug, Clone)]
pub struct Cstr {
    config: CstrConfig,
    backbone: SppBackbone,
    tokenizer: Tokenizer,
    transformer: Transformer,
    regression_head: RegressionHead,
    cal: ContextAdjustmentLayer,
    isa: Isa,
    /// The encodings of the last few input sizes, projected by every attention.
    positions: SizeCache<SizePositions>,
}

/// What one input size's forward passes read of the position encodings: the tables `[x, y,
/// x_context]` (for the [`Trace`]) and their projections.
#[derive(Debug)]
struct SizePositions {
    tables: [Vec<f32>; 3],
    projected: Positions,
}

/// Runs `f` on a thread of the rayon pool: on this one when it is a worker of a pool (a job's,
/// the one a caller installed), else on one of the process-wide pool's (`rayon::scope` runs
/// its body there). From a thread outside the pool, each of the forward pass's ~400 parallel
/// loops would be handed to the pool and waited for; from a worker, they start where it is.
fn in_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    rayon::scope(|_| f())
}

impl Cstr {
    /// Builds the model from an official state dict (strict about names and shapes), its
    /// kernels at `isa`.
    pub fn from_state_dict(dict: &StateDict, isa: Isa) -> Result<Self> {
        // With no layer in the names (not a CSTR file at all), build one layer's worth anyway, so
        // that the taker lists every missing tensor instead of only the first.
        let layers = dict.num_attention_layers()?.max(1);
        let config = CstrConfig::with_layers(layers);
        let mut w = WeightTaker::new(dict);
        let mut model = Self {
            backbone: SppBackbone::load(&mut w)?,
            tokenizer: Tokenizer::load(&mut w, config.channel_dim)?,
            transformer: Transformer::load(&mut w, layers, config.channel_dim, config.num_heads)?,
            regression_head: RegressionHead::load(&mut w, config.channel_dim)?,
            cal: ContextAdjustmentLayer::load(&mut w, config.cal)?,
            config,
            isa: Isa::detected(),
            positions: SizeCache::default(),
        };
        w.finish()?;
        model.set_isa(isa);
        Ok(model)
    }

    /// Runs every kernel at `isa` from now on.
    pub fn set_isa(&mut self, isa: Isa) {
        self.backbone.set_isa(isa);
        self.tokenizer.set_isa(isa);
        self.transformer.set_isa(isa);
        self.regression_head.set_isa(isa);
        self.cal.set_isa(isa);
        self.isa = isa;
        self.positions.clear();
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Switches the transformer's linear projections to `precision` (the caller checks that
    /// the level in use runs it: bf16 needs a level with a bf16 dot product).
    pub fn set_precision(&mut self, precision: Precision) {
        self.transformer.set_precision(precision);
        self.positions.clear();
    }

    /// How many times the position encodings and their projections were built: once per input
    /// size while it stays among the last few sizes.
    pub fn position_builds(&self) -> usize {
        self.positions.builds()
    }

    pub fn config(&self) -> &CstrConfig {
        &self.config
    }

    fn encodings(&self, h4: usize, w4: usize) -> (Encodings, [Vec<f32>; 3]) {
        let c = self.config.channel_dim;
        let x = relative_sine_encoding(w4, c);
        let y = relative_sine_encoding(h4, c);
        let xc = relative_sine_encoding(context_encoding_width(w4), c);
        let flipped = |table: &[f32]| table.chunks(c).rev().flatten().copied().collect::<Vec<f32>>();
        let enc = Encodings {
            x_flipped: flipped(&x),
            x: x.clone(),
            y: y.clone(),
            x_context_flipped: flipped(&xc),
            x_context: xc.clone(),
        };
        (enc, [x, y, xc])
    }

    /// The encodings of main features `h4 × w4` and context ones `context_w` wide, projected,
    /// from the cache when this size ran recently.
    fn positions(&self, h4: usize, w4: usize, context_w: usize) -> Arc<SizePositions> {
        self.positions.get_or_build((h4, w4), || {
            let (enc, tables) = self.encodings(h4, w4);
            SizePositions { projected: self.transformer.project_positions(&enc, h4, w4, context_w), tables }
        })
    }

    /// One pair of normalised images, `[3, h, w]` each (h, w ≥ [`MIN_INPUT_SIZE`]).
    pub fn forward(&self, left: &[f32], right: &[f32], h: usize, w: usize, trace: Option<&mut Trace>) -> RawOutput {
        in_pool(|| self.run(left, right, h, w, trace, StageClock::off()))
    }

    /// [`Self::forward`], recording the wall time of each [`Stage`] into `profile` (added to
    /// what it holds). The regression rows run on the pool's threads interleaved with the last
    /// layer's attention: their summed thread time divided by the pool's thread count is
    /// charged to [`Stage::Regression`] and taken off the last layer.
    pub fn forward_profiled(
        &self,
        left: &[f32],
        right: &[f32],
        h: usize,
        w: usize,
        profile: &mut Profile,
    ) -> RawOutput {
        in_pool(|| self.run(left, right, h, w, None, StageClock::on(profile)))
    }

    /// [`Self::forward_profiled`] with a task trace: every parallel loop's tasks timed, the
    /// loops split as they would be on `threads` threads, cut into [`Stage`]s as steps of the
    /// scaling model ([`cstr_kernels::par::replay`]). Run it in a one-thread pool
    /// (`pool.install`): the trace is of one thread doing all the work.
    pub fn forward_traced(
        &self,
        left: &[f32],
        right: &[f32],
        h: usize,
        w: usize,
        threads: usize,
        profile: &mut Profile,
    ) -> (RawOutput, StageSteps) {
        let mut laps = Vec::new();
        let (out, trace) =
            par::record(threads, || self.run(left, right, h, w, None, StageClock::with_laps(profile, &mut laps)));
        let mut stages: StageSteps = Vec::new();
        let mut from = trace.start;
        for (i, &(stage, at)) in laps.iter().enumerate() {
            // The last stage runs to the end of the recording (the return's moves and drops).
            let to = if i + 1 == laps.len() { trace.end } else { at };
            let steps = steps_between(&trace, from, to);
            match stages.iter_mut().find(|(s, _)| *s == stage) {
                Some((_, all)) => all.extend(steps),
                None => stages.push((stage, steps)),
            }
            from = to;
        }
        (out, stages)
    }

    fn run(
        &self,
        left: &[f32],
        right: &[f32],
        h: usize,
        w: usize,
        mut trace: Option<&mut Trace>,
        mut clock: StageClock,
    ) -> RawOutput {
        debug_assert!(h >= MIN_INPUT_SIZE && w >= MIN_INPUT_SIZE);
        let features = self.backbone.forward(left, right, h, w);
        clock.lap(Stage::Backbone);
        let tokens = self.tokenizer.forward(&features);
        clock.lap(Stage::Tokenizer);
        let (h4, w4) = (tokens.main[0].h, tokens.main[0].w);
        let positions = self.positions(h4, w4, tokens.context[0].w);
        clock.lap(Stage::PositionEncodings);
        if let Some(t) = trace.as_deref_mut() {
            t.backbone = [&features.quarter, &features.eighth, &features.sixteenth]
                .map(|[l, r]| [l.data.as_slice(), &r.data].concat())
                .to_vec();
            t.tokens = [tokens.main[0].data.as_slice(), &tokens.main[1].data].concat();
            t.tokens_ctx = [tokens.context[0].data.as_slice(), &tokens.context[1].data].concat();
            [t.pos_x, t.pos_y, t.pos_x_ctx] = positions.tables.clone();
        }
        drop(features);
        let mask = self.regression_head.upsample_mask(&tokens.main[0]);
        clock.lap(Stage::Upsampling);
        let (main, context) = tokens.channels_last();
        drop(tokens);
        clock.lap(Stage::Tokenizer);
        // Rows are independent from the last cross-attention on: each row's logits go through
        // OT and regression as soon as they exist, so no [h4, w4, w4] tensor is ever held.
        let (phi, keep, isa) = (self.regression_head.phi, trace.is_some(), self.isa);
        let (timed, regression_nanos) = (clock.is_on(), AtomicU64::new(0));
        let regress = |_, logits: &[f32]| {
            let start = timed.then(Instant::now);
            let row = regress_logits_row(isa, logits, w4, phi, keep);
            if let Some(start) = start {
                regression_nanos.fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
            }
            row
        };
        let rows = self.transformer.forward(main, context, &positions.projected, &mut clock, regress);
        let last = Stage::Attention(self.transformer.num_layers() - 1);
        let threads = rayon::current_num_threads().max(1) as u64;
        clock.reassign(last, Stage::Regression, Duration::from_nanos(regression_nanos.into_inner() / threads));
        let low = assemble(rows, w4);
        clock.lap(Stage::Regression);
        let up = convex_upsample(&mask, &low.disparity, h4, w4);
        let disparity = resize_nearest(&up, SCALE * h4, SCALE * w4, h, w);
        let occlusion = resize_nearest(&low.occlusion, h4, w4, h, w);
        clock.lap(Stage::Upsampling);
        let (disparity, occlusion) = self.cal.forward(&disparity, &occlusion, left, h, w);
        clock.lap(Stage::ContextAdjustment);
        if let Some(t) = trace {
            t.attn_raw = low.logits.unwrap_or_default();
            t.attn_ot = low.plans.unwrap_or_default();
            t.upsample_mask = mask;
        }
        RawOutput { disparity, occlusion, disparity_low_res: low.disparity, low_res_h: h4, low_res_w: w4 }
    }
}
