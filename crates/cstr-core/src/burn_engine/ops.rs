//! The burn engine's named custom operations: the relative-position attention, the last
//! layer's summed logits and the regression head's optimal transport, the fused steps burn has
//! no operation for.
//!
//! Each has two forms that compute the same thing:
//! - **burn ops** (every device): the relative-position terms as products, a skew (a strided
//!   view) and adds, handed as an additive bias to burn's fused `attention`; the logits of one
//!   chunk of sequences at a time; the Sinkhorn rounds as `logsumexp`s over whole
//!   `[n, w+1, w+1]` tensors;
//! - **host** (the CPU devices, flex and ndarray): the tensors' data through the native engine's
//!   kernels at the level the model was given: the fused kernel of `cstr_kernels::attention`, one
//!   sequence per task, which forms no bias or logits tensor at all, and
//!   `cstr_kernels::sinkhorn`, one image row per task.
//!
//! [`CustomOps::for_device`] picks the host form where the device's tensors live in this
//! process's memory. Both forms are tested against each other below and against the golden sets
//! (`tests/golden.rs`). They differ by the order of the sums (the kernel accumulates the three
//! logit terms and the value product in register blocks, burn in its GEMM's order; the host
//! Sinkhorn sums its exponentials in f64, burn in f32) and by the `exp` (the kernels' own,
//! within 2 ulp): a few f32 ulps of the logits and plans, far inside the golden bars.

use std::cell::RefCell;

use burn::backend::DispatchDevice;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Device, Tensor};
use cstr_kernels::attention::{self as kernel, Projections, Scratch, Shape};
use cstr_kernels::{Isa, sinkhorn};
use rayon::prelude::*;

use super::load::{tensor, to_vec};
use super::regression_head::{self, SINKHORN_ITERATIONS};

/// Where the burn engine's custom operations run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CustomOps {
    /// Plain burn tensor operations, on any device.
    BurnOps,
    /// The host kernels at this instruction-set level, on the data of CPU-device tensors.
    Host(Isa),
}

impl CustomOps {
    /// The host kernels (at `isa`) where `device` keeps its tensors in this process's memory
    /// (flex, ndarray); burn ops elsewhere (wgpu and every other device).
    pub fn for_device(device: &Device, isa: Isa) -> Self {
        if keeps_tensors_on_host(device) { CustomOps::Host(isa) } else { CustomOps::BurnOps }
    }
}

/// Whether `device`'s tensors live in this process's memory (flex, ndarray), where the host
/// kernels can read them.
pub fn keeps_tensors_on_host(device: &Device) -> bool {
    match device.as_dispatch() {
        DispatchDevice::Flex(_) | DispatchDevice::NdArray(_) => true,
        #[allow(unreachable_patterns)] // with only the CPU backends built
        _ => false,
    }
}

/// Whether key positions after the query position are masked out (`−inf`), as the official last
/// cross-attention layer does (right index > left index cannot be a match).
pub use cstr_kernels::attention::Mask;

/// The projected position encodings of one call, `q_r` (scaled like the queries) and `k_r`:
/// `[1, E, D, 2L−1]` tensors for the burn form, `[C, 2L−1]` host rows for the host form.
#[derive(Debug, Clone)]
pub struct PositionProjections {
    q_r: Tensor<4>,
    k_r: Tensor<4>,
    host: Option<(Vec<f32>, Vec<f32>)>,
}

impl PositionProjections {
    /// `q_r`, `k_r` as `[1, E, D, 2L−1]`; host copies too where `ops` runs on the host.
    pub fn new(q_r: Tensor<4>, k_r: Tensor<4>, ops: CustomOps) -> Self {
        let host = matches!(ops, CustomOps::Host(_)).then(|| (to_vec(q_r.clone()), to_vec(k_r.clone())));
        Self { q_r, k_r, host }
    }
}

/// `softmax(q·kᵀ + relative-position terms)·v` per head: `q` (scaled), `k`, `v` are `[n, L, C]`
/// with heads side by side on channels, the result too (before `out_proj`).
pub fn relative_attention(
    ops: CustomOps,
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    pos: &PositionProjections,
    heads: usize,
) -> Tensor<3> {
    match (ops, &pos.host) {
        (CustomOps::Host(isa), Some((q_r, k_r))) => host::attend(isa, q, k, v, q_r, k_r, heads),
        _ => burn_ops::attend(q, k, v, pos, heads),
    }
}

/// The logits summed over heads, `[n, L, L]`, with `mask` applied; `q` (scaled) and `k` are
/// `[n, L, C]`.
pub fn summed_logits(
    ops: CustomOps,
    q: Tensor<3>,
    k: Tensor<3>,
    pos: &PositionProjections,
    heads: usize,
    mask: Mask,
) -> Tensor<3> {
    match (ops, &pos.host) {
        (CustomOps::Host(isa), Some((q_r, k_r))) => host::summed_logits(isa, q, k, q_r, k_r, heads, mask),
        _ => burn_ops::summed_logits(q, k, pos, heads, mask),
    }
}

/// Log-domain Sinkhorn with dustbins over `n` rows of `[w, w]` logits (left × right): the
/// transport plans `[n, w+1, w+1]`, as [`super::regression_head::optimal_transport`] defines them.
pub fn optimal_transport(ops: CustomOps, logits: Tensor<3>, phi: f32) -> Tensor<3> {
    match ops {
        CustomOps::Host(isa) => host::optimal_transport(isa, logits, phi),
        CustomOps::BurnOps => regression_head::optimal_transport(logits, phi),
    }
}

/// Bytes that the burn form holds per sequence of length `len` at its peak: the `[E, L, 2L−1]`
/// position products and the `[E, L, L]` bias with their temporaries, about four such tensors.
pub fn attention_bytes_per_sequence(len: usize, heads: usize) -> usize {
    4 * heads * len * (2 * len) * std::mem::size_of::<f32>()
}

/// Bytes that the host form holds per sequence of `len` tokens of `dim` channels: no logits
/// (one head's live in each thread's scratch), but q, k, v and the output both as tensors and as
/// host copies, eight `[L, C]` buffers.
pub fn host_bytes_per_sequence(len: usize, dim: usize) -> usize {
    8 * len * dim * std::mem::size_of::<f32>()
}

mod host {
    use super::*;

    thread_local! {
        /// Each pool thread's kernel buffers, kept from call to call (fresh ones per task would
        /// fault their pages in again).
        static SCRATCH: RefCell<Scratch> = RefCell::default();
    }

    /// Runs `f` on each sequence of `[n, L, C]` tensors' data (C = `heads` heads), in parallel,
    /// each writing its `out_per_seq` values of the result.
    fn per_sequence(
        (q, k, v): (Tensor<3>, Tensor<3>, Option<Tensor<3>>),
        heads: usize,
        out_per_seq: usize,
        f: impl Fn(&mut Scratch, Shape, [&[f32]; 3], &mut [f32]) + Sync,
    ) -> (Vec<f32>, [usize; 3], Device) {
        let ([n, len, dim], device) = (q.dims(), q.device());
        let shape = Shape { len, dim, heads };
        let (q, k) = (to_vec(q), to_vec(k));
        let v = v.map(to_vec);
        let mut out = cstr_kernels::buffers::zeros(n * out_per_seq);
        let tokens = len * dim;
        fn sequence(t: &[f32], i: usize, tokens: usize) -> &[f32] {
            &t[i * tokens..(i + 1) * tokens]
        }
        out.par_chunks_mut(out_per_seq).enumerate().for_each(|(i, out)| {
            let v = v.as_deref().map_or(&[][..], |v| sequence(v, i, tokens));
            let inputs = [sequence(&q, i, tokens), sequence(&k, i, tokens), v];
            SCRATCH.with(|s| f(&mut s.borrow_mut(), shape, inputs, out));
        });
        (out, [n, len, dim], device)
    }

    pub fn attend(
        isa: Isa,
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
        q_r: &[f32],
        k_r: &[f32],
        heads: usize,
    ) -> Tensor<3> {
        let [_, len, dim] = q.dims();
        let (out, shape, device) = per_sequence((q, k, Some(v)), heads, len * dim, |scratch, s, [q, k, v], out| {
            let p = Projections { q, k, v, stride: s.dim, q_r, k_r };
            kernel::attend(isa, s, &p, false, scratch, out);
        });
        tensor(out, shape, &device)
    }

    pub fn summed_logits(
        isa: Isa,
        q: Tensor<3>,
        k: Tensor<3>,
        q_r: &[f32],
        k_r: &[f32],
        heads: usize,
        mask: Mask,
    ) -> Tensor<3> {
        let [_, len, _] = q.dims();
        let (out, [n, ..], device) = per_sequence((q, k, None), heads, len * len, |scratch, s, [q, k, _], out| {
            // The logits never read the values.
            let p = Projections { q, k, v: k, stride: s.dim, q_r, k_r };
            kernel::summed_logits(isa, s, &p, mask, scratch, out);
        });
        tensor(out, [n, len, len], &device)
    }

    pub fn optimal_transport(isa: Isa, logits: Tensor<3>, phi: f32) -> Tensor<3> {
        let ([n, w, _], device) = (logits.dims(), logits.device());
        let logits = to_vec(logits);
        let plans = logits
            .par_chunks(w * w)
            .flat_map_iter(|row| sinkhorn::optimal_transport(isa, row, w, phi, SINKHORN_ITERATIONS))
            .collect();
        tensor(plans, [n, w + 1, w + 1], &device)
    }
}

mod burn_ops {
    use super::*;

    /// `[n, L, C]` → `[n, E, L, D]` (E heads of D channels).
    fn split_heads(x: Tensor<3>, heads: usize) -> Tensor<4> {
        let [n, l, c] = x.dims();
        x.reshape([n, l, heads, c / heads]).swap_dims(1, 2)
    }

    /// The position terms of the logits, `[n, E, L, L]`: `q_i·k_r[(L−1−i)+j] + k_j·q_r[(L−1−i)+j]`.
    fn position_logits(q: &Tensor<4>, k: &Tensor<4>, pos: &PositionProjections) -> Tensor<4> {
        let query_pos = skew(q.clone().matmul(pos.k_r.clone()));
        // Against q_r with its rows reversed, row j of the skew reads index (L−1−i)+j for key i;
        // transposed to rows i.
        let key_pos = skew(k.clone().matmul(pos.q_r.clone().flip([3]))).swap_dims(2, 3);
        query_pos + key_pos
    }

    pub fn attend(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, pos: &PositionProjections, heads: usize) -> Tensor<3> {
        let [n, len, c] = q.dims();
        let (q, k, v) = (split_heads(q, heads), split_heads(k, heads), split_heads(v, heads));
        let bias = position_logits(&q, &k, pos);
        // q is scaled already: softmax(q·kᵀ + bias)·v.
        let options = AttentionModuleOptions { scale: Some(1.0), softcap: None, is_causal: false };
        // [n, E, L, D] → [n, L, E·D]
        attention(q, k, v, None, Some(bias), options).swap_dims(1, 2).reshape([n, len, c])
    }

    pub fn summed_logits(q: Tensor<3>, k: Tensor<3>, pos: &PositionProjections, heads: usize, mask: Mask) -> Tensor<3> {
        let [n, len, _] = q.dims();
        let (q, k) = (split_heads(q, heads), split_heads(k, heads));
        let logits = q.clone().matmul(k.clone().swap_dims(2, 3)) + position_logits(&q, &k, pos);
        let logits = match mask {
            Mask::None => logits,
            Mask::FutureKeys => logits + future_mask(len, &q.device()),
        };
        logits.sum_dim(1).reshape([n, len, len])
    }

    /// `[1, 1, L, L]`: 0 where key ≤ query, −inf where key > query.
    fn future_mask(len: usize, device: &Device) -> Tensor<4> {
        let data = (0..len * len).map(|idx| if idx % len > idx / len { f32::NEG_INFINITY } else { 0.0 }).collect();
        tensor(data, [1, 1, len, len], device)
    }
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

#[cfg(test)]
mod tests {
    use cstr_kernels::testing::noise;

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

    /// Random `[n, L, C]` inputs and `[1, E, D, 2L−1]` encodings for both forms.
    struct Inputs {
        q: Tensor<3>,
        k: Tensor<3>,
        v: Tensor<3>,
        q_r: Tensor<4>,
        k_r: Tensor<4>,
    }

    fn inputs(n: usize, len: usize, heads: usize, head_dim: usize, seed: u64, device: &Device) -> Inputs {
        let c = heads * head_dim;
        let t = |s: u64| tensor(noise(n * len * c, seed + s), [n, len, c], device);
        let e = |s: u64| tensor(noise(c * (2 * len - 1), seed + s), [1, heads, head_dim, 2 * len - 1], device);
        Inputs { q: t(1), k: t(2), v: t(3), q_r: e(4), k_r: e(5) }
    }

    fn max_abs_diff(a: Tensor<3>, b: Tensor<3>) -> f32 {
        let (a, b) = (to_vec(a), to_vec(b));
        assert_eq!(a.len(), b.len());
        a.iter().zip(&b).map(|(x, y)| if x == y { 0.0 } else { (x - y).abs() }).fold(0.0, f32::max)
    }

    /// Every level this CPU has, heads of 32 (the blocked kernels) and of 8 (the portable GEMM
    /// path), odd lengths included: the host form against the burn form on the same device.
    #[test]
    fn host_form_matches_burn_form_at_every_level() {
        let device = Device::flex();
        for isa in Isa::available() {
            for (n, len, heads, head_dim) in [(3, 1, 4, 32), (2, 7, 4, 32), (2, 45, 4, 32), (1, 33, 2, 8)] {
                let x = inputs(n, len, heads, head_dim, 7 * len as u64, &device);
                let burn_pos = PositionProjections::new(x.q_r.clone(), x.k_r.clone(), CustomOps::BurnOps);
                let host_pos = PositionProjections::new(x.q_r.clone(), x.k_r.clone(), CustomOps::Host(isa));
                let what = format!("{isa}, n {n}, L {len}, {heads} heads of {head_dim}");

                let want =
                    relative_attention(CustomOps::BurnOps, x.q.clone(), x.k.clone(), x.v.clone(), &burn_pos, heads);
                let got =
                    relative_attention(CustomOps::Host(isa), x.q.clone(), x.k.clone(), x.v.clone(), &host_pos, heads);
                assert_eq!(got.dims(), [n, len, heads * head_dim], "{what}");
                let diff = max_abs_diff(got, want);
                assert!(diff < 2e-5, "attention, {what}: {diff}");

                for mask in [Mask::None, Mask::FutureKeys] {
                    let want = summed_logits(CustomOps::BurnOps, x.q.clone(), x.k.clone(), &burn_pos, heads, mask);
                    let got = summed_logits(CustomOps::Host(isa), x.q.clone(), x.k.clone(), &host_pos, heads, mask);
                    assert_eq!(got.dims(), [n, len, len], "{what}");
                    // −inf where masked, in both: equal, so no difference.
                    let diff = max_abs_diff(got, want);
                    assert!(diff < 1e-4, "summed logits {mask:?}, {what}: {diff}");
                }
            }
        }
    }

    /// Rows of logits as the last layer gives them (future keys `−inf` in the odd rows) and
    /// unmasked ones, at lengths below, at and past the kernel's 16-lane chunks: the host plans
    /// against the burn form's on the same device.
    #[test]
    fn host_transport_matches_burn_form_at_every_level() {
        let device = Device::flex();
        for (n, w) in [(2, 1), (3, 7), (2, 40)] {
            let mut data: Vec<f32> = noise(n * w * w, 3 + w as u64).into_iter().map(|v| v * 4.0).collect();
            for row in data.chunks_exact_mut(w * w).skip(1).step_by(2) {
                kernel::mask_future_keys(row, w);
            }
            let logits = tensor(data, [n, w, w], &device);
            let want = to_vec(optimal_transport(CustomOps::BurnOps, logits.clone(), 0.37));
            for isa in Isa::available() {
                let got = optimal_transport(CustomOps::Host(isa), logits.clone(), 0.37);
                assert_eq!(got.dims(), [n, w + 1, w + 1], "{isa}, n {n}, w {w}");
                for (idx, (g, r)) in to_vec(got).iter().zip(&want).enumerate() {
                    assert!((g - r).abs() <= 1e-4 * (1.0 + r.abs()), "{isa}, n {n}, w {w}, [{idx}]: {g} vs {r}");
                }
            }
        }
    }

    #[test]
    fn host_ops_only_on_the_cpu_devices() {
        let isa = Isa::detected();
        assert_eq!(CustomOps::for_device(&Device::flex(), isa), CustomOps::Host(isa));
        #[allow(deprecated)]
        let ndarray = Device::ndarray();
        assert_eq!(CustomOps::for_device(&ndarray, isa), CustomOps::Host(isa));
    }
}
