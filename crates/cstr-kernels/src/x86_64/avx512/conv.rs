//! AVX-512 direct 3×3 convolution over zero-bordered NCHW tiles: the register-blocked twin of
//! the GEMM path in `conv_kernel.rs` for the 3×3 stride-1 convolutions that the Winograd
//! kernels do not take (fewer than 8 outputs), whose narrow products the `gemm` crate runs
//! far from peak.
//!
//! Each input channel of a tile is one plane `width` = `w + 2` pixels wide with a zero border,
//! so that tap (ky, kx) of output pixel p (counted on the padded grid) is element
//! `p + ky·width + kx` of the plane: no im2col and no packing of the input. A register block is
//! [`CO_BLOCK`] output channels × [`PX_BLOCK`] pixels (24 accumulators); every tap costs three
//! unaligned loads and 24 FMAs with broadcast weights. Weights are repacked once per call as
//! `[cout/8][cin·9][8]` so that a block's broadcasts are consecutive. Only compiled for
//! x86-64; callers check [`available`] first.

use std::arch::x86_64::*;

/// Output channels per register block.
pub const CO_BLOCK: usize = 8;
const LANES: usize = 16;
const PX_VECS: usize = 3;
/// Pixels per register block.
pub const PX_BLOCK: usize = PX_VECS * LANES;
const TAPS: usize = 9;

pub use super::available;

/// Output-channel blocks of a convolution with `cout` outputs.
pub fn blocks(cout: usize) -> usize {
    cout.div_ceil(CO_BLOCK)
}

/// PyTorch `[cout, cin, 3, 3]` weights as `[blocks][cin·9][CO_BLOCK]` into `packed`, the channels
/// past `cout` zero.
pub fn pack_weights(weight: &[f32], cin: usize, cout: usize, packed: &mut [f32]) {
    let kk = cin * TAPS;
    assert!(weight.len() == cout * kk && packed.len() == blocks(cout) * kk * CO_BLOCK, "3x3 weight size");
    packed.fill(0.0);
    for (co, filter) in weight.chunks_exact(kk).enumerate() {
        let block = &mut packed[(co / CO_BLOCK) * kk * CO_BLOCK..][..kk * CO_BLOCK];
        for (t, &v) in filter.iter().enumerate() {
            block[t * CO_BLOCK + co % CO_BLOCK] = v;
        }
    }
}

/// A tile of zero-bordered input planes: `cin` planes `plane_len` apart, rows `width` apart.
#[derive(Debug, Clone, Copy)]
pub struct Tile<'a> {
    pub input: &'a [f32],
    pub cin: usize,
    pub plane_len: usize,
    pub width: usize,
}

impl Tile<'_> {
    /// Input values a tile of `pixels` outputs needs: `pixels` rounded up to [`PX_BLOCK`] plus
    /// the reach of the last tap into the last plane.
    pub fn required_len(cin: usize, plane_len: usize, width: usize, pixels: usize) -> usize {
        (cin - 1) * plane_len + pixels.next_multiple_of(PX_BLOCK) + 2 * width + 2
    }
}

/// `out[co·out_stride + p] = Σ_{ci, ky, kx} w[co, ci, ky, kx] · plane_ci[p + ky·width + kx]`
/// for `p < pixels` rounded up to [`PX_BLOCK`] and every channel of the `blocks(cout)` blocks
/// of `packed` (see [`pack_weights`]). Outputs past `pixels`, or on the border columns, are junk
/// for the caller to drop.
///
/// # Safety
/// The CPU must support AVX-512F; `t.input` must hold [`Tile::required_len`] values, and `out`
/// must be valid for writes of `packed.len() / (cin·9)` rows of `pixels` rounded up to
/// [`PX_BLOCK`] values, `out_stride` apart.
#[target_feature(enable = "avx512f")]
pub unsafe fn conv3x3(t: Tile, packed: &[f32], pixels: usize, out: *mut f32, out_stride: usize) {
    let kk = t.cin * TAPS;
    let padded_pixels = pixels.next_multiple_of(PX_BLOCK);
    assert!(t.input.len() >= Tile::required_len(t.cin, t.plane_len, t.width, pixels), "3x3 tile input");
    assert!(packed.len().is_multiple_of(kk * CO_BLOCK) && out_stride >= padded_pixels, "3x3 tile output");
    for (b, weights) in packed.chunks_exact(kk * CO_BLOCK).enumerate() {
        for p0 in (0..padded_pixels).step_by(PX_BLOCK) {
            // SAFETY: the block's reads stay below required_len (checked above); its writes are
            // rows b·8.. of `out` at columns p0..p0+48 < padded_pixels, valid by the contract.
            unsafe { register_block(t, weights, p0, out.add(b * CO_BLOCK * out_stride + p0), out_stride) };
        }
    }
}

/// One [`CO_BLOCK`] × [`PX_BLOCK`] block of outputs at pixel `p0`.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn register_block(t: Tile, weights: &[f32], p0: usize, out: *mut f32, out_stride: usize) {
    let mut acc = [[_mm512_setzero_ps(); PX_VECS]; CO_BLOCK];
    let input = t.input.as_ptr();
    let mut w = weights.as_ptr();
    for ci in 0..t.cin {
        for ky in 0..3 {
            for kx in 0..3 {
                // SAFETY: p0 + ky·width + kx + 47 < required_len in plane ci (caller's check).
                let src = unsafe { input.add(ci * t.plane_len + p0 + ky * t.width + kx) };
                // SAFETY: the PX_VECS·16 = 48 pixels from src stay inside plane ci (as above).
                let x: [__m512; PX_VECS] = std::array::from_fn(|v| unsafe { _mm512_loadu_ps(src.add(v * LANES)) });
                for (co, acc) in acc.iter_mut().enumerate() {
                    // SAFETY: w walks the block's cin·9·8 weights, one tap of 8 at a time.
                    let wv = _mm512_set1_ps(unsafe { *w.add(co) });
                    for (a, &x) in acc.iter_mut().zip(&x) {
                        *a = _mm512_fmadd_ps(x, wv, *a);
                    }
                }
                // SAFETY: the next tap's 8 weights, or one past the block's last (never read).
                w = unsafe { w.add(CO_BLOCK) };
            }
        }
    }
    for (co, acc) in acc.iter().enumerate() {
        for (v, &a) in acc.iter().enumerate() {
            // SAFETY: row co of the block, columns v·16.. < 48: inside `out` by the contract.
            unsafe { _mm512_storeu_ps(out.add(co * out_stride + v * LANES), a) };
        }
    }
}
