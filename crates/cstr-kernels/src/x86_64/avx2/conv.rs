//! AVX2+FMA twin of the direct 3×3 convolution over zero-bordered NCHW tiles
//! (`x86_64/avx512/conv.rs`), with the same entry point, tile, weight packing (`[cout/8][cin·9][8]`)
//! and pixel rounding ([`PX_BLOCK`] = 48), so that the callers' buffers fit both. A register
//! block is 4 output channels × 24 pixels (12 accumulators); each output sums its taps in the
//! AVX-512 kernel's order, so both give the same outputs. Only compiled for x86-64; callers
//! check [`available`] first.

use std::arch::x86_64::*;

pub use crate::x86_64::avx512::conv::{CO_BLOCK, PX_BLOCK, Tile, blocks, pack_weights};

const LANES: usize = 8;
const PX_VECS: usize = 3;
/// Pixels per register block: half of [`PX_BLOCK`].
const PX_ROWS: usize = PX_VECS * LANES;
/// Output channels per register block: half of [`CO_BLOCK`].
const CO_ROWS: usize = 4;
const TAPS: usize = 9;

pub use super::available;

/// `out[co·out_stride + p] = Σ_{ci, ky, kx} w[co, ci, ky, kx] · plane_ci[p + ky·width + kx]`
/// for `p < pixels` rounded up to [`PX_BLOCK`] and every channel of the `blocks(cout)` blocks
/// of `packed` (see [`pack_weights`]), as [`crate::x86_64::avx512::conv::conv3x3`].
///
/// # Safety
/// The CPU must support AVX2 and FMA; `t.input` must hold [`Tile::required_len`] values, and
/// `out` must be valid for writes of `packed.len() / (cin·9)` rows of `pixels` rounded up to
/// [`PX_BLOCK`] values, `out_stride` apart.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn conv3x3(t: Tile, packed: &[f32], pixels: usize, out: *mut f32, out_stride: usize) {
    let kk = t.cin * TAPS;
    let padded_pixels = pixels.next_multiple_of(PX_BLOCK);
    assert!(t.input.len() >= Tile::required_len(t.cin, t.plane_len, t.width, pixels), "3x3 tile input");
    assert!(packed.len().is_multiple_of(kk * CO_BLOCK) && out_stride >= padded_pixels, "3x3 tile output");
    for (b, weights) in packed.chunks_exact(kk * CO_BLOCK).enumerate() {
        for c0 in (0..CO_BLOCK).step_by(CO_ROWS) {
            for p0 in (0..padded_pixels).step_by(PX_ROWS) {
                // SAFETY: the block's reads stay below required_len (checked above); its writes
                // are rows b·8 + c0.. of `out` at columns p0..p0+24 < padded_pixels, valid by the
                // contract.
                unsafe {
                    register_block(t, weights, c0, p0, out.add((b * CO_BLOCK + c0) * out_stride + p0), out_stride)
                };
            }
        }
    }
}

/// Channels `c0 .. c0 + 4` of one weight block (`[cin·9][8]`) × 24 pixels of outputs at
/// pixel `p0`.
///
/// # Safety
/// As [`conv3x3`], for this block.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn register_block(t: Tile, weights: &[f32], c0: usize, p0: usize, out: *mut f32, out_stride: usize) {
    let mut acc = [[_mm256_setzero_ps(); PX_VECS]; CO_ROWS];
    let input = t.input.as_ptr();
    let mut taps = weights.chunks_exact(CO_BLOCK);
    for ci in 0..t.cin {
        for ky in 0..3 {
            for kx in 0..3 {
                let tap = &taps.next().expect("a weight block holds cin·9 taps")[c0..c0 + CO_ROWS];
                // SAFETY: p0 + ky·width + kx + 23 < required_len in plane ci (caller's check).
                let src = unsafe { input.add(ci * t.plane_len + p0 + ky * t.width + kx) };
                // SAFETY: the 24 values from `src`, inside the tile input as just said.
                let x: [__m256; PX_VECS] = std::array::from_fn(|v| unsafe { _mm256_loadu_ps(src.add(v * LANES)) });
                for (acc, &w) in acc.iter_mut().zip(tap) {
                    let wv = _mm256_set1_ps(w);
                    for (a, &x) in acc.iter_mut().zip(&x) {
                        *a = _mm256_fmadd_ps(x, wv, *a);
                    }
                }
            }
        }
    }
    for (co, acc) in acc.iter().enumerate() {
        for (v, &a) in acc.iter().enumerate() {
            // SAFETY: row co of the block, columns v·8.. < 24: inside `out` by the contract.
            unsafe { _mm256_storeu_ps(out.add(co * out_stride + v * LANES), a) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    /// The tile formula in f64, straight from [`conv3x3`]'s definition.
    fn naive(t: Tile, weight: &[f32], cout: usize, pixels: usize) -> Vec<f64> {
        let mut out = vec![0f64; cout * pixels];
        for (co, p) in (0..cout).flat_map(|co| (0..pixels).map(move |p| (co, p))) {
            for (ci, ky, kx) in (0..t.cin).flat_map(|ci| (0..3).flat_map(move |ky| (0..3).map(move |kx| (ci, ky, kx))))
            {
                let x = t.input[ci * t.plane_len + p + ky * t.width + kx] as f64;
                out[co * pixels + p] += weight[((co * t.cin + ci) * 3 + ky) * 3 + kx] as f64 * x;
            }
        }
        out
    }

    #[test]
    fn matches_the_tile_formula_on_random_shapes() {
        if !available() {
            eprintln!("skipped: no AVX2+FMA");
            return;
        }
        // (cin, cout, width, pixels): partial channel blocks and halves, one pixel, pixels
        // past a register block and past a whole PX_BLOCK, planes longer than the pixels.
        for (seed, (cin, cout, width, pixels)) in
            [(1, 1, 3, 1usize), (3, 5, 9, 20), (4, 8, 30, 48), (7, 3, 11, 71), (16, 12, 50, 200), (2, 9, 5, 25)]
                .into_iter()
                .enumerate()
        {
            let plane_len = pixels.next_multiple_of(PX_BLOCK) + 2 * width + 2 + seed;
            let input = noise(Tile::required_len(cin, plane_len, width, pixels), seed as u64 * 10 + 5);
            let weight = noise(cout * cin * 9, seed as u64 * 10 + 6);
            let t = Tile { input: &input, cin, plane_len, width };
            let mut packed = vec![0f32; blocks(cout) * cin * 9 * CO_BLOCK];
            pack_weights(&weight, cin, cout, &mut packed);
            let out_stride = pixels.next_multiple_of(PX_BLOCK) + 3;
            let mut out = vec![f32::NAN; blocks(cout) * CO_BLOCK * out_stride];
            // SAFETY: AVX2+FMA checked; the input holds required_len values; out holds every
            // block's rows of out_stride ≥ the rounded pixels.
            unsafe { conv3x3(t, &packed, pixels, out.as_mut_ptr(), out_stride) };
            let want = naive(t, &weight, cout, pixels);
            for (co, p) in (0..cout).flat_map(|co| (0..pixels).map(move |p| (co, p))) {
                let (g, w) = (out[co * out_stride + p] as f64, want[co * pixels + p]);
                // Sums of cin·9 products of unit-scale values rounded in f32.
                assert!((g - w).abs() <= 1e-6 * (cin * 9) as f64, "{cin}->{cout} w{width}: [{co}, {p}] {g} vs {w}");
            }
            if crate::x86_64::avx512::available() {
                let mut avx512 = vec![f32::NAN; out.len()];
                // SAFETY: as above, AVX-512F checked.
                unsafe { crate::x86_64::avx512::conv::conv3x3(t, &packed, pixels, avx512.as_mut_ptr(), out_stride) };
                let same = out.iter().zip(&avx512).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{cin}->{cout}: differs from the AVX-512 kernel");
            } else if seed == 0 {
                eprintln!("skipped: the comparison with the AVX-512 direct kernel (no AVX-512 on this CPU)");
            }
        }
    }
}
