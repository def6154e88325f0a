//! Input handling of the public API: batches, sizes the network cannot take, size mismatches,
//! colour types and determinism — on the committed fixture's weights.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use cstr_core::{Backend, Error, Model, NormalizedImage};
use image::{DynamicImage, RgbImage};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/syn-136x212-L2").join(name)
}

fn model() -> &'static Model {
    static MODEL: OnceLock<Model> = OnceLock::new();
    MODEL.get_or_init(|| Model::load(fixture("weights.safetensors"), Backend::Native).expect("fixture weights"))
}

fn pair() -> (NormalizedImage, NormalizedImage) {
    let load = |n: &str| NormalizedImage::from_image(&image::open(fixture(n)).unwrap());
    (load("left.png"), load("right.png"))
}

/// A textured image of the given size.
fn textured(w: u32, h: u32, shift: u32) -> DynamicImage {
    DynamicImage::ImageRgb8(RgbImage::from_fn(w, h, |x, y| {
        let v = ((x + shift) * 37 + y * 11) % 251;
        image::Rgb([v as u8, (v * 3 % 256) as u8, (255 - v) as u8])
    }))
}

#[test]
fn batch_results_equal_single_results() {
    let (l, r) = pair();
    let pairs = vec![(l.clone(), r.clone()), (r.clone(), l.clone())];
    let batch = model().predict_batch(&pairs).unwrap();
    assert_eq!(batch[0], model().predict_normalized(&l, &r).unwrap());
    assert_eq!(batch[1], model().predict_normalized(&r, &l).unwrap());
    assert_ne!(batch[0].disparity, batch[1].disparity);
}

#[test]
fn repeated_runs_are_bit_identical() {
    let (l, r) = pair();
    let a = model().predict_normalized(&l, &r).unwrap();
    let b = model().predict_normalized(&l, &r).unwrap();
    assert_eq!(a, b);
}

#[test]
fn images_below_the_network_minimum_are_padded_and_cropped_back() {
    for (w, h) in [(40, 30), (1, 1), (200, 60)] {
        let out = model().predict(&textured(w, h, 3), &textured(w, h, 0)).unwrap();
        assert_eq!((out.width, out.height), (w as usize, h as usize));
        assert_eq!(out.disparity.len(), (w * h) as usize);
        assert_eq!(out.occlusion.len(), (w * h) as usize);
        let (lw, lh) = ((w as usize).div_ceil(4), (h as usize).div_ceil(4));
        assert_eq!((out.low_res_width, out.low_res_height), (lw, lh));
        assert_eq!(out.disparity_low_res.len(), lw * lh);
        assert!(out.disparity.iter().chain(&out.occlusion).all(|v| v.is_finite()), "{w}x{h}");
        assert!(out.occlusion.iter().all(|&o| (0.0..=1.0).contains(&o)));
    }
}

#[test]
fn a_padded_image_matches_the_same_image_padded_by_hand() {
    // 100×90 runs at 121×121: the result must be the crop of running the edge-padded image.
    let (w, h) = (100usize, 90usize);
    let (l, r) = (textured(w as u32, h as u32, 4), textured(w as u32, h as u32, 0));
    let small = model().predict(&l, &r).unwrap();
    let pad = |img: &DynamicImage| {
        let src = img.to_rgb8();
        DynamicImage::ImageRgb8(RgbImage::from_fn(121, 121, |x, y| {
            *src.get_pixel(x.min(w as u32 - 1), y.min(h as u32 - 1))
        }))
    };
    let big = model().predict(&pad(&l), &pad(&r)).unwrap();
    for y in 0..h {
        assert_eq!(&small.disparity[y * w..(y + 1) * w], &big.disparity[y * 121..y * 121 + w], "row {y}");
    }
}

#[test]
fn pairs_of_different_sizes_are_refused_naming_both_sizes() {
    let err = model().predict(&textured(130, 125, 0), &textured(131, 125, 0)).unwrap_err();
    assert!(matches!(err, Error::SizeMismatch { left_w: 130, left_h: 125, right_w: 131, right_h: 125 }));
    let msg = err.to_string();
    assert!(msg.contains("130x125") && msg.contains("131x125"), "{msg}");
}

#[test]
fn gray_rgba_and_16_bit_inputs_give_the_rgb8_result() {
    let (w, h) = (130, 124);
    let rgb = textured(w, h, 0).to_rgb8();
    let gray = DynamicImage::ImageLuma8(image::imageops::grayscale(&rgb));
    let gray_rgb = DynamicImage::ImageRgb8(DynamicImage::ImageLuma8(image::imageops::grayscale(&rgb)).to_rgb8());
    let want = model().predict(&gray_rgb, &gray_rgb).unwrap();
    assert_eq!(model().predict(&gray, &gray).unwrap(), want);

    let rgba = DynamicImage::ImageRgba8(DynamicImage::ImageRgb8(rgb.clone()).to_rgba8());
    let deep = DynamicImage::ImageRgb16(DynamicImage::ImageRgb8(rgb.clone()).to_rgb16());
    let want = model().predict(&DynamicImage::ImageRgb8(rgb.clone()), &DynamicImage::ImageRgb8(rgb)).unwrap();
    assert_eq!(model().predict(&rgba, &rgba).unwrap(), want);
    assert_eq!(model().predict(&deep, &deep).unwrap(), want);
}

#[test]
fn non_finite_float_input_is_refused() {
    let mut data = vec![0.5f32; 3 * 4 * 4];
    data[7] = f32::NAN;
    assert!(matches!(NormalizedImage::from_unit_rgb(&data, 4, 4), Err(Error::InvalidInput(_))));
}

#[test]
fn the_memory_limit_refuses_large_inputs_before_any_work() {
    let limited = model().clone().with_max_memory(Some(200 << 20));
    // 121×121 (padded) fits in 200 MB by the estimate; 1000×1000 does not.
    assert!(cstr_core::estimate_peak_bytes(40, 30) < 200 << 20);
    assert!(limited.predict(&textured(40, 30, 1), &textured(40, 30, 0)).is_ok());
    let err = limited.predict(&textured(1000, 1000, 1), &textured(1000, 1000, 0)).unwrap_err();
    match &err {
        Error::OverMemoryLimit { width: 1000, height: 1000, needed_mb, limit_mb: 200 } => {
            assert_eq!(*needed_mb, cstr_core::estimate_peak_bytes(1000, 1000).div_ceil(1 << 20));
        }
        other => panic!("unexpected {other}"),
    }
    assert!(err.to_string().contains("1000x1000"));
}

#[test]
fn results_agree_across_thread_counts() {
    // The global pool is sized by the process; a local pool of 1 thread runs the same model.
    let (l, r) = pair();
    let many = model().predict_normalized(&l, &r).unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let one = pool.install(|| model().predict_normalized(&l, &r).unwrap());
    let scale = many.disparity.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = many.disparity.iter().zip(&one.disparity).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(worst <= 1e-5 * scale, "disparity differs by {worst} between 1 and N threads");
    let worst_occ = many.occlusion.iter().zip(&one.occlusion).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(worst_occ <= 1e-5, "occlusion differs by {worst_occ}");
}

#[test]
fn jpeg_inputs_give_a_result() {
    let dir = std::env::temp_dir().join(format!("cstr-jpeg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (lp, rp) = (dir.join("l.jpg"), dir.join("r.jpg"));
    textured(130, 125, 2).save(&lp).unwrap();
    textured(130, 125, 0).save(&rp).unwrap();
    let (l, r) = (cstr_core::load_image(&lp).unwrap(), cstr_core::load_image(&rp).unwrap());
    let out = model().predict_normalized(&l, &r).unwrap();
    assert_eq!((out.width, out.height), (130, 125));
    assert!(out.disparity.iter().all(|v| v.is_finite()));
    std::fs::remove_dir_all(&dir).ok();
}

/// The burn engine's custom operations: which form runs, and what `isa` and `with_isa` say of it.
#[test]
#[cfg(feature = "burn")]
fn custom_ops_choose_the_host_kernels_or_burn_ops_on_flex() {
    use cstr_core::burn_engine::ops::CustomOps;
    use cstr_core::{Isa, Level};

    let weights = fixture("weights.safetensors");
    let flex = Model::load(&weights, Backend::Flex).unwrap();
    assert_eq!(flex.isa(), Some(Isa::from_env().unwrap()), "host kernels by default, at the default level");
    let burn_ops = flex.with_custom_ops(CustomOps::BurnOps).unwrap();
    assert_eq!(burn_ops.isa(), None);
    let err = burn_ops.clone().with_isa(Level::Portable).unwrap_err();
    assert!(err.to_string().contains("runs burn ops only"), "{err}");
    let portable = Isa::new(Level::Portable).unwrap();
    let host = burn_ops.with_custom_ops(CustomOps::Host(portable)).unwrap();
    assert_eq!(host.isa(), Some(portable));

    let native = Model::load(&weights, Backend::Native).unwrap();
    let err = native.with_custom_ops(CustomOps::BurnOps).unwrap_err();
    assert!(matches!(err, Error::InvalidInput(_)), "{err}");
}
