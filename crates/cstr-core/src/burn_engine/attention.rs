//! Multi-head attention with relative positions.
//!
//! Follows `module/attention.py` (`MultiheadAttentionRelative`, weights of a PyTorch
//! `nn.MultiheadAttention`). For query i and key j the logit is
//! `q_i·k_j + q_i·k_r[i,j] + k_j·q_r[i,j]`, where `q_r`, `k_r` are the q and k in-projections
//! (with bias, `q_r` scaled like `q`) of the encoding row `(L−1−i)+j`.
//!
//! The official code gathers and projects an `L×L×C` tensor of encodings in every call. Here
//! the `2L−1` distinct rows are projected once per call. The projections and `out_proj` are
//! burn `Linear`s; what lies between them, the relative-position attention itself, is the
//! custom operation of [`super::ops`] (host kernels on the CPU devices, burn ops elsewhere).
//! Only the last layer's logits, which the regression head needs, are formed whole.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};

use super::load::linear;
use super::ops::{self, CustomOps, Mask, PositionProjections, attention_bytes_per_sequence, host_bytes_per_sequence};
use crate::error::Result;
use crate::weights::WeightTaker;

#[derive(Module, Debug)]
pub struct MultiheadAttentionRelative {
    /// The three row blocks of `in_proj_weight` / `in_proj_bias`.
    in_proj_q: Linear,
    in_proj_k: Linear,
    in_proj_v: Linear,
    out_proj: Linear,
    num_heads: usize,
}

impl MultiheadAttentionRelative {
    pub fn load(w: &mut WeightTaker, p: &str, dim: usize, num_heads: usize, device: &Device) -> Result<Self> {
        let weight = w.take(&format!("{p}.in_proj.weight"), &[3 * dim, dim])?;
        let bias = w.take(&format!("{p}.in_proj.bias"), &[3 * dim])?;
        let block = |i: usize| {
            let rows = weight[i * dim * dim..(i + 1) * dim * dim].to_vec();
            linear(rows, bias[i * dim..(i + 1) * dim].to_vec(), dim, dim, device)
        };
        let out_w = w.take(&format!("{p}.out_proj.weight"), &[dim, dim])?;
        let out_b = w.take(&format!("{p}.out_proj.bias"), &[dim])?;
        Ok(Self {
            in_proj_q: block(0),
            in_proj_k: block(1),
            in_proj_v: block(2),
            out_proj: linear(out_w, out_b, dim, dim, device),
            num_heads,
        })
    }

    fn scaling(&self, dim: usize) -> f64 {
        ((dim / self.num_heads) as f64).powf(-0.5)
    }

    /// Projects the first `2L−1` rows of `pos` (`[≥2L−1, C]`) for `ops`.
    pub fn project_positions(&self, pos: Tensor<2>, len: usize, ops: CustomOps) -> PositionProjections {
        let [_, c] = pos.dims();
        let pos = pos.narrow(0, 0, 2 * len - 1);
        let heads = self.num_heads;
        let to_heads = |t: Tensor<2>| t.reshape([1, 2 * len - 1, heads, c / heads]).permute([0, 2, 3, 1]);
        let q_r = self.in_proj_q.forward(pos.clone()) * self.scaling(c);
        let k_r = self.in_proj_k.forward(pos);
        PositionProjections::new(to_heads(q_r), to_heads(k_r), ops)
    }

    /// The scaled queries and the keys, `[B, L, C]`, of one chunk of sequences.
    fn project_query_key(&self, query: Tensor<3>, kv: Tensor<3>) -> [Tensor<3>; 2] {
        let [_, _, c] = query.dims();
        [self.in_proj_q.forward(query) * self.scaling(c), self.in_proj_k.forward(kv)]
    }

    /// Attention output `[B, L, C]` for queries `query` over keys/values `kv` (both `[B, L, C]`),
    /// with relative encodings `pos` (`[≥2L−1, C]`, row `(L−1−i)+j` for query i, key j). The
    /// sequences go in chunks that fit in `budget_bytes`: on burn ops their logits, on the host
    /// kernels (which form no logits tensor) their token buffers.
    pub fn forward(
        &self,
        query: Tensor<3>,
        kv: Tensor<3>,
        pos: Tensor<2>,
        budget_bytes: usize,
        ops: CustomOps,
    ) -> Tensor<3> {
        let [b, len, c] = query.dims();
        let pos = self.project_positions(pos, len, ops);
        let per_sequence = match ops {
            CustomOps::BurnOps => attention_bytes_per_sequence(len, self.num_heads),
            CustomOps::Host(_) => host_bytes_per_sequence(len, c),
        };
        let chunk = sequences_per_chunk(b, per_sequence, budget_bytes);
        let outputs = (0..b)
            .step_by(chunk)
            .map(|start| {
                let n = chunk.min(b - start);
                let kv = kv.clone().narrow(0, start, n);
                let [q, k] = self.project_query_key(query.clone().narrow(0, start, n), kv.clone());
                let v = self.in_proj_v.forward(kv);
                self.out_proj.forward(ops::relative_attention(ops, q, k, v, &pos, self.num_heads))
            })
            .collect();
        Tensor::cat(outputs, 0)
    }

    /// The masked logits summed over heads, `[B, L, L]`, for one chunk of sequences: what the
    /// last layer hands to the regression head.
    pub fn raw_logits(
        &self,
        query: Tensor<3>,
        kv: Tensor<3>,
        pos: &PositionProjections,
        mask: Mask,
        ops: CustomOps,
    ) -> Tensor<3> {
        let [q, k] = self.project_query_key(query, kv);
        ops::summed_logits(ops, q, k, pos, self.num_heads, mask)
    }
}

/// Sequences per chunk so that a chunk of `per_sequence` bytes each stays within the budget (at
/// least one).
fn sequences_per_chunk(batch: usize, per_sequence: usize, budget_bytes: usize) -> usize {
    (budget_bytes / per_sequence.max(1)).clamp(1, batch.max(1))
}
