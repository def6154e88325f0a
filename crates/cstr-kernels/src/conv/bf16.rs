//! The stride-1, same-padded 3×3 convolution over channels-last images in bf16 (the fusion's
//! `merge.1`, 128 → 128), on the packed linear driver's pair-dot kernels
//! ([`crate::linear::driver`]) rather than a driver of its own: the input is rounded once into
//! a zero-bordered grid of bf16 pairs, and each output row is nine linear products, one per
//! tap, of the grid row the tap reads (shifted by the tap's column) with that tap's `[cout,
//! cin]` weight, the first starting from the bias and the others adding to it. Summed in f32,
//! in the order tap by tap, pairs of inputs within a tap ([`crate::bf16`]'s contract).
//!
//! A level runs it through its [`Bf16Linear`] impl (AVX512-BF16, NEON-BF16); AMX has its own tile
//! kernel (`x86_64::amx::conv3x3_channels_last`).

use rayon::prelude::*;

use crate::gemm::Accumulate;
use crate::isa::Bf16Dot;
use crate::linear::driver::{BLOCK, Bf16Linear, PackedWeight, linear_on};
use crate::par;

/// The signature of [`conv3x3_channels_last_on`] at one level.
pub(crate) type ConvFn = fn(&PackedConv3x3, &[f32], &[f32], usize, usize, usize, &mut [f32]);

/// The dispatch point: the kernel of a bf16 dot product, where this build has one (AMX has its
/// own tile kernel).
pub(crate) fn kernel(dot: Bf16Dot) -> Option<ConvFn> {
    match dot {
        #[cfg(target_arch = "x86_64")]
        Bf16Dot::Avx512Bf16 => Some(conv3x3_channels_last_on::<crate::x86_64::avx512::linear::Avx512Bf16>),
        #[cfg(target_arch = "aarch64")]
        Bf16Dot::NeonBf16 => Some(conv3x3_channels_last_on::<crate::aarch64::neon::linear::NeonBf16>),
        _ => None,
    }
}

/// A `[cout, cin, 3, 3]` weight as nine bf16 pair-packed `[cout, cin]` linear weights.
#[derive(Debug, Clone)]
pub struct PackedConv3x3 {
    taps: Vec<PackedWeight<u32>>,
    cin: usize,
    cout: usize,
}

impl PackedConv3x3 {
    /// Whether the kernel takes `cout` outputs (whole blocks of 16).
    pub fn takes(cin: usize, cout: usize) -> bool {
        cin > 0 && cout > 0 && cout.is_multiple_of(BLOCK)
    }

    /// Rounds and packs `weight` (`[cout, cin, 3, 3]`); `None` where [`Self::takes`] is false.
    pub fn new(weight: &[f32], cin: usize, cout: usize) -> Option<Self> {
        assert_eq!(weight.len(), cout * cin * 9, "3x3 conv weight size");
        if !Self::takes(cin, cout) {
            return None;
        }
        let taps = (0..9)
            .map(|tap| {
                let w: Vec<f32> = (0..cout * cin).map(|oc| weight[oc * 9 + tap]).collect();
                PackedWeight::bf16(&w, cout, cin).expect("whole blocks")
            })
            .collect();
        Some(Self { taps, cin, cout })
    }
}

/// `out` (`[batch, h, w, cout]`) = the convolution plus `bias` of `x` (`[batch, h, w, cin]`)
/// at bf16 level `L`, one task per output row.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3_channels_last_on<L: Bf16Linear>(
    p: &PackedConv3x3,
    bias: &[f32],
    x: &[f32],
    batch: usize,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    let (cin, cout, pairs) = (p.cin, p.cout, p.cin.div_ceil(2));
    assert!(
        x.len() == batch * h * w * cin && out.len() == batch * h * w * cout && bias.len() == cout,
        "bf16 3x3 conv buffers"
    );
    if out.is_empty() {
        return;
    }
    let (grid_w, grid_h) = (w + 2, h + 2);
    let row_len = grid_w * pairs;
    // Zero-bordered: grid row 1 + y, column 1 + x holds pixel (y, x) of its image.
    let mut grid = vec![0u32; batch * grid_h * row_len];
    par::for_each("conv.bf16_grid", grid.par_chunks_mut(row_len).enumerate(), |(g, row)| {
        let (n, gy) = (g / grid_h, g % grid_h);
        if (1..=h).contains(&gy) {
            let src = &x[((n * h) + gy - 1) * w * cin..][..w * cin];
            L::round_rows(src, cin, w, cin, &mut row[pairs..(w + 1) * pairs]);
        }
    });
    let zeros = vec![0f32; cout];
    par::for_each("conv.bf16_3x3", out.par_chunks_mut(w * cout).enumerate(), |(row, dst)| {
        let (n, y) = (row / h, row % h);
        for (tap, weight) in p.taps.iter().enumerate() {
            let (dy, dx) = (tap / 3, tap % 3);
            let src = &grid[((n * grid_h + y + dy) * grid_w + dx) * pairs..][..w * pairs];
            let (bias, acc) = match tap {
                0 => (bias, Accumulate::Overwrite),
                _ => (&zeros[..], Accumulate::Add),
            };
            linear_on::<L>(weight, 0..cout, bias, src, pairs, w, dst, cout, acc);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bf16::{round, sum_tolerance};
    use crate::testing::noise;

    use crate::isa::Isa;

    /// The kernels of every bf16 level this CPU runs.
    fn levels() -> Vec<(Bf16Dot, ConvFn)> {
        let dots = Isa::available().into_iter().filter_map(|isa| isa.bf16_dot());
        dots.filter_map(|dot| Some((dot, kernel(dot)?))).collect()
    }

    /// The naive twin: the same rounding of inputs and weights, f64 sums; with the sum of the
    /// terms' magnitudes for the tolerance.
    #[allow(clippy::too_many_arguments)]
    fn reference_at(
        x: &[f32],
        weight: &[f32],
        bias: &[f32],
        (h, w, cin): (usize, usize, usize),
        (n, y, px, co): (usize, usize, usize, usize),
    ) -> (f64, f64) {
        let (mut sum, mut abs) = (bias[co] as f64, bias[co].abs() as f64);
        for tap in 0..9 {
            let (sy, sx) = ((y + tap / 3) as isize - 1, (px + tap % 3) as isize - 1);
            if sy < 0 || sx < 0 || sy >= h as isize || sx >= w as isize {
                continue;
            }
            let at = ((n * h + sy as usize) * w + sx as usize) * cin;
            for ci in 0..cin {
                let t = round(x[at + ci]) as f64 * round(weight[(co * cin + ci) * 9 + tap]) as f64;
                sum += t;
                abs += t.abs();
            }
        }
        (sum, abs)
    }

    #[test]
    fn bf16_3x3_conv_matches_its_naive_twin_at_every_bf16_level() {
        // (batch, h, w, cin, cout): the fusion's 128 → 128 on a narrow plane, and edges: one
        // pixel, one row, one column, odd input channels, one output block, batches.
        let cases = [(1, 5, 7, 128, 128), (2, 1, 3, 33, 16), (1, 1, 1, 8, 32), (1, 9, 1, 5, 48), (3, 4, 6, 1, 16)];
        let levels = levels();
        if levels.is_empty() {
            eprintln!("skipped: no pair-dot bf16 kernel on this CPU (AVX512-BF16 or FEAT_BF16)");
        }
        for (name, conv) in levels {
            for (seed, (batch, h, w, cin, cout)) in cases.into_iter().enumerate() {
                let seed = seed as u64 * 3 + 100;
                let x = noise(batch * h * w * cin, seed);
                let (weight, bias) = (noise(cout * cin * 9, seed + 1), noise(cout, seed + 2));
                let packed = PackedConv3x3::new(&weight, cin, cout).expect("whole blocks");
                let mut got = vec![f32::NAN; batch * h * w * cout];
                conv(&packed, &bias, &x, batch, h, w, &mut got);
                for (i, &g) in got.iter().enumerate() {
                    let (pixel, co) = (i / cout, i % cout);
                    let (n, y, px) = (pixel / (h * w), pixel / w % h, pixel % w);
                    let (want, abs) = reference_at(&x, &weight, &bias, (h, w, cin), (n, y, px, co));
                    assert!(
                        (g as f64 - want).abs() <= sum_tolerance(9 * cin + 9, abs),
                        "{name} {batch}x{h}x{w} {cin}->{cout} at ({n},{y},{px},{co}): {g} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn refuses_partial_output_blocks() {
        assert!(PackedConv3x3::new(&[0.0; 8 * 9], 1, 8).is_none());
        assert!(!PackedConv3x3::takes(16, 24) && PackedConv3x3::takes(3, 32));
    }
}
