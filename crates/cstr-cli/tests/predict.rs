//! `cstr-cli predict` on the committed fixture: outputs in every format match the float64
//! reference, and bad input exits 2 with one line naming the problem and leaves no file.

mod common;

use std::path::Path;

use common::*;
use cstr_core::formats::{kitti, npy, pfm};

fn predict(extra: &[&str]) -> std::process::Output {
    let dir = fixture();
    let (weights, left, right) = (dir.join("weights.safetensors"), dir.join("left.png"), dir.join("right.png"));
    let mut args = vec!["predict", "--weights", path(&weights), path(&left), path(&right)];
    args.extend_from_slice(extra);
    cli(&args)
}

#[test]
fn pfm_and_npy_outputs_match_the_reference() {
    let out_dir = scratch("pfm");
    let (disp, occ) = (out_dir.join("disp.pfm"), out_dir.join("occ.npy"));
    let out = predict(&["--disparity", path(&disp), "--occlusion", path(&occ)]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (want_disp, want_occ) = reference(&fixture());
    let got = pfm::read(&disp).unwrap();
    assert_eq!((got.width, got.height), (212, 136));
    assert_disparity_close(&got.data, &want_disp);
    let got_occ = npy::read(&occ).unwrap();
    assert_eq!((got_occ.width, got_occ.height), (212, 136));
    assert_occlusion_close(&got_occ.data, &want_occ);
    assert_eq!(files_in(&out_dir), ["disp.pfm", "occ.npy"], "no temporary files are left");
}

#[test]
#[cfg(feature = "burn")]
fn ndarray_backend_with_threads_matches_the_reference() {
    let out_dir = scratch("ndarray");
    let disp = out_dir.join("disp.npy");
    let out = predict(&["--backend", "ndarray", "--threads", "2", "--disparity", path(&disp)]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_disparity_close(&npy::read(&disp).unwrap().data, &reference(&fixture()).0);
}

#[test]
fn bf16_precision_runs_where_supported_and_is_refused_elsewhere() {
    let out_dir = scratch("bf16");
    let disp = out_dir.join("disp.pfm");
    let out = predict(&["--precision", "bf16", "--disparity", path(&disp)]);
    if !cstr_core::Precision::Bf16.is_supported() {
        assert_bad_input(&out, "a CPU with a bf16 dot product: AVX512-BF16");
        assert!(files_in(&out_dir).is_empty());
        return;
    }
    assert!(out.status.success(), "{}", stderr(&out));
    // Not the parity bar (see the core's bf16 test): close to the reference, and not equal.
    let (got, want) = (pfm::read(&disp).unwrap().data, reference(&fixture()).0);
    let mean = got.iter().zip(&want).map(|(g, w)| (g - w).abs() as f64).sum::<f64>() / want.len() as f64;
    assert!(mean > 0.0 && mean < 3.0, "bf16 disparity mean |Δ| {mean} px");
}

/// A level without a bf16 dot product (`portable`; `avx2` on x86-64) refuses bf16, naming
/// what it needs, and writes nothing: no emulation.
#[test]
fn bf16_at_a_level_without_a_bf16_dot_product_is_refused() {
    let avx2 = cstr_core::Isa::new(cstr_core::Level::Avx2).is_ok();
    for level in ["portable", if avx2 { "avx2" } else { "portable" }] {
        let out_dir = scratch(&format!("bf16-{level}"));
        let out = predict(&["--isa", level, "--precision", "bf16", "--disparity", path(&out_dir.join("d.pfm"))]);
        assert_bad_input(&out, "an instruction-set level with a bf16 dot product");
        assert!(files_in(&out_dir).is_empty());
    }
}

/// A build without the burn engine refuses its backends, naming the feature, and writes nothing.
#[test]
#[cfg(not(feature = "burn"))]
fn burn_backends_without_the_feature_are_refused() {
    for backend in ["flex", "ndarray"] {
        let out_dir = scratch(&format!("{backend}-missing"));
        let out = predict(&["--backend", backend, "--disparity", path(&out_dir.join("d.pfm"))]);
        assert_bad_input(&out, &format!("the {backend} backend is not in this build"));
        assert_bad_input(&out, "rebuild with the `burn` cargo feature");
        assert!(files_in(&out_dir).is_empty());
    }
}

#[test]
#[cfg(not(feature = "wgpu"))]
fn wgpu_backend_without_the_feature_is_refused() {
    let out_dir = scratch("wgpu-missing");
    let out = predict(&["--backend", "wgpu", "--disparity", path(&out_dir.join("d.pfm"))]);
    assert_bad_input(&out, "rebuild with the `wgpu` cargo feature");
    assert!(files_in(&out_dir).is_empty());
}

#[test]
#[cfg(feature = "burn")]
fn bf16_on_a_burn_backend_is_refused() {
    let out_dir = scratch("bf16-flex");
    let out = predict(&["--backend", "flex", "--precision", "bf16", "--disparity", path(&out_dir.join("d.pfm"))]);
    assert_bad_input(&out, "bf16 precision runs on the native engine only");
    assert!(files_in(&out_dir).is_empty());
}

#[test]
fn kitti_png_and_occlusion_png_encodings() {
    let out_dir = scratch("png");
    let (disp, occ, prob, color) =
        (out_dir.join("d.png"), out_dir.join("o.png"), out_dir.join("p.png"), out_dir.join("c.png"));
    let out = predict(&["--disparity", path(&disp), "--occlusion", path(&occ), "--color", path(&color)]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (want_disp, want_occ) = reference(&fixture());
    let gt = kitti::read_disparity(&disp).unwrap();
    for (i, (got, want)) in gt.disparity.iter().zip(&want_disp).enumerate() {
        let expected = kitti::encode_value(*want) as f32 / 256.0;
        // the reference and our prediction may straddle a rounding boundary: one code step
        assert!((got - expected).abs() <= 1.0 / 256.0 + 1e-6, "pixel {i}: {got} vs {expected}");
    }
    let mask = image::open(&occ).unwrap().to_luma8().into_raw();
    let disagree = mask.iter().zip(&want_occ).filter(|(m, o)| (**m == 255) != (**o > 0.5)).count();
    let near_half = want_occ.iter().filter(|o| (**o - 0.5).abs() < 1e-5).count();
    assert!(disagree <= near_half, "{disagree} pixels thresholded differently");
    assert!(mask.iter().all(|v| *v == 0 || *v == 255));

    let out = predict(&["--occlusion", path(&prob), "--occlusion-prob"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let levels = image::open(&prob).unwrap().to_luma8().into_raw();
    for (level, o) in levels.iter().zip(&want_occ) {
        assert!((*level as f32 - o * 255.0).abs() <= 0.5 + 1e-3, "{level} vs {}", o * 255.0);
    }
    let rgb = image::open(&color).unwrap().to_rgb8();
    assert_eq!(rgb.dimensions(), (212, 136));
}

#[test]
fn depth_and_point_cloud_from_focal_and_baseline() {
    let out_dir = scratch("depth");
    let (disp, depth, ply) = (out_dir.join("d.pfm"), out_dir.join("z.pfm"), out_dir.join("cloud.ply"));
    let out = predict(&[
        "--disparity",
        path(&disp),
        "--depth",
        path(&depth),
        "--ply",
        path(&ply),
        "--focal",
        "500",
        "--baseline",
        "0.1",
        "--doffs",
        "2",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (d, z) = (pfm::read(&disp).unwrap().data, pfm::read(&depth).unwrap().data);
    for (d, z) in d.iter().zip(&z) {
        if *d + 2.0 > 0.0 {
            let want = 0.1 * 500.0 / (*d as f64 + 2.0);
            assert!((*z as f64 - want).abs() <= 1e-6 * want.max(1.0), "{z} vs {want}");
        }
    }
    let bytes = std::fs::read(&ply).unwrap();
    let header_end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = String::from_utf8_lossy(&bytes[..header_end]);
    let count: usize = header.lines().find_map(|l| l.strip_prefix("element vertex ")).unwrap().parse().unwrap();
    assert!(count > 0 && count <= 212 * 136);
    assert_eq!(bytes.len() - header_end, count * 15);
}

/// A KITTI calibration file gives depth in metres: focal 721.5377 px, baseline (44.85728 +
/// 339.5242) / 721.5377 m.
#[test]
fn depth_from_a_kitti_calibration_file() {
    let out_dir = scratch("depth-kitti");
    let (disp, depth, kitti) = (out_dir.join("d.pfm"), out_dir.join("z.pfm"), kitti_calib());
    let out = predict(&["--disparity", path(&disp), "--depth", path(&depth), "--calib", path(&kitti)]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (d, z) = (pfm::read(&disp).unwrap().data, pfm::read(&depth).unwrap().data);
    let focal_times_baseline = 44.85728 + 339.5242;
    let mut checked = 0;
    for (d, z) in d.iter().zip(&z) {
        if *d > 0.0 {
            let want = focal_times_baseline / *d as f64;
            assert!((*z as f64 - want).abs() <= 1e-6 * want, "{z} vs {want}");
            checked += 1;
        } else {
            assert_eq!(*z, f32::INFINITY);
        }
    }
    assert!(checked > 1000, "{checked} pixels with positive disparity");

    let calib = out_dir.join("calib_velo_to_cam.txt");
    std::fs::write(&calib, "Tr_velo_to_cam: 1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    let out = predict(&["--disparity", path(&disp), "--depth", path(&depth), "--calib", path(&calib)]);
    assert_bad_input(&out, "neither a Middlebury calib.txt");
}

/// With `--skip-existing`, one pair whose outputs all exist is skipped before the weights are
/// read (here they do not exist); with one output missing, it runs.
#[test]
fn skip_existing_skips_a_finished_single_pair_before_loading() {
    let out_dir = scratch("skip-single");
    let (disp, occ) = (out_dir.join("d.pfm"), out_dir.join("o.png"));
    std::fs::write(&disp, b"done before").unwrap();
    let dir = fixture();
    let weights = out_dir.join("missing.safetensors");
    let run = || {
        let (l, r) = (dir.join("left.png"), dir.join("right.png"));
        let outputs = ["--disparity", path(&disp), "--occlusion", path(&occ)];
        cli(&[&["predict", "--weights", path(&weights), path(&l), path(&r), "--skip-existing"], &outputs[..]].concat())
    };
    assert_bad_input(&run(), "missing.safetensors");
    std::fs::write(&occ, b"done before").unwrap();
    let out = run();
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("skipped: the outputs are already there"), "{}", stderr(&out));
    assert_eq!(std::fs::read(&disp).unwrap(), b"done before");
}

fn assert_bad_input(out: &std::process::Output, needle: &str) {
    assert_eq!(out.status.code(), Some(2), "stderr: {}", stderr(out));
    // The fixture's weights are marked random: that warning is a line of its own, before the error.
    let err = stderr(out).lines().filter(|l| !is_random_weights_warning(l)).collect::<Vec<_>>().join("\n");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    assert!(err.contains(needle), "`{needle}` not in: {err}");
}

#[test]
fn bad_inputs_exit_2_and_leave_no_output() {
    let out_dir = scratch("bad");
    let disp = out_dir.join("disp.pfm");
    let dir = fixture();
    let (weights, left) = (dir.join("weights.safetensors"), dir.join("left.png"));

    let missing = out_dir.join("missing.png");
    let out = cli(&["predict", "--weights", path(&weights), path(&left), path(&missing), "--disparity", path(&disp)]);
    assert_bad_input(&out, "missing.png");

    let garbage = out_dir.join("garbage.png");
    std::fs::write(&garbage, b"\x89PNG not an image").unwrap();
    let out = cli(&["predict", "--weights", path(&weights), path(&left), path(&garbage), "--disparity", path(&disp)]);
    assert_bad_input(&out, "garbage.png");

    let small = out_dir.join("small.png");
    image::open(&left).unwrap().crop_imm(0, 0, 200, 130).save(&small).unwrap();
    let out = cli(&["predict", "--weights", path(&weights), path(&left), path(&small), "--disparity", path(&disp)]);
    assert_bad_input(&out, "200x130");

    let out = cli(&["predict", "--weights", path(&left), path(&left), path(&left), "--disparity", path(&disp)]);
    assert_bad_input(&out, "left.png");

    let mlp = out_dir.join("mlp.safetensors");
    let mut dict = cstr_core::StateDict::new();
    dict.insert("fc.weight", cstr_core::HostTensor::new(vec![2], vec![1.0, 2.0]));
    std::fs::write(&mlp, dict.to_safetensors_bytes().unwrap()).unwrap();
    let out = cli(&["predict", "--weights", path(&mlp), path(&left), path(&left), "--disparity", path(&disp)]);
    assert_bad_input(&out, "mlp.safetensors: weights: missing tensors");
    std::fs::remove_file(&mlp).unwrap();

    let out = predict(&["--threads", "0", "--disparity", path(&disp)]);
    assert_bad_input(&out, "thread");

    // An argument error: clap's usage message (several lines), exit 2.
    let out = predict(&["--precision", "fp16", "--disparity", path(&disp)]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("unknown precision `fp16` (expected f32 or bf16)"), "{}", stderr(&out));

    let out = predict(&["--disparity", path(&out_dir.join("disp.tiff"))]);
    assert_bad_input(&out, "disp.tiff");

    let out = predict(&["--disparity", path(&disp), "--depth", path(&out_dir.join("z.pfm"))]);
    assert_bad_input(&out, "--calib");

    let out = predict(&["--disparity", path(&disp), "--occlusion", path(&out_dir.join("no/such/dir/occ.png"))]);
    assert_bad_input(&out, "occ.png");

    std::fs::remove_file(&garbage).unwrap();
    std::fs::remove_file(&small).unwrap();
    assert!(files_in(&out_dir).is_empty(), "left behind: {:?}", files_in(&out_dir));
}

#[test]
fn colour_range_and_occluded_pixels_are_black() {
    let out_dir = scratch("color");
    let color = out_dir.join("c.png");
    // A range far above every disparity puts each visible pixel at the cold end of the map.
    let out = predict(&["--color", path(&color), "--max-disparity", "1e9"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (_, want_occ) = reference(&fixture());
    let rgb = image::open(&color).unwrap().to_rgb8();
    let cold_end = [35u8, 23, 27]; // Turbo at 0
    for (pixel, occ) in rgb.pixels().zip(&want_occ) {
        if (occ - 0.5).abs() > 1e-5 {
            let want = if *occ > 0.5 { [0, 0, 0] } else { cold_end };
            assert_eq!(pixel.0, want, "occlusion {occ}");
        }
    }
    let out = predict(&["--color", path(&color), "--max-disparity", "-1"]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn every_subcommand_has_help_with_an_example() {
    for command in ["predict", "eval", "convert", "info"] {
        let out = cli(&[command, "--help"]);
        assert!(out.status.success());
        let text = stdout(&out);
        assert!(text.contains("Example") && text.contains(&format!("cstr-cli {command} ")), "{command}: {text}");
    }
}

/// `predict` on every golden set's PNGs with its weights reproduces the float64 outputs, on
/// every CPU engine (the committed set always; the others when `../shared/golden` is present).
#[test]
fn every_golden_set_reproduces_the_float64_outputs_on_every_cpu_engine() {
    let mut sets = vec![fixture()];
    if let Some(shared) = shared() {
        let mut extra: Vec<_> = std::fs::read_dir(shared.join("golden"))
            .map(|entries| entries.flatten().map(|e| e.path()).filter(|p| p.join("io.safetensors").is_file()).collect())
            .unwrap_or_default();
        extra.sort();
        sets.extend(extra);
    }
    for dir in sets {
        let (want_disp, want_occ) = reference(&dir);
        let backends: &[&str] = if cfg!(feature = "burn") { &["native", "flex", "ndarray"] } else { &["native"] };
        for &backend in backends {
            let out_dir = scratch(&format!("golden-{backend}"));
            let (disp, occ) = (out_dir.join("d.pfm"), out_dir.join("o.pfm"));
            let weights = dir.join("weights.safetensors");
            let (left, right) = (dir.join("left.png"), dir.join("right.png"));
            let out = cli(&[
                "predict",
                "--weights",
                path(&weights),
                "--backend",
                backend,
                path(&left),
                path(&right),
                "--disparity",
                path(&disp),
                "--occlusion",
                path(&occ),
            ]);
            assert!(out.status.success(), "{} [{backend}]: {}", dir.display(), stderr(&out));
            assert_disparity_close(&pfm::read(&disp).unwrap().data, &want_disp);
            assert_occlusion_close(&pfm::read(&occ).unwrap().data, &want_occ);
        }
    }
}

/// A pair over `--max-memory` is refused up front with the estimate; nothing is written.
#[test]
fn inputs_over_the_memory_limit_are_refused_with_the_estimate() {
    let out_dir = scratch("max-memory");
    let disp = out_dir.join("d.pfm");
    let out = predict(&["--max-memory", "100M", "--disparity", path(&disp)]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let msg = stderr(&out);
    assert!(msg.contains("212x136") && msg.contains("MB") && msg.contains("memory limit of 100 MB"), "{msg}");
    assert!(!disp.exists());
    let ok = predict(&["--max-memory", "2G", "--disparity", path(&disp)]);
    assert!(ok.status.success(), "{}", stderr(&ok));
    let bad = predict(&["--max-memory", "lots", "--disparity", path(&disp)]);
    assert_eq!(bad.status.code(), Some(2));
}

/// An existing output is replaced only by a complete new file: a failed run leaves it as it
/// was, a successful one replaces it whole, and no temporary file is left either way.
#[test]
fn existing_outputs_are_replaced_atomically() {
    let out_dir = scratch("replace");
    let disp = out_dir.join("disp.pfm");
    std::fs::write(&disp, b"old contents").unwrap();
    let dir = fixture();
    let (weights, left) = (dir.join("weights.safetensors"), dir.join("left.png"));
    let truncated = out_dir.join("truncated.png");
    let bytes = std::fs::read(dir.join("right.png")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let out = cli(&["predict", "--weights", path(&weights), path(&left), path(&truncated), "--disparity", path(&disp)]);
    assert_bad_input(&out, "truncated.png");
    assert_eq!(std::fs::read(&disp).unwrap(), b"old contents");

    let out = predict(&["--disparity", path(&disp)]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_disparity_close(&pfm::read(&disp).unwrap().data, &reference(&fixture()).0);
    assert_eq!(files_in(&out_dir), ["disp.pfm", "truncated.png"]);
}

/// An output whose folder cannot be written (here: its "folder" is a file) is an error naming
/// the path, and nothing is written.
#[test]
fn unwritable_output_folders_are_errors_naming_the_path() {
    let out_dir = scratch("unwritable");
    let blocker = out_dir.join("not-a-folder");
    std::fs::write(&blocker, b"x").unwrap();
    let disp = blocker.join("disp.pfm");
    let out = predict(&["--disparity", path(&disp)]);
    assert_bad_input(&out, "not-a-folder");
    assert_eq!(files_in(&out_dir), ["not-a-folder"]);
}

/// An output that cannot be written (its folder is missing, or the path is a folder) is refused
/// before any work: before the weights are even read (here they do not exist, and the error is
/// the output's), and the check leaves no file behind.
#[test]
fn outputs_that_cannot_be_written_are_refused_before_any_work() {
    let out_dir = scratch("refused-early");
    let dir = fixture();
    let (left, right) = (dir.join("left.png"), dir.join("right.png"));
    let weights = out_dir.join("missing.safetensors");
    let run = |disparity: &Path| {
        cli(&["predict", "--weights", path(&weights), path(&left), path(&right), "--disparity", path(disparity)])
    };
    assert_bad_input(&run(&out_dir.join("no/such/dir/disp.pfm")), "no/such/dir/disp.pfm: No such file or directory");
    let folder = out_dir.join("taken.pfm");
    std::fs::create_dir(&folder).unwrap();
    assert_bad_input(&run(&folder), "taken.pfm: is a folder");
    // Where the output can be written, the run gets as far as the weights.
    assert_bad_input(&run(&out_dir.join("disp.pfm")), "missing.safetensors");
    assert_eq!(files_in(&out_dir), ["taken.pfm"]);
}
