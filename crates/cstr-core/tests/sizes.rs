//! The native engine on image sizes the golden sets do not have — 1 px, odd, prime and
//! random widths and heights up to a few hundred pixels — at every instruction-set level this
//! CPU has: every output has the input's size and is finite, and every level agrees with the
//! portable one. `scripts/sanitize.sh` runs this test under AddressSanitizer, where the
//! kernels' edge handling (partial register blocks, masked lanes, padding) is what it checks.
//!
//! Sizes: a fixed list plus `RANDOM_SIZES` drawn from a seeded generator (`CSTR_SIZES_SEED`
//! picks another seed; the seed is printed so that a failure can be replayed).

use std::path::Path;

use cstr_core::{Backend, Isa, Model, NormalizedImage, Prediction};

/// `(height, width)` pairs that reach every edge case at least once: below the minimum input
/// (padded, then cropped), one row or column, widths that are prime or one off a multiple of
/// the kernels' 8-, 16- and 48-pixel blocks.
const FIXED_SIZES: [(usize, usize); 9] =
    [(1, 1), (1, 97), (7, 3), (13, 211), (31, 47), (64, 65), (97, 17), (127, 131), (200, 257)];
const RANDOM_SIZES: usize = 5;
const MAX_SIDE: usize = 300;
/// Levels sum in different orders (8- against 16-lane softmax sums, FMA against separate
/// products), so they agree to float noise, not bit for bit; a wrong edge gives O(1) errors.
const LEVEL_REL_TOL: f32 = 1e-4;

/// SplitMix64: a few lines, and the same sequence on every platform.
fn next(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn sizes() -> Vec<(usize, usize)> {
    let seed = std::env::var("CSTR_SIZES_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(20261217u64);
    eprintln!("random sizes from CSTR_SIZES_SEED={seed}");
    let mut state = seed;
    let mut side = || 1 + (next(&mut state) % MAX_SIDE as u64) as usize;
    let random: Vec<(usize, usize)> = (0..RANDOM_SIZES).map(|_| (side(), side())).collect();
    FIXED_SIZES.into_iter().chain(random).collect()
}

/// A pair with structure (a gradient and a shifted stripe pattern), so that attention and the
/// optimal transport see different costs, in `[0, 1]` RGB.
fn pair(h: usize, w: usize) -> (NormalizedImage, NormalizedImage) {
    let image = |shift: usize| {
        let mut rgb = Vec::with_capacity(h * w * 3);
        for y in 0..h {
            for x in 0..w {
                let stripe = if ((x + shift) / 3 + y / 5).is_multiple_of(2) { 0.8 } else { 0.2 };
                rgb.extend([stripe, y as f32 / h as f32, (x as f32 / w as f32) * 0.5]);
            }
        }
        NormalizedImage::from_unit_rgb(&rgb, w, h).expect("valid image")
    };
    (image(0), image(2))
}

fn assert_shapes_and_finite(p: &Prediction, h: usize, w: usize, what: &str) {
    assert_eq!((p.height, p.width), (h, w), "{what}: output size");
    assert_eq!(p.disparity.len(), h * w, "{what}: disparity length");
    assert_eq!(p.occlusion.len(), h * w, "{what}: occlusion length");
    assert!(p.disparity.iter().chain(&p.occlusion).all(|v| v.is_finite()), "{what}: non-finite output");
    assert!(p.occlusion.iter().all(|&o| (0.0..=1.0).contains(&o)), "{what}: occlusion outside [0, 1]");
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()))
}

#[test]
fn every_level_predicts_every_size_and_agrees_with_portable() {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/syn-136x212-L2/weights.safetensors");
    let model = Model::load(&weights, Backend::Native).expect("fixture weights");
    let levels = Isa::available();
    eprintln!("levels: {}", levels.iter().map(|l| l.name()).collect::<Vec<_>>().join(", "));
    for (h, w) in sizes() {
        let (left, right) = pair(h, w);
        let mut portable: Option<Prediction> = None;
        for &isa in &levels {
            let what = format!("{h}×{w} at {isa}");
            let at_level = model.clone().with_isa(isa.level()).expect("an available level");
            let p = at_level.predict_normalized(&left, &right).unwrap_or_else(|e| panic!("{what}: {e}"));
            assert_shapes_and_finite(&p, h, w, &what);
            match &portable {
                None => portable = Some(p),
                Some(base) => {
                    let scale = base.disparity.iter().fold(1f32, |m, v| m.max(v.abs()));
                    let d = max_diff(&p.disparity, &base.disparity);
                    assert!(d <= LEVEL_REL_TOL * scale, "{what}: disparity differs from portable by {d}");
                    let o = max_diff(&p.occlusion, &base.occlusion);
                    assert!(o <= LEVEL_REL_TOL, "{what}: occlusion differs from portable by {o}");
                }
            }
        }
    }
}
