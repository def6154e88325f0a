//! Multi-head attention with relative positions.
//!
//! Follows `module/attention.py` (`MultiheadAttentionRelative`, weights of a PyTorch
//! `nn.MultiheadAttention`). For query i and key j the logit is
//! `q_i·k_j + q_i·k_r[i,j] + k_j·q_r[i,j]`, where `q_r`, `k_r` are the q and k in-projections
//! (with bias, `q_r` scaled like `q`) of the encoding row `(L−1−i)+j`.
//!
//! The official code gathers and projects an `L×L×C` tensor of encodings in every call. Here
//! the `2L−1` distinct rows are projected once per call and the `[L, 2L−1]` products are
//! "skewed" into `[L, L]` by a reshape: the same products, summed in a different order.
//! Inside the network the two position terms are an additive bias `[n, E, L, L]` to burn's fused
//! attention `softmax(q·kᵀ + bias)·v`: the bias is formed (one chunk of rows at a time), but
//! not the content logits, their sum with it or the probabilities (flex keeps those per head in
//! a score tile of at most 1 MB, or tiles over the keys beyond that). Only the last layer's
//! logits, which the regression head needs, are formed whole.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Device, Tensor};

use super::load::{linear, tensor};
use crate::error::Result;
use crate::weights::WeightTaker;

/// Whether key positions after the query position are masked out (`−inf`), as the official last
/// cross-attention layer does (right index > left index cannot be a match).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mask {
    None,
    FutureKeys,
}

/// The projected position encodings of one call: `q_r`, `k_r` as `[1, E, D, 2L−1]` each.
#[derive(Debug, Clone)]
pub struct PositionProjections {
    q_r: Tensor<4>,
    k_r: Tensor<4>,
}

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

    /// `[B, L, C]` → `[B, E, L, D]` (E heads of D channels).
    fn split_heads(&self, x: Tensor<3>) -> Tensor<4> {
        let [b, l, c] = x.dims();
        x.reshape([b, l, self.num_heads, c / self.num_heads]).swap_dims(1, 2)
    }

    /// Projects the first `2L−1` rows of `pos` (`[≥2L−1, C]`).
    pub fn project_positions(&self, pos: Tensor<2>, len: usize) -> PositionProjections {
        let [_, c] = pos.dims();
        let pos = pos.narrow(0, 0, 2 * len - 1);
        let heads = self.num_heads;
        let to_heads = |t: Tensor<2>| t.reshape([1, 2 * len - 1, heads, c / heads]).permute([0, 2, 3, 1]);
        let q_r = self.in_proj_q.forward(pos.clone()) * self.scaling(c);
        let k_r = self.in_proj_k.forward(pos);
        PositionProjections { q_r: to_heads(q_r), k_r: to_heads(k_r) }
    }

    /// The scaled queries, keys and values `[B, E, L, D]` of one chunk of sequences.
    fn project(&self, query: Tensor<3>, kv: Tensor<3>) -> [Tensor<4>; 3] {
        let [_, _, c] = query.dims();
        let q = self.split_heads(self.in_proj_q.forward(query) * self.scaling(c));
        let k = self.split_heads(self.in_proj_k.forward(kv.clone()));
        let v = self.split_heads(self.in_proj_v.forward(kv));
        [q, k, v]
    }

    /// The position terms of the logits, `[B, E, L, L]`: `q_i·k_r[(L−1−i)+j] + k_j·q_r[(L−1−i)+j]`.
    fn position_logits(q: &Tensor<4>, k: &Tensor<4>, pos: &PositionProjections) -> Tensor<4> {
        let query_pos = skew(q.clone().matmul(pos.k_r.clone()));
        // Against q_r with its rows reversed, row j of the skew reads index (L−1−i)+j for key i;
        // transposed to rows i.
        let key_pos = skew(k.clone().matmul(pos.q_r.clone().flip([3]))).swap_dims(2, 3);
        query_pos + key_pos
    }

    /// Logits `[B, E, L, L]`.
    fn logits(&self, query: Tensor<3>, kv: Tensor<3>, pos: &PositionProjections, mask: Mask) -> Tensor<4> {
        let [_, len, _] = query.dims();
        let [q, k, _] = self.project(query, kv);
        let logits = q.clone().matmul(k.clone().swap_dims(2, 3)) + Self::position_logits(&q, &k, pos);
        match mask {
            Mask::None => logits,
            Mask::FutureKeys => logits + future_mask(len, &q.device()),
        }
    }

    /// Attention output `[B, L, C]` for queries `query` over keys/values `kv` (both `[B, L, C]`),
    /// with relative encodings `pos` (`[≥2L−1, C]`, row `(L−1−i)+j` for query i, key j). The
    /// sequences go in chunks whose logits fit in `budget_bytes`.
    pub fn forward(&self, query: Tensor<3>, kv: Tensor<3>, pos: Tensor<2>, budget_bytes: usize) -> Tensor<3> {
        let [b, len, c] = query.dims();
        let pos = self.project_positions(pos, len);
        let chunk = sequences_per_chunk(b, len, self.num_heads, budget_bytes);
        let outputs = (0..b)
            .step_by(chunk)
            .map(|start| {
                let n = chunk.min(b - start);
                let [q, k, v] = self.project(query.clone().narrow(0, start, n), kv.clone().narrow(0, start, n));
                let bias = Self::position_logits(&q, &k, &pos);
                // q is scaled already: softmax(q·kᵀ + bias)·v.
                let options = AttentionModuleOptions { scale: Some(1.0), softcap: None, is_causal: false };
                let heads = attention(q, k, v, None, Some(bias), options);
                // [n, E, L, D] → [n, L, E·D]
                self.out_proj.forward(heads.swap_dims(1, 2).reshape([n, len, c]))
            })
            .collect();
        Tensor::cat(outputs, 0)
    }

    /// The masked logits summed over heads, `[B, L, L]`, for one chunk of sequences: what the
    /// last layer hands to the regression head.
    pub fn raw_logits(&self, query: Tensor<3>, kv: Tensor<3>, pos: &PositionProjections, mask: Mask) -> Tensor<3> {
        let [n, len, _] = query.dims();
        self.logits(query, kv, pos, mask).sum_dim(1).reshape([n, len, len])
    }
}

/// Bytes that the attention of one sequence of length `len` holds at its peak: the `[E, L, 2L−1]`
/// position products and the `[E, L, L]` logits with their temporaries, about four such tensors.
pub fn attention_bytes_per_sequence(len: usize, heads: usize) -> usize {
    4 * heads * len * (2 * len) * std::mem::size_of::<f32>()
}

/// Sequences per chunk so that a chunk's logits stay within the budget (at least one).
fn sequences_per_chunk(batch: usize, len: usize, heads: usize, budget_bytes: usize) -> usize {
    (budget_bytes / attention_bytes_per_sequence(len, heads).max(1)).clamp(1, batch.max(1))
}

/// `[…, L, 2L−1]` → `[…, L, L]` with `out[i, j] = a[i, (L−1−i)+j]`.
///
/// In the flattened rows, element (i, (L−1−i)+j) sits at `(L−1) + i·(2L−2) + j`: a view with
/// row stride `2L−2` starting at `L−1`, which fits inside the `L·(2L−1)` elements.
pub fn skew(a: Tensor<4>) -> Tensor<4> {
    let [b, e, l, p] = a.dims();
    debug_assert_eq!(p, 2 * l - 1);
    if l == 1 {
        return a;
    }
    a.reshape([b, e, l * p]).narrow(2, l - 1, l * (p - 1)).reshape([b, e, l, p - 1]).narrow(3, 0, l)
}

/// `[1, 1, L, L]`: 0 where key ≤ query, −inf where key > query.
fn future_mask(len: usize, device: &Device) -> Tensor<4> {
    let data = (0..len * len).map(|idx| if idx % len > idx / len { f32::NEG_INFINITY } else { 0.0 }).collect();
    tensor(data, [1, 1, len, len], device)
}

#[cfg(test)]
mod tests {
    use super::super::load::to_vec;
    use super::*;

    #[test]
    fn skew_matches_gather_definition() {
        let device = Device::flex();
        for l in [1usize, 2, 3, 7] {
            let p = 2 * l - 1;
            let data: Vec<f32> = (0..2 * l * p).map(|v| v as f32).collect();
            let got = to_vec(skew(tensor(data.clone(), [1, 2, l, p], &device)));
            let mut want = Vec::new();
            for e in 0..2 {
                for i in 0..l {
                    for j in 0..l {
                        want.push(data[e * l * p + i * p + (l - 1 - i) + j]);
                    }
                }
            }
            assert_eq!(got, want, "L = {l}");
        }
    }
}
