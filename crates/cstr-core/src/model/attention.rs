//! Multi-head attention with relative positions, over the rows or columns of channels-last
//! feature buffers.
//!
//! Follows `module/attention.py` (`MultiheadAttentionRelative`, weights of a PyTorch
//! `nn.MultiheadAttention`). For query i and key j the logit is
//! `q_i·k_j + q_i·k_r[i,j] + k_j·q_r[i,j]`, where `q_r`, `k_r` are the q and k in-projections
//! (with bias, `q_r` scaled like `q`) of the encoding row `(L−1−i)+j`.
//!
//! The official code gathers and projects an `L×L×C` tensor of encodings in every call. Here
//! the `2L−1` distinct rows are projected once ([`ProjectedPositions`]), and the model keeps
//! them from one forward pass to the next of the same input size. Sequences are processed in groups of
//! about `TOKENS_PER_TASK` tokens, in parallel: each group gathers its tokens, projects
//! q|k|v in one GEMM, runs the fused kernel of `cstr_kernels::attention` per sequence and head,
//! applies `out_proj` and scatters the result back. Memory per thread is bounded by the group
//! size, whatever the image size.
//!
//! When there are too few sequences for the threads (the rows of one image in
//! cross-attention, or any axis on many cores), a task is one sequence and some of its heads
//! instead ([`Split`]): it projects only those heads' q, k and v and writes only their slice of
//! each token's heads; `out_proj`, which mixes the heads, then runs as a second loop over
//! blocks of tokens. Every output is computed by the same operations in either form (the
//! projections and `out_proj` sum each output on its own, the kernel each head on its own), so
//! the result does not depend on the thread count.

use std::ops::Range;

use cstr_kernels::par;
use rayon::prelude::*;

use cstr_kernels::Isa;
use cstr_kernels::attention::{self as kernel, Projections, Scratch, Shape};
use cstr_kernels::buffers::{self, DisjointRows};
use cstr_kernels::gemm::{Aligned, Operand, matmul};
use cstr_kernels::linear::Linear;

use crate::error::Result;
use crate::precision::Precision;
use crate::weights::WeightTaker;

pub use cstr_kernels::attention::Mask;
pub use cstr_kernels::gemm::Accumulate;

/// The direction in which a feature buffer is read as sequences.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    Rows,
    Columns,
}

/// The sequences of a channels-last `[images, h, w, C]` buffer along one axis: one per image
/// row (length w) or per image column (length h).
#[derive(Debug, Clone, Copy)]
pub struct Sequences {
    pub images: usize,
    pub h: usize,
    pub w: usize,
    pub axis: Axis,
}

impl Sequences {
    pub fn count(&self) -> usize {
        self.images * if self.axis == Axis::Rows { self.h } else { self.w }
    }

    pub fn len(&self) -> usize {
        if self.axis == Axis::Rows { self.w } else { self.h }
    }

    pub fn is_empty(&self) -> bool {
        self.count() == 0 || self.len() == 0
    }

    fn tokens(&self) -> usize {
        self.images * self.h * self.w
    }

    /// The tokens of sequences `group` when they are one contiguous run (rows), else `None`.
    fn contiguous(&self, group: &Range<usize>) -> Option<Range<usize>> {
        (self.axis == Axis::Rows).then(|| group.start * self.w..group.end * self.w)
    }

    /// Index of the token (row of the `[images·h·w, C]` buffer) at position `t` of sequence `b`.
    fn token(&self, b: usize, t: usize) -> usize {
        match self.axis {
            Axis::Rows => b * self.w + t,
            Axis::Columns => (b / self.w) * self.h * self.w + t * self.w + b % self.w,
        }
    }
}

/// The `2L−1` relative encodings of sequences of length `L` through one attention's q and k
/// in-projections (what [`MultiheadAttentionRelative::project_positions`] gives, and every call
/// of that attention over such sequences reads).
#[derive(Debug, Clone, PartialEq)]
pub struct ProjectedPositions {
    /// `[2C, 2L−1]`, channel-major: the C rows of q_r, then the C rows of k_r.
    data: Vec<f32>,
    len: usize,
}

/// Tokens per task: bounds the per-thread buffers (gathered rows, q|k|v, head outputs).
const TOKENS_PER_TASK: usize = 640;

/// Tasks per thread a loop aims for, so that the last round of a greedy schedule is a small
/// part of the whole.
const TASKS_PER_THREAD: usize = 8;

/// How one call's work is cut into tasks: groups of consecutive sequences, and each group's
/// heads in blocks of `heads_per_task` (all heads: one task per group).
#[derive(Debug, Clone, PartialEq, Eq)]
struct Split {
    groups: Vec<Range<usize>>,
    heads_per_task: usize,
}

impl Split {
    /// Enough tasks for `threads` threads ([`TASKS_PER_THREAD`] each) where the sequences
    /// allow: groups of whole sequences, at most [`TOKENS_PER_TASK`] tokens (at least one
    /// sequence); with fewer sequences than tasks wanted, one sequence per task and, where
    /// `heads_apart` allows, its `heads` split into equal blocks, the largest that still give
    /// enough tasks (one head at least).
    fn new(seqs: Sequences, heads: usize, threads: usize, heads_apart: bool) -> Self {
        let (count, wanted) = (seqs.count(), TASKS_PER_THREAD * threads);
        let per = (count / wanted).clamp(1, (TOKENS_PER_TASK / seqs.len()).max(1));
        let groups = (0..count).step_by(per).map(|b| b..(b + per).min(count)).collect();
        let blocks = (1..=heads).filter(|b| heads.is_multiple_of(*b)).find(|b| count * b >= wanted);
        let heads_per_task = if count >= wanted || !heads_apart { heads } else { heads / blocks.unwrap_or(heads) };
        Self { groups, heads_per_task }
    }

    fn by_head(&self, heads: usize) -> bool {
        self.heads_per_task < heads
    }

    /// The tasks: (sequences, heads) pairs, group by group.
    fn tasks(&self, heads: usize) -> Vec<(Range<usize>, Range<usize>)> {
        let blocks = (0..heads).step_by(self.heads_per_task).map(|e| e..e + self.heads_per_task);
        let blocks: Vec<Range<usize>> = blocks.collect();
        self.groups.iter().flat_map(|g| blocks.iter().map(move |e| (g.clone(), e.clone()))).collect()
    }
}

/// Per-thread buffers of one attention call.
#[derive(Debug, Default)]
struct Buffers {
    /// gathered query rows `[n, C]` (columns), then the `out_proj` result before scattering
    query: Vec<f32>,
    /// gathered key/value rows `[n, C]` (cross-attention)
    kv: Vec<f32>,
    /// `[n, 3C]`: q (scaled) | k | v of each token
    qkv: Aligned<f32>,
    /// `[n, C]`: attention outputs before `out_proj`
    heads: Vec<f32>,
    /// `[L, L]`: summed logits of one sequence
    summed: Vec<f32>,
    scratch: Scratch,
}

thread_local! {
    /// Each thread's buffers, kept from call to call: growing fresh ones in every task (zeroed
    /// pages, then the first touches) cost more than some small GEMMs.
    static BUFFERS: std::cell::RefCell<Buffers> = std::cell::RefCell::default();
    /// The calling thread's `[tokens, C]` heads of a call split by head, before `out_proj`;
    /// kept for the same reason.
    static SPLIT_HEADS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` with this thread's [`Buffers`]. They are taken out while `f` runs, so a task that
/// a nested parallel call runs on this thread meanwhile gets buffers of its own.
fn with_buffers<R>(f: impl FnOnce(&mut Buffers) -> R) -> R {
    let mut bufs = BUFFERS.with(|b| std::mem::take(&mut *b.borrow_mut()));
    let result = f(&mut bufs);
    BUFFERS.with(|b| *b.borrow_mut() = bufs);
    result
}

#[derive(Debug, Clone)]
pub struct MultiheadAttentionRelative {
    /// `in_proj_weight` / `in_proj_bias`: outputs 0..C are q (pre-multiplied by the
    /// `head_dim^-½` scaling the official code applies after projecting), C..2C k, 2C..3C v.
    in_proj: Linear,
    out_proj: Linear,
    num_heads: usize,
    /// bf16 also rounds the value product's inputs (see `cstr_kernels::attention::attend`).
    precision: Precision,
    isa: Isa,
    /// `in_proj ∘ previous.out_proj` when the tokens come from [`Self::forward_heads`] of a
    /// previous attention (see [`Self::fold_previous_output`]); the encodings still go
    /// through `in_proj`.
    token_in_proj: Option<Linear>,
}

/// The inputs of a call split by head ([`MultiheadAttentionRelative::run`]'s, the encodings
/// projected) and its split.
#[derive(Clone, Copy)]
struct SplitCall<'a> {
    seqs: Sequences,
    query: &'a [f32],
    kv: Option<&'a [f32]>,
    pos: &'a [f32],
    split: &'a Split,
}

/// What [`MultiheadAttentionRelative`] writes: its output, or the heads before `out_proj`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Output {
    Projected(Accumulate),
    Heads,
}

impl MultiheadAttentionRelative {
    pub fn load(w: &mut WeightTaker, p: &str, dim: usize, num_heads: usize) -> Result<Self> {
        let weight = w.take(&format!("{p}.in_proj_weight"), &[3 * dim, dim])?;
        let bias = w.take(&format!("{p}.in_proj_bias"), &[3 * dim])?;
        let out_w = w.take(&format!("{p}.out_proj.weight"), &[dim, dim])?;
        let out_b = w.take(&format!("{p}.out_proj.bias"), &[dim])?;
        Ok(Self::from_parts(weight, bias, out_w, out_b, dim, num_heads))
    }

    /// From the raw PyTorch tensors: `in_proj_weight` `[3C, C]`, `in_proj_bias` `[3C]`,
    /// `out_proj.weight` `[C, C]`, `out_proj.bias` `[C]`.
    pub fn from_parts(
        in_weight: Vec<f32>,
        in_bias: Vec<f32>,
        out_weight: Vec<f32>,
        out_bias: Vec<f32>,
        dim: usize,
        num_heads: usize,
    ) -> Self {
        let mut in_proj = Linear::from_parts(in_weight, in_bias, 3 * dim, dim);
        in_proj.scale_outputs(0..dim, ((dim / num_heads) as f64).powf(-0.5));
        Self {
            in_proj,
            out_proj: Linear::from_parts(out_weight, out_bias, dim, dim),
            num_heads,
            precision: Precision::F32,
            isa: Isa::detected(),
            token_in_proj: None,
        }
    }

    pub fn set_isa(&mut self, isa: Isa) {
        self.in_proj.set_isa(isa);
        self.out_proj.set_isa(isa);
        if let Some(folded) = &mut self.token_in_proj {
            folded.set_isa(isa);
        }
        self.isa = isa;
    }

    /// Switches the in- and out-projections and the value product to `precision`.
    pub fn set_precision(&mut self, precision: Precision) {
        let bf16 = precision == Precision::Bf16;
        self.in_proj.set_bf16(bf16);
        self.out_proj.set_bf16(bf16);
        if let Some(folded) = &mut self.token_in_proj {
            folded.set_bf16(bf16);
        }
        self.precision = precision;
    }

    /// Takes its tokens from `previous`'s [`Self::forward_heads`] from now on: `out_proj` of
    /// `previous` is folded into this layer's token projection (one `C×C` product fewer per
    /// token; linear layers compose exactly, up to rounding).
    pub fn fold_previous_output(&mut self, previous: &MultiheadAttentionRelative) {
        let mut folded = self.in_proj.after(&previous.out_proj);
        folded.set_isa(self.isa);
        folded.set_bf16(self.precision == Precision::Bf16);
        self.token_in_proj = Some(folded);
    }

    fn token_projection(&self) -> &Linear {
        self.token_in_proj.as_ref().unwrap_or(&self.in_proj)
    }

    fn dim(&self) -> usize {
        self.out_proj.out_dim()
    }

    fn shape(&self, len: usize) -> Shape {
        Shape { len, dim: self.dim(), heads: self.num_heads }
    }

    /// The first `2L−1` rows of `pos` (`[≥2L−1, C]`) through the q and k blocks, for sequences
    /// of length `len`.
    pub fn project_positions(&self, pos: &[f32], len: usize) -> ProjectedPositions {
        let (c, np) = (self.dim(), 2 * len - 1);
        assert!(pos.len() >= np * c, "{np} encoding rows needed");
        let (weight, bias) = self.in_proj.parts();
        let mut out = vec![0f32; 2 * c * np];
        for (row, &b) in out.chunks_mut(np).zip(bias) {
            row.fill(b);
        }
        let (lhs, rhs) = (Operand::rows(weight, c), Operand::transposed(pos, c));
        matmul(self.isa, 2 * c, np, c, &mut out, np, lhs, rhs, Accumulate::Add);
        ProjectedPositions { data: out, len }
    }

    /// The split of a call over `seqs` for this many threads ([`par::threads`]).
    fn split(&self, seqs: Sequences) -> Split {
        Split::new(seqs, self.num_heads, par::threads(), self.heads_apart())
    }

    /// Whether tasks may take some of the heads and give the same values: the projections of
    /// one head's q, k, v and `out_proj` over any rows must sum each output as the whole call
    /// does (the packed linear kernel), and so must the attention kernel per head (its
    /// blocked and portable paths both run head by head).
    fn heads_apart(&self) -> bool {
        let (c, d) = (self.dim(), self.dim() / self.num_heads);
        self.token_projection().sums_outputs_alone(&(0..d)) && self.out_proj.sums_outputs_alone(&(0..c))
    }

    /// Groups of whole sequences for a loop that cannot split heads (their logits are summed).
    fn groups(&self, seqs: Sequences) -> Vec<Range<usize>> {
        self.split(seqs).groups
    }

    /// Projects the tokens of sequences `group` into `bufs.qkv` (`[n, 3C]`): q from `query`, k
    /// and v from `kv` (or from `query` for self-attention); v only when `values`. Only the
    /// channels of `heads` are written (all of q, k, v when they are all the heads).
    #[allow(clippy::too_many_arguments)]
    fn project_group(
        &self,
        seqs: Sequences,
        query: &[f32],
        kv: Option<&[f32]>,
        group: &Range<usize>,
        heads: Range<usize>,
        values: bool,
        bufs: &mut Buffers,
    ) {
        let (c, n) = (self.dim(), group.len() * seqs.len());
        let kv_end = if values { 3 * c } else { 2 * c };
        // on cache lines: the bf16 projections store their tiles straight into it
        bufs.qkv.fit(n * 3 * c);
        let qkv = &mut bufs.qkv.as_mut_slice()[..n * 3 * c];
        let q_rows = group_rows(seqs, query, c, group, &mut bufs.query);
        let proj = self.token_projection();
        let all_heads = heads.len() == self.num_heads;
        match kv {
            None if all_heads => proj.forward_block(0..kv_end, q_rows, c, n, qkv, 3 * c, Accumulate::Overwrite),
            None => {
                for start in (0..kv_end).step_by(c) {
                    self.project_heads(proj, start, &heads, q_rows, n, qkv);
                }
            }
            Some(kv) => {
                self.project_heads(proj, 0, &heads, q_rows, n, qkv);
                let kv_rows = group_rows(seqs, kv, c, group, &mut bufs.kv);
                if all_heads {
                    proj.forward_block(c..kv_end, kv_rows, c, n, &mut qkv[c..], 3 * c, Accumulate::Overwrite);
                } else {
                    for start in (c..kv_end).step_by(c) {
                        self.project_heads(proj, start, &heads, kv_rows, n, qkv);
                    }
                }
            }
        }
    }

    /// The channels of `heads` of one of q, k, v (outputs from `start`) of `n` rows into `qkv`.
    fn project_heads(
        &self,
        proj: &Linear,
        start: usize,
        heads: &Range<usize>,
        rows: &[f32],
        n: usize,
        qkv: &mut [f32],
    ) {
        let (c, d) = (self.dim(), self.dim() / self.num_heads);
        let outputs = start + heads.start * d..start + heads.end * d;
        let dst = &mut qkv[outputs.start..];
        proj.forward_block(outputs, rows, c, n, dst, 3 * c, Accumulate::Overwrite);
    }

    /// Attention over every sequence of `seqs`: queries from `query`, keys and values from the
    /// same positions of `kv` (or of `query` when `None`), relative encodings `pos` (this
    /// attention's [`Self::project_positions`] for the sequences' length). The result is
    /// written to or added into `out` at the query positions. All buffers are `[images·h·w, C]`.
    pub fn forward(
        &self,
        seqs: Sequences,
        query: &[f32],
        kv: Option<&[f32]>,
        pos: &ProjectedPositions,
        out: &mut [f32],
        acc: Accumulate,
    ) {
        self.run(seqs, query, kv, pos, out, Output::Projected(acc));
    }

    /// [`Self::forward`] without `out_proj`: the heads, side by side on channels, written to
    /// `out` (for an attention that [`Self::fold_previous_output`]s this one).
    pub fn forward_heads(
        &self,
        seqs: Sequences,
        query: &[f32],
        kv: Option<&[f32]>,
        pos: &ProjectedPositions,
        out: &mut [f32],
    ) {
        self.run(seqs, query, kv, pos, out, Output::Heads);
    }

    fn run(
        &self,
        seqs: Sequences,
        query: &[f32],
        kv: Option<&[f32]>,
        pos: &ProjectedPositions,
        out: &mut [f32],
        output: Output,
    ) {
        let (c, len) = (self.dim(), seqs.len());
        check_buffers(seqs, c, query, kv, out.len());
        if seqs.is_empty() {
            return;
        }
        let pos = check_positions(pos, len);
        let split = self.split(seqs);
        if split.by_head(self.num_heads) {
            return self.run_by_head(SplitCall { seqs, query, kv, pos, split: &split }, out, output);
        }
        let shape = self.shape(len);
        // Each group writes the tokens of its own sequences.
        let out = DisjointRows::new(out, c);
        par::for_each("attention.groups", split.groups.par_iter(), |group| {
            with_buffers(|bufs| {
                self.project_group(seqs, query, kv, group, 0..self.num_heads, true, bufs);
                let n = group.len() * len;
                bufs.heads.resize(n * c, 0.0);
                for i in 0..group.len() {
                    let p = sequence_projections(bufs.qkv.as_slice(), i, len, c, pos);
                    let (bf16, heads) = (self.precision == Precision::Bf16, &mut bufs.heads[i * len * c..]);
                    if i > 0 {
                        // Every sequence reads the layer's encodings, `pos`, unchanged.
                        bufs.scratch.reuse_positions();
                    }
                    kernel::attend(self.isa, shape, &p, bf16, &mut bufs.scratch, heads);
                }
                match (seqs.contiguous(group), output) {
                    (Some(tokens), Output::Projected(acc)) => {
                        self.out_proj.forward_block(0..c, &bufs.heads, c, n, out.claim(tokens), c, acc);
                    }
                    (None, Output::Projected(acc)) => {
                        bufs.query.resize(n * c, 0.0);
                        self.out_proj.forward_block(0..c, &bufs.heads, c, n, &mut bufs.query, c, Accumulate::Overwrite);
                        scatter(seqs, &bufs.query, group, &out, acc);
                    }
                    (_, Output::Heads) => scatter(seqs, &bufs.heads[..n * c], group, &out, Accumulate::Overwrite),
                }
            })
        });
    }

    /// [`Self::run`] with tasks of one sequence and some of its heads: the heads go straight to
    /// `out` ([`Output::Heads`]), or to a `[tokens, C]` buffer that `out_proj` then reads in a
    /// second loop over blocks of tokens.
    fn run_by_head(&self, call: SplitCall, out: &mut [f32], output: Output) {
        let acc = match output {
            Output::Heads => return self.attend_by_head(call, out),
            Output::Projected(acc) => acc,
        };
        let seqs = call.seqs;
        let c = self.dim();
        let mut heads = SPLIT_HEADS.with(|b| std::mem::take(&mut *b.borrow_mut()));
        if heads.len() < out.len() {
            buffers::resize_zeroed(&mut heads, out.len());
        }
        let heads_out = &mut heads[..out.len()];
        self.attend_by_head(call, heads_out);
        // Token rows are independent in `out_proj`: any blocking gives the same values. Added
        // as the whole groups add it: straight into contiguous rows, else after the sum.
        let tokens = seqs.tokens();
        let block = tokens.div_ceil(TASKS_PER_THREAD * par::threads()).max(1) * c;
        let add_after = acc == Accumulate::Add && seqs.contiguous(&(0..1)).is_none();
        par::for_each("attention.out_proj", out.par_chunks_mut(block).zip(heads_out.par_chunks(block)), |(y, x)| {
            let rows = x.len() / c;
            if !add_after {
                return self.out_proj.forward_block(0..c, x, c, rows, y, c, acc);
            }
            with_buffers(|bufs| {
                bufs.query.resize(x.len(), 0.0);
                self.out_proj.forward_block(0..c, x, c, rows, &mut bufs.query, c, Accumulate::Overwrite);
                y.iter_mut().zip(&bufs.query).for_each(|(o, v)| *o += v);
            })
        });
        SPLIT_HEADS.with(|b| *b.borrow_mut() = heads);
    }

    /// The heads of every token (`[tokens, C]`, heads side by side) into `out`, by the tasks of
    /// `split`: each writes its heads' channels of its sequence's tokens.
    fn attend_by_head(&self, call: SplitCall, out: &mut [f32]) {
        let SplitCall { seqs, query, kv, pos, split } = call;
        let (c, len, heads) = (self.dim(), seqs.len(), self.num_heads);
        let d = c / heads;
        // One head of one token per row: each task claims its heads' rows of its tokens.
        let out = DisjointRows::new(out, d);
        par::for_each("attention.heads", split.tasks(heads).par_iter(), |(group, block)| {
            with_buffers(|bufs| {
                self.project_group(seqs, query, kv, group, block.clone(), true, bufs);
                let (n, width) = (group.len() * len, block.len() * d);
                let shape = Shape { len, dim: width, heads: block.len() };
                bufs.heads.resize(n * width, 0.0);
                for i in 0..group.len() {
                    let p = head_projections(sequence_projections(bufs.qkv.as_slice(), i, len, c, pos), block, d, len);
                    let (bf16, dst) = (self.precision == Precision::Bf16, &mut bufs.heads[i * len * width..]);
                    if i > 0 {
                        // As in `run`: the layer's encodings, unchanged.
                        bufs.scratch.reuse_positions();
                    }
                    kernel::attend(self.isa, shape, &p, bf16, &mut bufs.scratch, dst);
                }
                let tokens = group.clone().flat_map(|b| (0..len).map(move |t| seqs.token(b, t)));
                for (token, src) in tokens.zip(bufs.heads.chunks_exact(width)) {
                    out.claim(token * heads + block.start..token * heads + block.end).copy_from_slice(src);
                }
            })
        });
    }

    /// The masked logits summed over heads, `[L, L]` per sequence, handed to `f(b, logits)` one
    /// sequence at a time (never all sequences' at once): what the last layer hands to the
    /// regression head. Returns the results in sequence order.
    pub fn map_raw_logits<R: Send>(
        &self,
        seqs: Sequences,
        query: &[f32],
        kv: Option<&[f32]>,
        pos: &ProjectedPositions,
        mask: Mask,
        f: impl Fn(usize, &[f32]) -> R + Sync,
    ) -> Vec<R> {
        let (c, len) = (self.dim(), seqs.len());
        check_buffers(seqs, c, query, kv, query.len());
        if seqs.is_empty() {
            return Vec::new();
        }
        let pos = check_positions(pos, len);
        let shape = self.shape(len);
        let per_group: Vec<Vec<R>> =
            par::map_collect("attention.summed_logits", self.groups(seqs).par_iter(), |group| {
                with_buffers(|bufs| {
                    self.project_group(seqs, query, kv, group, 0..self.num_heads, false, bufs);
                    bufs.summed.resize(len * len, 0.0);
                    let mut results = Vec::with_capacity(group.len());
                    for (i, b) in group.clone().enumerate() {
                        let p = sequence_projections(bufs.qkv.as_slice(), i, len, c, pos);
                        kernel::summed_logits(self.isa, shape, &p, mask, &mut bufs.scratch, &mut bufs.summed);
                        results.push(f(b, &bufs.summed));
                    }
                    results
                })
            });
        per_group.into_iter().flatten().collect()
    }
}

fn check_buffers(seqs: Sequences, c: usize, query: &[f32], kv: Option<&[f32]>, out_len: usize) {
    let n = seqs.tokens() * c;
    assert!(
        query.len() == n && kv.is_none_or(|kv| kv.len() == n) && out_len == n,
        "attention buffers must hold {n} values"
    );
}

/// The projected encodings' values, once checked to be for sequences of length `len`.
fn check_positions(pos: &ProjectedPositions, len: usize) -> &[f32] {
    assert_eq!(pos.len, len, "encodings projected for another sequence length");
    &pos.data
}

/// The kernel's view of sequence `i` of a group: rows of `qkv` (`[n, 3C]`) and the projected
/// encodings (`[2C, 2L−1]`).
fn sequence_projections<'a>(qkv: &'a [f32], i: usize, len: usize, c: usize, pos: &'a [f32]) -> Projections<'a> {
    let base = i * len * 3 * c;
    Projections {
        q: &qkv[base..],
        k: &qkv[base + c..],
        v: &qkv[base + 2 * c..],
        stride: 3 * c,
        q_r: pos,
        k_r: &pos[pos.len() / 2..],
    }
}

/// The kernel's view of heads `block` of one sequence's projections `p` (heads of `d`
/// channels, sequences of `len`): each slice from the block's first head.
fn head_projections<'a>(p: Projections<'a>, block: &Range<usize>, d: usize, len: usize) -> Projections<'a> {
    let (channel, position) = (block.start * d, block.start * d * (2 * len - 1));
    Projections {
        q: &p.q[channel..],
        k: &p.k[channel..],
        v: &p.v[channel..],
        stride: p.stride,
        q_r: &p.q_r[position..],
        k_r: &p.k_r[position..],
    }
}

/// The rows (`[n, C]`, sequence order) of the tokens of sequences `group` of `src`: a slice of
/// `src` when they are contiguous, else gathered into `buf`.
fn group_rows<'a>(seqs: Sequences, src: &'a [f32], c: usize, group: &Range<usize>, buf: &'a mut Vec<f32>) -> &'a [f32] {
    match seqs.contiguous(group) {
        Some(tokens) => &src[tokens.start * c..tokens.end * c],
        None => {
            gather(seqs, src, c, group, buf);
            buf
        }
    }
}

/// Copies the tokens of sequences `group` of `src`, in sequence order, into `dst` (`[n, C]`).
fn gather(seqs: Sequences, src: &[f32], c: usize, group: &Range<usize>, dst: &mut Vec<f32>) {
    dst.clear();
    for b in group.clone() {
        for t in 0..seqs.len() {
            let token = seqs.token(b, t);
            dst.extend_from_slice(&src[token * c..(token + 1) * c]);
        }
    }
}

/// Writes or adds the rows of `src` (`[n, C]`, sequence order) at the tokens of `group` in `dst`.
fn scatter(seqs: Sequences, src: &[f32], group: &Range<usize>, dst: &DisjointRows, acc: Accumulate) {
    let rows = group.clone().flat_map(|b| (0..seqs.len()).map(move |t| seqs.token(b, t)));
    for (token, row) in rows.zip(src.chunks_exact(dst.row_len())) {
        let out = dst.claim(token..token + 1);
        match acc {
            Accumulate::Overwrite => out.copy_from_slice(row),
            Accumulate::Add => out.iter_mut().zip(row).for_each(|(o, v)| *o += v),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::position_encoding::relative_sine_encoding;
    use cstr_kernels::testing::noise;

    fn attention(dim: usize, heads: usize, seed: u64) -> MultiheadAttentionRelative {
        let scaled = |n: usize, s: u64| noise(n, s).into_iter().map(|v| v * 0.2).collect::<Vec<f32>>();
        MultiheadAttentionRelative::from_parts(
            scaled(3 * dim * dim, seed),
            noise(3 * dim, seed + 1),
            scaled(dim * dim, seed + 2),
            noise(dim, seed + 3),
            dim,
            heads,
        )
    }

    /// KITTI at 1/4 resolution (94 × 311 tokens, 4 heads): rows of both images, columns of both,
    /// rows of one (cross-attention).
    #[test]
    fn splits_give_every_thread_enough_equal_tasks() {
        let (rows, columns, cross) = (
            Sequences { images: 2, h: 94, w: 311, axis: Axis::Rows },
            Sequences { images: 2, h: 94, w: 311, axis: Axis::Columns },
            Sequences { images: 1, h: 94, w: 311, axis: Axis::Rows },
        );
        // One and two threads: whole groups as before, at most TOKENS_PER_TASK tokens.
        for threads in [1, 2] {
            assert_eq!(Split::new(rows, 4, threads, true).groups.len(), 94);
            assert_eq!(Split::new(columns, 4, threads, true).groups.len(), 104, "622 columns by 6");
            assert!(!Split::new(cross, 4, threads, true).by_head(4));
        }
        for (seqs, threads, tasks, heads_per_task) in [
            (rows, 16, 188, 4),
            (columns, 16, 156, 4),
            (cross, 16, 188, 2),
            (rows, 64, 752, 1),
            (columns, 64, 622, 4),
            (cross, 64, 376, 1),
        ] {
            let split = Split::new(seqs, 4, threads, true);
            let got = split.tasks(4);
            assert_eq!((got.len(), split.heads_per_task), (tasks, heads_per_task), "{seqs:?} at {threads}");
            assert!(got.len() >= 4 * threads, "{seqs:?} at {threads}: {} tasks", got.len());
            // Every (sequence, head) exactly once, in equal tasks but for a shorter last group.
            let mut seen = vec![0u8; seqs.count() * 4];
            for (group, heads) in &got {
                group.clone().flat_map(|b| heads.clone().map(move |e| b * 4 + e)).for_each(|i| seen[i] += 1);
            }
            assert!(seen.iter().all(|&n| n == 1), "{seqs:?} at {threads}");
            let sizes: Vec<usize> = got.iter().map(|(g, e)| g.len() * e.len()).collect();
            assert!(sizes[..sizes.len() - 1].iter().all(|&n| n == sizes[0]), "{seqs:?} at {threads}: {sizes:?}");
        }
        // Tiny: more threads than sequences × heads gives one head of one sequence per task.
        let tiny = Sequences { images: 1, h: 1, w: 3, axis: Axis::Columns };
        assert_eq!(Split::new(tiny, 4, 64, true).tasks(4).len(), 12);
        // Heads kept together where their kernels would not sum alike.
        assert_eq!(
            Split::new(cross, 4, 64, false),
            Split { groups: (0..94).map(|b| b..b + 1).collect(), heads_per_task: 4 }
        );
    }

    /// The tasks split by head (as for 64 threads, in a recording) give the same bytes as whole
    /// groups (one thread), at every level and precision this CPU has: self- and
    /// cross-attention, rows and columns, written, added and as heads, on odd and tiny shapes,
    /// with heads of 32 (the blocked kernels) and of 8 (the portable path).
    #[test]
    fn split_by_head_gives_the_same_bytes_as_whole_groups() {
        for (dim, heads, h, w) in
            [(128, 4, 5, 7), (128, 4, 1, 3), (128, 4, 3, 1), (128, 4, 2, 17), (128, 2, 3, 4), (16, 2, 3, 5)]
        {
            let x = noise(2 * h * w * dim, 30);
            let y = noise(2 * h * w * dim, 31);
            for isa in Isa::available() {
                let precisions: &[Precision] =
                    if isa.bf16_dot().is_some() { &[Precision::F32, Precision::Bf16] } else { &[Precision::F32] };
                for &precision in precisions {
                    let mut attn = attention(dim, heads, 40);
                    attn.set_isa(isa);
                    attn.set_precision(precision);
                    for axis in [Axis::Rows, Axis::Columns] {
                        let seqs = Sequences { images: 2, h, w, axis };
                        let pos = attn.project_positions(&relative_sine_encoding(seqs.len(), dim), seqs.len());
                        for kv in [None, Some(y.as_slice())] {
                            let run = |output: Output| {
                                let mut out = y.clone();
                                attn.run(seqs, &x, kv, &pos, &mut out, output);
                                out.iter().map(|v| v.to_bits()).collect::<Vec<u32>>()
                            };
                            for output in [
                                Output::Projected(Accumulate::Overwrite),
                                Output::Projected(Accumulate::Add),
                                Output::Heads,
                            ] {
                                let whole = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
                                let want = whole.install(|| run(output));
                                let (got, trace) = par::record(64, || run(output));
                                let by_head = trace.regions.iter().any(|r| r.name == "attention.heads");
                                assert_eq!(by_head, attn.heads_apart(), "split by head where it is exact");
                                let what = format!("{isa} {precision:?} {dim}/{heads} {h}x{w} {axis:?} {output:?}");
                                let first = got.iter().zip(&want).position(|(g, w)| g != w);
                                let at = first.map(|i| (f32::from_bits(got[i]), f32::from_bits(want[i])));
                                assert_eq!(first, None, "{what} cross {}: {at:?}", kv.is_some());
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn folded_row_after_column_heads_matches_the_two_attentions() {
        // heads of 32 (the AVX-512 kernel) and of 8 (the portable one); rows and columns of
        // both images, as the axial self-attention uses them.
        for (dim, heads, h, w) in [(128, 4, 6, 9), (16, 2, 5, 4)] {
            let (column, mut row) = (attention(dim, heads, 1), attention(dim, heads, 10));
            let x = noise(2 * h * w * dim, 20);
            let (pos_y, pos_x) = (relative_sine_encoding(h, dim), relative_sine_encoding(w, dim));
            let (pos_y, pos_x) = (column.project_positions(&pos_y, h), row.project_positions(&pos_x, w));
            let (columns, rows) =
                (Sequences { images: 2, h, w, axis: Axis::Columns }, Sequences { images: 2, h, w, axis: Axis::Rows });
            let mut mid = vec![0f32; x.len()];
            column.forward(columns, &x, None, &pos_y, &mut mid, Accumulate::Overwrite);
            let mut want = x.clone();
            row.forward(rows, &mid, None, &pos_x, &mut want, Accumulate::Add);

            row.fold_previous_output(&column);
            column.forward_heads(columns, &x, None, &pos_y, &mut mid);
            let mut got = x.clone();
            row.forward(rows, &mid, None, &pos_x, &mut got, Accumulate::Add);
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            let worst = got.iter().zip(&want).fold(0f32, |m, (g, w)| m.max((g - w).abs()));
            assert!(worst <= 1e-5 * scale, "dim {dim}: max |Δ| {worst} (max |ref| {scale})");
        }
    }
}
