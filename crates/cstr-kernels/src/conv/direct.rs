//! The direct 3×3 convolution over zero-bordered NCHW tiles, written once for every SIMD level:
//! the register-blocked twin of the GEMM path (`conv.rs`) for the 3×3 stride-1 convolutions that
//! the Winograd kernels do not take (fewer than 8 outputs), whose narrow products the `gemm`
//! crate runs far from peak. The weight packing, the tile geometry, the loops over register
//! blocks and the register-block microkernel live here, generic over a [`Direct3x3Level`], which
//! contributes only its vector type (lane width), its register-block sizes and its
//! `#[target_feature]` entry.
//!
//! Each input channel of a tile is one plane `width` = `w + 2` pixels wide with a zero border,
//! so that tap (ky, kx) of output pixel p (counted on the padded grid) is element
//! `p + ky·width + kx` of the plane: no im2col and no packing of the input. A register block is
//! `CO_ROWS` output channels × `PX_VECS` vectors of pixels; every tap costs `PX_VECS` unaligned
//! loads and `CO_ROWS·PX_VECS` FMAs with broadcast weights. Weights are packed once per call as
//! `[cout/8][cin·9][8]` so that a block's broadcasts are consecutive.
//!
//! # What is common to the levels
//! The packing ([`CO_BLOCK`] = 8 channels per weight block) and the pixel rounding
//! ([`PX_BLOCK`] = 48) are the same at every level, so that the callers' buffers and packed
//! weights fit any of them: a level's register block is a whole fraction of both (`CO_ROWS`
//! divides 8, `PX_VECS·LANES` divides 48), and the driver walks weight blocks, then channel
//! groups of `CO_ROWS`, then pixels. Each output sums its taps from zero in (ci, ky, kx) order at
//! every level, so every level gives the same outputs.
//!
//! # Adding a level
//! Implement [`Direct3x3Level`] in the level's module (`x86_64/<level>/conv.rs`,
//! `aarch64/<level>/conv.rs`): `type V`, `CO_ROWS` and `PX_VECS` so that `CO_ROWS·PX_VECS`
//! accumulators, `PX_VECS` input vectors and a broadcast fit the level's registers,
//! `available()`, and `conv3x3`, the level's `#[target_feature]` function calling [`drive`]; then
//! add its arm to `conv3x3_padded`'s dispatch in `conv.rs`.

use crate::isa::{Isa, Level};
use crate::simd::F32Vector;

/// Output channels per packed weight block, at every level.
pub const CO_BLOCK: usize = 8;
/// Pixels a tile's count is rounded up to, at every level (a whole number of every level's
/// register blocks).
pub const PX_BLOCK: usize = 48;
const TAPS: usize = 9;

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

/// One level's half of the direct 3×3 kernel. Its register block (`CO_ROWS` output channels ×
/// `PX_VECS` vectors of pixels) is given as [`drive`]'s constant parameters in `conv3x3`.
pub(crate) trait Direct3x3Level {
    /// The level's f32 vector; its lanes run along the pixels.
    type V: F32Vector;

    /// The level, whose presence on this CPU is the soundness check of [`conv3x3_on`].
    const LEVEL: Level;

    /// [`drive`] with the level's register block, compiled with the level's CPU features.
    ///
    /// # Safety
    /// The level's CPU features; [`drive`]'s contract.
    unsafe fn conv3x3(t: Tile, packed: &[f32], pixels: usize, out: *mut f32, out_stride: usize);
}

/// `out[co·out_stride + p] = Σ_{ci, ky, kx} w[co, ci, ky, kx] · plane_ci[p + ky·width + kx]`
/// for `p < pixels` rounded up to [`PX_BLOCK`] and every channel of the `blocks(cout)` blocks
/// of `packed` (see [`pack_weights`]), at level `L`. Outputs past `pixels`, or on the border
/// columns, are junk for the caller to drop.
///
/// # Safety
/// `out` must be valid for writes of `packed.len() / (cin·9)` rows of `pixels` rounded up to
/// [`PX_BLOCK`] values, `out_stride` apart (the input and the CPU are checked here).
pub(crate) unsafe fn conv3x3_on<L: Direct3x3Level>(
    t: Tile,
    packed: &[f32],
    pixels: usize,
    out: *mut f32,
    out_stride: usize,
) {
    assert!(Isa::detected().has(L::LEVEL), "direct 3x3 kernel: CPU check");
    // SAFETY: the level's features checked; the rest is the caller's contract (`drive` checks
    // the input).
    unsafe { L::conv3x3(t, packed, pixels, out, out_stride) }
}

/// The loops of one tile over register blocks of `CO_ROWS` channels × `PX_VECS` vectors of
/// pixels: weight blocks, then their `CO_ROWS`-channel groups, then pixels.
///
/// # Safety
/// The level's CPU features (reached from its `conv3x3`); `out` as in [`conv3x3_on`].
#[inline(always)]
pub(crate) unsafe fn drive<L: Direct3x3Level, const CO_ROWS: usize, const PX_VECS: usize>(
    t: Tile,
    packed: &[f32],
    pixels: usize,
    out: *mut f32,
    out_stride: usize,
) {
    let px_rows = PX_VECS * <L::V as F32Vector>::LANES;
    const { assert!(CO_BLOCK.is_multiple_of(CO_ROWS), "register blocks split the weight blocks") };
    assert!(PX_BLOCK.is_multiple_of(px_rows), "register blocks split PX_BLOCK");
    let kk = t.cin * TAPS;
    let padded_pixels = pixels.next_multiple_of(PX_BLOCK);
    assert!(t.input.len() >= Tile::required_len(t.cin, t.plane_len, t.width, pixels), "3x3 tile input");
    assert!(packed.len().is_multiple_of(kk * CO_BLOCK) && out_stride >= padded_pixels, "3x3 tile output");
    for (b, weights) in packed.chunks_exact(kk * CO_BLOCK).enumerate() {
        for c0 in (0..CO_BLOCK).step_by(CO_ROWS) {
            for p0 in (0..padded_pixels).step_by(px_rows) {
                let dst = out.wrapping_add((b * CO_BLOCK + c0) * out_stride + p0);
                // SAFETY: the block's reads stay below required_len (checked above); its writes
                // are rows b·8 + c0.. of `out` at columns p0..p0 + px_rows ≤ padded_pixels, valid
                // by the contract; the level's features are the caller's.
                unsafe { register_block::<L, CO_ROWS, PX_VECS>(t, weights, c0, p0, dst, out_stride) };
            }
        }
    }
}

/// The microkernel: channels `c0..c0 + CO_ROWS` of one weight block (`[cin·9][8]`) ×
/// `PX_VECS·LANES` pixels of outputs at pixel `p0`.
///
/// # Safety
/// The level's CPU features; as [`drive`], for this block.
#[inline(always)]
unsafe fn register_block<L: Direct3x3Level, const CO_ROWS: usize, const PX_VECS: usize>(
    t: Tile,
    weights: &[f32],
    c0: usize,
    p0: usize,
    out: *mut f32,
    out_stride: usize,
) {
    let lanes = <L::V as F32Vector>::LANES;
    // SAFETY: the level's features (the caller's contract).
    let mut acc = [[unsafe { L::V::zero() }; PX_VECS]; CO_ROWS];
    let input = t.input.as_ptr();
    debug_assert!(weights.len() == t.cin * TAPS * CO_BLOCK && c0 + CO_ROWS <= CO_BLOCK, "3x3 weight block");
    // Channel c0 of the block's first tap; the pointer walks one tap (8 weights) at a time.
    let mut w = weights.as_ptr().wrapping_add(c0);
    for ci in 0..t.cin {
        for ky in 0..3 {
            for kx in 0..3 {
                // SAFETY: p0 + ky·width + kx + PX_VECS·LANES − 1 < required_len in plane ci
                // (the caller's check).
                let src = unsafe { input.add(ci * t.plane_len + p0 + ky * t.width + kx) };
                // SAFETY: the pixel vectors from `src`, inside plane ci as just said.
                let x: [L::V; PX_VECS] = std::array::from_fn(|v| unsafe { L::V::load(src.add(v * lanes)) });
                for (co, acc) in acc.iter_mut().enumerate() {
                    // SAFETY: weight c0 + co < 8 of tap (ci, ky, kx), inside the block of cin·9·8
                    // weights (the caller's contract); the level's features.
                    let wv = unsafe { L::V::splat(*w.add(co)) };
                    for (a, &x) in acc.iter_mut().zip(&x) {
                        // SAFETY: the level's features.
                        *a = unsafe { L::V::mul_add(x, wv, *a) };
                    }
                }
                w = w.wrapping_add(CO_BLOCK);
            }
        }
    }
    for (co, acc) in acc.iter().enumerate() {
        for (v, &a) in acc.iter().enumerate() {
            // SAFETY: row co of the block, columns v·LANES.. < PX_VECS·LANES: inside `out` by
            // the contract.
            unsafe { a.store(out.add(co * out_stride + v * lanes)) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    /// The tile formula in f64, straight from [`conv3x3_on`]'s definition.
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

    /// A level's kernel, as a plain function.
    type ConvFn = unsafe fn(Tile, &[f32], usize, *mut f32, usize);

    /// Every level of this architecture: its name, whether this CPU runs it, its kernel.
    fn levels() -> Vec<(&'static str, bool, ConvFn)> {
        vec![
            #[cfg(target_arch = "x86_64")]
            ("avx2", crate::x86_64::avx2::available(), conv3x3_on::<crate::x86_64::avx2::conv::Avx2>),
            #[cfg(target_arch = "x86_64")]
            ("avx512", crate::x86_64::avx512::available(), conv3x3_on::<crate::x86_64::avx512::conv::Avx512>),
            #[cfg(target_arch = "aarch64")]
            ("neon", crate::aarch64::neon::available(), conv3x3_on::<crate::aarch64::neon::conv::Neon>),
        ]
    }

    #[test]
    fn every_level_matches_the_tile_formula_on_random_shapes() {
        // (cin, cout, width, pixels): one pixel and one channel, partial channel blocks (1 to 7
        // of 8) and halves, pixels ending inside a 12-, 24- and 48-pixel register block and
        // right on one, past a whole PX_BLOCK, planes longer than the pixels.
        let shapes = [
            (1, 1, 3, 1usize),
            (3, 5, 9, 20),
            (4, 8, 30, 48),
            (7, 3, 11, 71),
            (16, 12, 50, 200),
            (2, 9, 5, 25),
            (1, 2, 4, 11),
            (2, 7, 6, 12),
            (3, 4, 7, 13),
            (1, 16, 3, 36),
            (5, 6, 8, 49),
            (2, 1, 3, 97),
        ];
        for (seed, (cin, cout, width, pixels)) in shapes.into_iter().enumerate() {
            let plane_len = pixels.next_multiple_of(PX_BLOCK) + 2 * width + 2 + seed;
            let input = noise(Tile::required_len(cin, plane_len, width, pixels), seed as u64 * 10 + 5);
            let weight = noise(cout * cin * 9, seed as u64 * 10 + 6);
            let t = Tile { input: &input, cin, plane_len, width };
            let mut packed = vec![0f32; blocks(cout) * cin * 9 * CO_BLOCK];
            pack_weights(&weight, cin, cout, &mut packed);
            let out_stride = pixels.next_multiple_of(PX_BLOCK) + 3;
            let want = naive(t, &weight, cout, pixels);
            let mut first: Option<(&str, Vec<f32>)> = None;
            for (name, available, conv3x3) in levels() {
                if !available {
                    eprintln!("skipped: the {name} level (this CPU lacks it)");
                    continue;
                }
                let mut out = vec![f32::NAN; blocks(cout) * CO_BLOCK * out_stride];
                // SAFETY: out holds every block's rows of out_stride ≥ the rounded pixels (the
                // CPU and the input are checked by the kernel).
                unsafe { conv3x3(t, &packed, pixels, out.as_mut_ptr(), out_stride) };
                for (co, p) in (0..cout).flat_map(|co| (0..pixels).map(move |p| (co, p))) {
                    let (g, w) = (out[co * out_stride + p] as f64, want[co * pixels + p]);
                    // Sums of cin·9 products of unit-scale values rounded in f32.
                    assert!(
                        (g - w).abs() <= 1e-6 * (cin * 9) as f64,
                        "{name} {cin}->{cout} w{width}: [{co}, {p}] {g} vs {w}"
                    );
                }
                match &first {
                    None => first = Some((name, out)),
                    Some((base, same)) => assert!(
                        out.iter().zip(same).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{name} {cin}->{cout}: differs from the {base} kernel"
                    ),
                }
            }
        }
    }

    #[test]
    fn packs_blocks_of_eight_channels_tap_major() {
        let (cin, cout) = (2, 11);
        let weight: Vec<f32> = (0..cout * cin * 9).map(|v| v as f32 + 1.0).collect();
        let mut packed = vec![f32::NAN; blocks(cout) * cin * 9 * CO_BLOCK];
        pack_weights(&weight, cin, cout, &mut packed);
        for (b, t, c) in (0..2).flat_map(|b| (0..cin * 9).flat_map(move |t| (0..CO_BLOCK).map(move |c| (b, t, c)))) {
            let co = b * CO_BLOCK + c;
            let want = if co < cout { weight[co * cin * 9 + t] } else { 0.0 };
            assert_eq!(packed[(b * cin * 9 + t) * CO_BLOCK + c], want, "block {b} tap {t} channel {c}");
        }
    }
}
