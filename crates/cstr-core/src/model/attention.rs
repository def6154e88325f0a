//! Multi-head attention with relative positions.
//!
//! Follows `module/attention.py` (`MultiheadAttentionRelative`, weights of a PyTorch
//! `nn.MultiheadAttention`). For query i and key j the logit is
//! `q_i·k_j + q_i·k_r[i,j] + k_j·q_r[i,j]`, where `q_r`, `k_r` are the q and k in-projections
//! (with bias, `q_r` scaled like `q`) of the encoding row `(L−1−i)+j`.
//!
//! The official code gathers and projects an `L×L×C` tensor of encodings in every call. Here
//! the `2L−1` distinct rows are projected once per call, and the logits, softmax and value
//! product run in the fused host kernel of `attention_kernel.rs`, one sequence and head at a
//! time: the same products, summed in a different order, and never all rows' `L×L` at once.

use burn::tensor::{Device, Tensor};

use super::attention_kernel::{self, Projections, Shape};
use super::blocks::{tensor, to_vec, Linear};
use crate::error::Result;
use crate::weights::WeightTaker;

/// Whether key positions after the query position are masked out (`−inf`), as the official last
/// cross-attention layer does (right index > left index cannot be a match).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mask {
    None,
    FutureKeys,
}

#[derive(Debug, Clone)]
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
        let weight = w.take(&format!("{p}.in_proj_weight"), &[3 * dim, dim])?;
        let bias = w.take(&format!("{p}.in_proj_bias"), &[3 * dim])?;
        let out_w = w.take(&format!("{p}.out_proj.weight"), &[dim, dim])?;
        let out_b = w.take(&format!("{p}.out_proj.bias"), &[dim])?;
        Ok(Self::from_parts(&weight, &bias, out_w, out_b, dim, num_heads, device))
    }

    /// From the raw PyTorch tensors: `in_proj_weight` `[3C, C]`, `in_proj_bias` `[3C]`,
    /// `out_proj.weight` `[C, C]`, `out_proj.bias` `[C]`.
    pub fn from_parts(
        in_proj_weight: &[f32],
        in_proj_bias: &[f32],
        out_weight: Vec<f32>,
        out_bias: Vec<f32>,
        dim: usize,
        num_heads: usize,
        device: &Device,
    ) -> Self {
        let block = |i: usize| {
            let rows = in_proj_weight[i * dim * dim..(i + 1) * dim * dim].to_vec();
            Linear::from_parts(rows, in_proj_bias[i * dim..(i + 1) * dim].to_vec(), dim, dim, device)
        };
        Self {
            in_proj_q: block(0),
            in_proj_k: block(1),
            in_proj_v: block(2),
            out_proj: Linear::from_parts(out_weight, out_bias, dim, dim, device),
            num_heads,
        }
    }

    fn scaling(&self, dim: usize) -> f64 {
        ((dim / self.num_heads) as f64).powf(-0.5)
    }

    /// Projects the first `2L−1` rows of `pos`: returns (q_r, k_r), `[2L−1, C]` each on the host.
    fn project_positions(&self, pos: Tensor<2>, len: usize) -> (Vec<f32>, Vec<f32>) {
        let [_, c] = pos.dims();
        let pos = pos.narrow(0, 0, 2 * len - 1);
        let q_r = self.in_proj_q.forward(pos.clone()) * self.scaling(c);
        (to_vec(q_r), to_vec(self.in_proj_k.forward(pos)))
    }

    /// Runs `f` on the projections of `query` (scaled) and `kv`.
    fn with_projections<T>(&self, query: Tensor<3>, kv: Tensor<3>, pos: Tensor<2>, f: impl FnOnce(Shape, &Projections) -> T) -> T {
        let [batch, len, dim] = query.dims();
        let (q_r, k_r) = self.project_positions(pos, len);
        let q = to_vec(self.in_proj_q.forward(query) * self.scaling(dim));
        let k = to_vec(self.in_proj_k.forward(kv.clone()));
        let v = to_vec(self.in_proj_v.forward(kv));
        let shape = Shape { batch, len, dim, heads: self.num_heads };
        f(shape, &Projections { q: &q, k: &k, v: &v, q_r: &q_r, k_r: &k_r })
    }

    /// Attention output `[B, L, C]` for queries `query` over keys/values `kv` (both `[B, L, C]`),
    /// with relative encodings `pos` (`[≥2L−1, C]`, row `(L−1−i)+j` for query i, key j).
    pub fn forward(&self, query: Tensor<3>, kv: Tensor<3>, pos: Tensor<2>) -> Tensor<3> {
        let dims = query.dims();
        let device = query.device();
        let heads = self.with_projections(query, kv, pos, |s, p| attention_kernel::attend(s, p));
        self.out_proj.forward(tensor(heads, dims, &device))
    }

    /// The masked logits summed over heads, `[L, L]` per sequence, handed to `f(b, logits)` one
    /// sequence at a time (never all `B·L·L` at once): what the last layer hands to the
    /// regression head.
    pub fn map_raw_logits<R: Send>(
        &self,
        query: Tensor<3>,
        kv: Tensor<3>,
        pos: Tensor<2>,
        mask: Mask,
        f: impl Fn(usize, &[f32]) -> R + Sync,
    ) -> Vec<R> {
        self.with_projections(query, kv, pos, |s, p| attention_kernel::map_summed_logits(s, p, mask, f))
    }
}
