//! The context adjustment's residual block `x + conv(relu(conv([disp, x])))`, fused so that
//! the inner activation (`[64, h, w]`, 1.5 GB at 2000×3000) never exists: the portable path
//! tiles it by rows (with a one-row halo) in a per-thread buffer; the Winograd path (at every
//! level with a Winograd kernel, [`super::winograd::pair_kernel`]) walks bands of rows keeping
//! only four activation rows of a column strip.

use rayon::prelude::*;

use crate::par;

use super::layer::Conv;
use super::winograd::{Filters, Workspace, grid, with_workspace};
use super::{ConvScratch, ConvShape, Planes, conv_rows};
use crate::buffers;
use crate::gemm::SharedMut;

/// Rows per band of the Winograd residual block: each band recomputes one activation row above
/// and below it.
const BAND_ROWS: usize = 32;
/// Columns per strip of the Winograd residual block: 2·48·5 − 2, so that the inner conv's
/// `cols + 2` outputs per row fill whole chunks of column pairs.
const STRIP_COLUMNS: usize = 478;

/// Output pixels per residual-block tile (whole rows, at least [`MIN_TILE_ROWS`]).
const TILE_PIXELS: usize = 16384;
/// Fewer rows would spend most of the inner conv on the two halo rows.
const MIN_TILE_ROWS: usize = 8;

/// `x + outer(relu(inner([disp, x])))` for `x` `[f, h, w]`, `disp` `[h, w]`: the context
/// adjustment's residual block, fused, at the convolutions' level (`inner`'s).
pub fn residual_block(inner: &Conv, outer: &Conv, x: &[f32], disp: &[f32], h: usize, w: usize) -> Vec<f32> {
    check_block(inner, outer, x, disp, h, w);
    if let (Some(f1), Some(f2)) = (inner.winograd_filters(), outer.winograd_filters()) {
        return forward_winograd(inner, outer, f1, f2, x, disp, h, w);
    }
    forward_tiled(inner, outer, x, disp, h, w)
}

/// Panics unless the shapes chain: `[disp, x]` into `inner`, `inner` into `outer`, `outer`
/// back to `x`'s channels, 3×3 "same" convolutions with biases.
fn check_block(inner: &Conv, outer: &Conv, x: &[f32], disp: &[f32], h: usize, w: usize) {
    let (si, so) = (inner.spec(), outer.spec());
    let f = so.out_channels;
    assert!(si.is_same() && so.is_same() && si.kernel == 3 && so.kernel == 3, "residual convs are 3x3 same");
    assert!(si.in_channels == f + 1 && so.in_channels == si.out_channels, "residual block channels {si:?} {so:?}");
    assert!(x.len() == f * h * w && disp.len() == h * w, "residual block inputs for {f} channels of {h}x{w}");
    assert!(inner.weights().1.is_some() && outer.weights().1.is_some(), "residual convs have a bias");
}

/// Rows per band and columns per strip of the Winograd residual block ([`grid`]): strips of
/// [`STRIP_COLUMNS`] and bands of [`BAND_ROWS`], fewer where that would leave under four tasks
/// per thread; the inner conv adds a column each side of a strip.
fn band_and_strip(h: usize, w: usize) -> (usize, usize) {
    const { assert!(BAND_ROWS == 32, "grid's longest band") };
    grid(1, h, w, STRIP_COLUMNS, 2, 4)
}

/// Rows per tile and the tiles' first rows.
fn tiles(h: usize, w: usize) -> (usize, Vec<usize>) {
    let rows_per_tile = (TILE_PIXELS / w).max(MIN_TILE_ROWS).min(h);
    (rows_per_tile, (0..h).step_by(rows_per_tile).collect())
}

/// [`residual_block`] through the Winograd kernel of the convolutions' level
/// ([`Conv::winograd_pair_kernel`]), by bands of rows and strips of
/// columns. A band walks down its rows two at a time, keeping four rows of the input and
/// of the 64-channel inner activation in ring buffers: each step computes two activation
/// rows and the two output rows above them, so the activation is computed once per band
/// (plus a halo row each side) and both rings stay in L2.
#[allow(clippy::too_many_arguments)]
fn forward_winograd(
    inner: &Conv,
    outer: &Conv,
    f1: &Filters,
    f2: &Filters,
    x: &[f32],
    disp: &[f32],
    h: usize,
    w: usize,
) -> Vec<f32> {
    let conv3x3_pair = inner.winograd_pair_kernel();
    let ((_, b1), (_, b2)) = (inner.weights(), outer.weights());
    let (b1, b2) = (b1.expect("residual convs have a bias"), b2.expect("residual convs have a bias"));
    let (cin, mid, cout) = (inner.spec().in_channels, inner.spec().out_channels, outer.spec().out_channels);
    let hw = h * w;
    // Every task writes x + update for its own band and strip.
    let mut out = buffers::zeros(x.len());
    let out_ptr = SharedMut(out.as_mut_ptr());
    let planes: Vec<&[f32]> = std::iter::once(disp).chain(x.chunks(hw)).collect();
    let planes = Planes::Split(&planes);
    let (band, strip) = band_and_strip(h, w);
    let tasks: Vec<(usize, usize)> =
        (0..h).step_by(band).flat_map(|y| (0..w).step_by(strip).map(move |x0| (y, x0))).collect();
    par::for_each("conv.residual_winograd", tasks.par_iter(), |&(y0, x0)| {
        with_workspace(|ws| {
            let Workspace { rings: [input, act], scratch, pair } = ws;
            let (y1, x1) = ((y0 + band).min(h), (x0 + strip).min(w));
            let cols = x1 - x0;
            // Ring columns: the input from image column x0 − 2, the activation from x0 − 1.
            input.reset(cin, cols + 4);
            act.reset(mid, cols + 2);
            let (rows, y0, y1, first) = (h as isize, y0 as isize, y1 as isize, x0 as isize - 2);
            input.fill_row(planes, h, w, y0 - 2, first);
            input.fill_row(planes, h, w, y0 - 1, first);
            // Activation rows a, a + 1 from a = y0 − 1 down to the band's last row + 1 (rounded
            // to the pair), each pair followed by the output pair a − 1, a above it.
            for a in (y0 - 1..y0 + (y1 - y0 + 1) / 2 * 2).step_by(2) {
                input.fill_row(planes, h, w, a + 1, first);
                input.fill_row(planes, h, w, a + 2, first);
                let stride = conv3x3_pair(input, a - 1, f1, scratch, pair);
                for (k, r) in [a, a + 1].into_iter().enumerate() {
                    for co in 0..mid {
                        let row = act.row_mut(co, r);
                        if r < 0 || r >= rows {
                            row.fill(0.0);
                            continue;
                        }
                        row.iter_mut()
                            .zip(&pair[(2 * co + k) * stride..])
                            .for_each(|(a, v)| *a = (v + b1[co]).max(0.0));
                        // The outer conv's zero padding where the strip meets the image edge.
                        if x0 == 0 {
                            row[0] = 0.0;
                        }
                        if x1 == w {
                            row[cols + 1] = 0.0;
                        }
                    }
                }
                if a > y0 {
                    let stride = conv3x3_pair(act, a - 2, f2, scratch, pair);
                    for (k, q) in [a - 1, a].into_iter().enumerate().filter(|&(_, q)| q < y1) {
                        for co in 0..cout {
                            let at = co * hw + q as usize * w + x0;
                            // SAFETY: row q, columns x0..x1 of plane co belong to this task only.
                            let dst = unsafe { std::slice::from_raw_parts_mut(out_ptr.get().add(at), cols) };
                            for ((o, &skip), &v) in
                                dst.iter_mut().zip(&x[at..at + cols]).zip(&pair[(2 * co + k) * stride..])
                            {
                                *o = skip + (v + b2[co]);
                            }
                        }
                    }
                }
            }
        })
    });
    out
}

/// [`residual_block`] through [`conv_rows`] at any level.
fn forward_tiled(inner: &Conv, outer: &Conv, x: &[f32], disp: &[f32], h: usize, w: usize) -> Vec<f32> {
    let isa = inner.isa();
    let (w1, b1) = inner.weights();
    let (w2, b2) = outer.weights();
    let (cin, mid, cout) = (inner.spec().in_channels, inner.spec().out_channels, outer.spec().out_channels);
    let hw = h * w;
    let (rows_per_tile, tiles) = tiles(h, w);
    // Every tile writes x + update for its own rows.
    let mut out = buffers::zeros(x.len());
    let out_ptr = SharedMut(out.as_mut_ptr());
    // The inner conv's input, [disp, x], as planes: never concatenated.
    let planes: Vec<&[f32]> = std::iter::once(disp).chain(x.chunks(hw)).collect();
    par::for_each_init(
        "conv.residual_tiled",
        tiles.par_iter(),
        || (ConvScratch::default(), Vec::new(), Vec::new()),
        |(patch, inner_act, update): &mut (ConvScratch, Vec<f32>, Vec<f32>), &y0| {
            let rows = rows_per_tile.min(h - y0);
            // Inner rows a..b: the tile's rows plus one halo row each side inside the image.
            let (a, b) = (y0.saturating_sub(1), (y0 + rows + 1).min(h));
            let s1 = ConvShape { batch: 1, cin, cout: mid, h, w, kernel: 3 };
            inner_act.resize(mid * (b - a) * w, 0.0);
            // SAFETY: inner_act holds `mid` planes of (b−a)·w values.
            unsafe {
                conv_rows(isa, Planes::Split(&planes), w1, b1, s1, a, b - a, patch, inner_act.as_mut_ptr(), (b - a) * w)
            };
            inner_act.iter_mut().for_each(|v| *v = v.max(0.0));
            // The inner rows form an image of b−a rows whose edges are zero-padded exactly
            // where the real image ends (elsewhere the halo rows are real).
            let s2 = ConvShape { batch: 1, cin: mid, cout, h: b - a, w, kernel: 3 };
            update.resize(cout * rows * w, 0.0);
            // SAFETY: update holds `cout` planes of rows·w values.
            unsafe {
                conv_rows(isa, Planes::Image(inner_act), w2, b2, s2, y0 - a, rows, patch, update.as_mut_ptr(), rows * w)
            };
            for (c, delta) in update.chunks(rows * w).enumerate() {
                // SAFETY: rows y0..y0+rows of each plane of `out` belong to this tile only.
                let dst = unsafe { std::slice::from_raw_parts_mut(out_ptr.get().add(c * hw + y0 * w), rows * w) };
                let skip = &x[c * hw + y0 * w..][..rows * w];
                dst.iter_mut().zip(skip).zip(delta).for_each(|((o, x), d)| *o = x + d);
            }
        },
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::layer::ConvSpec;
    use crate::conv::reference;
    use crate::isa::Isa;
    use crate::testing::noise;

    /// The naive twin of [`residual_block`]: f64 sums, the inner activation materialised.
    fn reference_block(inner: &Conv, outer: &Conv, x: &[f32], disp: &[f32], h: usize, w: usize) -> Vec<f32> {
        let ((w1, b1), (w2, b2)) = (inner.weights(), outer.weights());
        let (cin, mid, cout) = (inner.spec().in_channels, inner.spec().out_channels, outer.spec().out_channels);
        let input = [disp, x].concat();
        let mut act = reference(&input, w1, b1, ConvShape { batch: 1, cin, cout: mid, h, w, kernel: 3 });
        act.iter_mut().for_each(|v| *v = v.max(0.0));
        let update = reference(&act, w2, b2, ConvShape { batch: 1, cin: mid, cout, h, w, kernel: 3 });
        update.iter().zip(x).map(|(u, x)| u + x).collect()
    }

    /// The Winograd block's bands and strips as many threads cut them (strips down to 30
    /// columns) give the bytes of one thread's, at every level with a Winograd kernel.
    #[test]
    fn winograd_block_is_the_same_bytes_on_any_grid() {
        let conv = |cin, cout, seed| {
            Conv::new(ConvSpec::new(cin, cout, 3), noise(cout * cin * 9, seed), Some(noise(cout, seed + 1)))
        };
        for (seed, (f, mid, h, w)) in
            [(8, 16, 20, 311), (8, 8, 7, 61), (16, 64, 5, 95), (8, 8, 3, 2)].into_iter().enumerate()
        {
            let (mut inner, mut outer) = (conv(f + 1, mid, 5 * seed as u64), conv(mid, f, 5 * seed as u64 + 2));
            let (x, disp) = (noise(f * h * w, 30 + seed as u64), noise(h * w, 40 + seed as u64));
            for isa in Isa::available() {
                inner.set_isa(isa);
                outer.set_isa(isa);
                let (Some(f1), Some(f2)) = (inner.winograd_filters(), outer.winograd_filters()) else { continue };
                let run = |threads| {
                    crate::par::record(threads, || forward_winograd(&inner, &outer, f1, f2, &x, &disp, h, w)).0
                };
                let want = run(1);
                for threads in [16, 64, 1000] {
                    let same = run(threads).iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{isa} {f}/{mid} {h}x{w}: {threads} threads' grid differs from one's");
                }
            }
        }
    }

    #[test]
    fn residual_block_paths_match_the_naive_reference_at_every_level() {
        let conv = |cin, cout, seed| {
            Conv::new(ConvSpec::new(cin, cout, 3), noise(cout * cin * 9, seed), Some(noise(cout, seed + 1)))
        };
        // One band and strip, several of each (odd and even row counts, a one-row band, a
        // one-column strip), one-pixel-wide rows; the official 16/64 channels last.
        // Eight channels or more take the Winograd path at the avx2, avx512 and neon levels;
        // 13 and 25 columns end one column past the neon register blocks' 12 and 24 tiles.
        for (seed, (f, mid, h, w)) in [
            (8, 8, 5, 7),
            (8, 8, 70, 300),
            (8, 16, 40, 1),
            (8, 8, 9, 2100),
            (8, 8, 33, 479),
            (16, 64, 36, 500),
            (3, 4, 9, 20),
            (2, 3, 1, 1),
            (8, 8, 6, 13),
            (12, 8, 3, 25),
        ]
        .into_iter()
        .enumerate()
        {
            let (mut inner, mut outer) = (conv(f + 1, mid, 3 * seed as u64), conv(mid, f, 3 * seed as u64 + 2));
            let (x, disp) = (noise(f * h * w, 10 + seed as u64), noise(h * w, 20 + seed as u64));
            let want = reference_block(&inner, &outer, &x, &disp, h, w);
            let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
            for isa in Isa::available() {
                inner.set_isa(isa);
                outer.set_isa(isa);
                let mut paths = vec![("tiled", forward_tiled(&inner, &outer, &x, &disp, h, w))];
                if let (Some(f1), Some(f2)) = (inner.winograd_filters(), outer.winograd_filters()) {
                    paths.push(("winograd", forward_winograd(&inner, &outer, f1, f2, &x, &disp, h, w)));
                }
                paths.push(("dispatch", residual_block(&inner, &outer, &x, &disp, h, w)));
                for (name, got) in paths {
                    let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max) / scale;
                    // f32 sums of up to 17·9 and 64·9 products, cancelling: both paths measured
                    // below 7e-7 of the largest output (Winograd's reassociation is no worse).
                    assert!(worst < 2e-6, "{isa} {name} {f}/{mid} {h}x{w}: max |Δ| {worst} of the largest output");
                }
            }
        }
    }
}
