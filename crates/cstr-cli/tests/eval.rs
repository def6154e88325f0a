//! `cstr-cli eval` on small benchmark folders built from the committed fixture (ground truth =
//! the reference disparity plus known offsets, with masks), and on `../shared/data` when present.

mod common;

use std::path::Path;

use common::*;
use cstr_core::formats::{GroundTruth, kitti, middlebury, pfm, png, sintel};
use cstr_core::metrics::{self, Metrics};

const WIDTH: usize = 212;
const HEIGHT: usize = 136;

/// Ground truth the tests grade against: the reference plus 0.5, 2, 4 or 10 px by pixel, so the
/// errors sit well away from the 3-px threshold. (The random weights predict negative values in
/// places; the ground truth there is ≤ 0 and, as in the benchmarks, not evaluated.)
fn offset_truth(reference: &[f32]) -> Vec<f32> {
    reference.iter().enumerate().map(|(i, d)| d + [0.5, 2.0, 4.0, 10.0][i % 4]).collect()
}

fn copy_pair(left: &Path, right: &Path) {
    std::fs::create_dir_all(left.parent().unwrap()).unwrap();
    std::fs::create_dir_all(right.parent().unwrap()).unwrap();
    std::fs::copy(fixture().join("left.png"), left).unwrap();
    std::fs::copy(fixture().join("right.png"), right).unwrap();
}

fn run_eval(dataset: &str, dir: &Path, json: &Path) -> serde_json::Value {
    let weights = fixture().join("weights.safetensors");
    let out = cli(&["eval", "--weights", path(&weights), "--dataset", dataset, path(dir), "--json", path(json)]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stdout(&out).contains("total (1 images)"), "{}", stdout(&out));
    serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap()
}

/// The report matches metrics of the reference prediction (which ours equals to 1e-5 relative).
fn assert_report(report: &serde_json::Value, name: &str, want: &Metrics) {
    let image = &report["images"][0];
    assert_eq!(image["name"], name);
    assert_eq!(image["n_valid"].as_u64().unwrap() as usize, want.n_valid);
    let close = |key: &str, value: f64, tol: f64| {
        let got = image[key].as_f64().unwrap_or(f64::NAN);
        assert!((got - value).abs() <= tol, "{key}: {got} vs {value}");
        assert_eq!(report["total"][key], image[key], "one image: total = the image");
    };
    close("epe", want.epe, 1e-2);
    close("px3", want.px3, 1e-9);
    close("d1", want.d1, 1e-3);
    match want.occ_iou {
        Some(iou) => close("occ_iou", iou, 1e-3),
        None => assert!(image["occ_iou"].is_null()),
    }
}

#[test]
fn middlebury_layout_with_mask_and_unknown_pixels() {
    let root = scratch("eval-mb");
    let scene = root.join("trainingQ/Synthetic");
    copy_pair(&scene.join("im0.png"), &scene.join("im1.png"));
    let (reference, reference_occ) = reference(&fixture());
    let mut truth = offset_truth(&reference);
    for d in truth.iter_mut().step_by(13) {
        *d = f32::INFINITY;
    }
    pfm::write(&scene.join("disp0GT.pfm"), WIDTH, HEIGHT, &truth).unwrap();
    let mask: Vec<u8> = (0..WIDTH * HEIGHT)
        .map(|i| {
            if i % 7 == 0 {
                128
            } else if i % 11 == 0 {
                0
            } else {
                255
            }
        })
        .collect();
    std::fs::write(scene.join("mask0nocc.png"), png::encode_gray8(WIDTH, HEIGHT, mask.clone()).unwrap()).unwrap();

    let valid: Vec<bool> = (0..truth.len()).map(|i| truth[i].is_finite() && mask[i] != 0).collect();
    let occluded: Vec<bool> = mask.iter().map(|m| *m == 128).collect();
    let want = metrics::compute(&reference, &truth, Some(&valid), Some(&reference_occ), Some(&occluded));
    // pixels left: finite, known, not occluded, positive (random weights give negative disparities)
    let expected_valid =
        (0..truth.len()).filter(|&i| i % 13 != 0 && i % 7 != 0 && i % 11 != 0 && truth[i] > 0.0).count();
    assert_eq!(want.n_valid, expected_valid);
    let report = run_eval("middlebury", &root, &root.join("report.json"));
    assert_report(&report, "Synthetic", &want);
}

/// A `--json` report that could not be written at the end is refused before any pair runs:
/// before the weights are read (here they do not exist), and nothing is left in its folder.
#[test]
fn an_unwritable_json_report_is_refused_before_any_work() {
    let root = scratch("eval-json-refused");
    let scene = root.join("trainingQ/Synthetic");
    copy_pair(&scene.join("im0.png"), &scene.join("im1.png"));
    pfm::write(&scene.join("disp0GT.pfm"), WIDTH, HEIGHT, &reference(&fixture()).0).unwrap();
    let eval = |json: &Path| {
        let weights = root.join("missing.safetensors");
        cli(&["eval", "--weights", path(&weights), "--dataset", "middlebury", path(&root), "--json", path(json)])
    };
    let out = eval(&root.join("no/such/dir/report.json"));
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("no/such/dir/report.json: No such file or directory"), "{}", stderr(&out));
    assert!(stdout(&out).is_empty(), "no pair ran: {}", stdout(&out));
    let out = eval(&root.join("report.json"));
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("missing.safetensors"), "then the weights are read: {}", stderr(&out));
    assert_eq!(files_in(&root), ["trainingQ"]);
}

#[test]
fn kitti_layout_with_noc_ground_truth_gives_occlusion() {
    let root = scratch("eval-kitti");
    let train = root.join("training");
    copy_pair(&train.join("image_2/000000_10.png"), &train.join("image_3/000000_10.png"));
    let (reference, reference_occ) = reference(&fixture());
    let mut truth = offset_truth(&reference);
    for d in truth.iter_mut().step_by(5) {
        *d = f32::NAN; // no ground truth
    }
    std::fs::create_dir_all(train.join("disp_occ_0")).unwrap();
    std::fs::create_dir_all(train.join("disp_noc_0")).unwrap();
    kitti::write_disparity(&train.join("disp_occ_0/000000_10.png"), WIDTH, HEIGHT, &truth).unwrap();
    let noc: Vec<f32> = truth.iter().enumerate().map(|(i, d)| if i % 3 == 0 { f32::NAN } else { *d }).collect();
    kitti::write_disparity(&train.join("disp_noc_0/000000_10.png"), WIDTH, HEIGHT, &noc).unwrap();

    let GroundTruth { disparity, valid, .. } = kitti::read_disparity(&train.join("disp_occ_0/000000_10.png")).unwrap();
    let occluded: Vec<bool> = (0..disparity.len()).map(|i| valid[i] && i % 3 == 0).collect();
    let want = metrics::compute(&reference, &disparity, Some(&valid), Some(&reference_occ), Some(&occluded));
    assert_eq!(want.n_valid, (0..disparity.len()).filter(|&i| i % 5 != 0 && i % 3 != 0 && disparity[i] > 0.0).count());
    let report = run_eval("kitti2015", &root, &root.join("report.json"));
    assert_report(&report, "000000_10", &want);
}

#[test]
fn sceneflow_layout_with_occlusion_png() {
    let root = scratch("eval-sf");
    copy_pair(&root.join("RGB_cleanpass/left/0006.png"), &root.join("RGB_cleanpass/right/0006.png"));
    let (reference, reference_occ) = reference(&fixture());
    let truth = offset_truth(&reference);
    std::fs::create_dir_all(root.join("disparity/left")).unwrap();
    std::fs::create_dir_all(root.join("occlusion/left")).unwrap();
    pfm::write(&root.join("disparity/left/0006.pfm"), WIDTH, HEIGHT, &truth).unwrap();
    let occluded: Vec<bool> = (0..truth.len()).map(|i| (i / WIDTH).is_multiple_of(4)).collect();
    let occ_png =
        png::encode_gray8(WIDTH, HEIGHT, occluded.iter().map(|o| if *o { 255 } else { 0 }).collect()).unwrap();
    std::fs::write(root.join("occlusion/left/0006.png"), occ_png).unwrap();
    let want = metrics::compute(&reference, &truth, None, Some(&reference_occ), Some(&occluded));
    assert_eq!(want.n_valid, (0..truth.len()).filter(|&i| !occluded[i] && truth[i] > 0.0).count());
    let report = run_eval("sceneflow", &root, &root.join("report.json"));
    assert_report(&report, "0006", &want);
}

#[test]
fn sintel_layout_with_scene_folders() {
    let root = scratch("eval-sintel");
    let training = root.join("training");
    copy_pair(
        &training.join("clean_left/alley_1/frame_0001.png"),
        &training.join("clean_right/alley_1/frame_0001.png"),
    );
    let (reference, reference_occ) = reference(&fixture());
    let truth = offset_truth(&reference);
    std::fs::create_dir_all(training.join("disparities/alley_1")).unwrap();
    std::fs::create_dir_all(training.join("occlusions/alley_1")).unwrap();
    sintel::write_disparity(&training.join("disparities/alley_1/frame_0001.png"), WIDTH, HEIGHT, &truth).unwrap();
    // the truth as the 24-bit PNG stores it
    let stored = sintel::read_disparity(&training.join("disparities/alley_1/frame_0001.png")).unwrap().data;
    let occluded: Vec<bool> = (0..truth.len()).map(|i| (i % WIDTH).is_multiple_of(5)).collect();
    let occ_png =
        png::encode_gray8(WIDTH, HEIGHT, occluded.iter().map(|o| if *o { 255 } else { 0 }).collect()).unwrap();
    std::fs::write(training.join("occlusions/alley_1/frame_0001.png"), occ_png).unwrap();
    let want = metrics::compute(&reference, &stored, None, Some(&reference_occ), Some(&occluded));
    assert!(want.n_valid > 0);
    let report = run_eval("sintel", &root, &root.join("report.json"));
    assert_report(&report, "alley_1/frame_0001", &want);
}

/// A sample whose ground truth cannot be read (here a PFM header declaring 100000 × 100000
/// floats with no data) is reported, the others are still graded, and the run exits 2 naming it.
#[test]
fn a_hostile_ground_truth_file_is_reported_and_the_other_samples_go_on() {
    let root = scratch("eval-hostile");
    for scene in ["Good", "Hostile"] {
        let dir = root.join("trainingQ").join(scene);
        copy_pair(&dir.join("im0.png"), &dir.join("im1.png"));
    }
    let (reference, _) = reference(&fixture());
    let truth = offset_truth(&reference);
    pfm::write(&root.join("trainingQ/Good/disp0GT.pfm"), WIDTH, HEIGHT, &truth).unwrap();
    std::fs::write(root.join("trainingQ/Hostile/disp0GT.pfm"), b"Pf\n100000 100000\n-1.0\n").unwrap();
    let weights = fixture().join("weights.safetensors");
    let json = root.join("report.json");
    let out =
        cli(&["eval", "--weights", path(&weights), "--dataset", "middlebury", path(&root), "--json", path(&json)]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let err = stderr(&out);
    assert!(err.contains("failed: pair `Hostile`") && err.contains("needs 40000000000 data bytes"), "{err}");
    assert!(err.contains("1 of 2 pair(s) failed: Hostile"), "{err}");
    assert!(stdout(&out).contains("total (1 images)"), "{}", stdout(&out));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(report["images"][0]["name"], "Good");
    assert_eq!(report["failed"], serde_json::json!(["Hostile"]));
    let valid: Vec<bool> = truth.iter().map(|d| d.is_finite()).collect();
    let want = metrics::compute(&reference, &truth, Some(&valid), None, None);
    assert_eq!(report["images"][0]["n_valid"].as_u64().unwrap() as usize, want.n_valid);
}

#[test]
fn eval_on_a_folder_without_ground_truth_exits_2() {
    let root = scratch("eval-empty");
    let weights = fixture().join("weights.safetensors");
    let out = cli(&["eval", "--weights", path(&weights), "--dataset", "middlebury", path(&root)]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("no images with ground truth"), "{}", stderr(&out));
}

/// The real Middlebury sample (741×497, about 20 s with the random fixture weights on 2 cores).
#[test]
fn real_middlebury_sample_counts_the_right_pixels() {
    let Some(shared) = shared() else { return };
    let scene = shared.join("data/MIDDLEBURY_2014/trainingQ/Motorcycle");
    if !scene.is_dir() {
        eprintln!("note: no Middlebury sample; skipping");
        return;
    }
    let gt = middlebury::read_ground_truth(&scene.join("disp0GT.pfm")).unwrap();
    let (_, _, mask) = middlebury::read_mask(&scene.join("mask0nocc.png")).unwrap();
    let expected = (0..gt.disparity.len())
        .filter(|&i| gt.valid[i] && gt.disparity[i] > 0.0 && mask[i] == middlebury::MaskClass::NonOccluded)
        .count();
    let dir = scratch("eval-real");
    let json = dir.join("mb.json");
    let weights = fixture().join("weights.safetensors");
    let out = cli(&[
        "eval",
        "--weights",
        path(&weights),
        "--dataset",
        "middlebury",
        path(&shared.join("data/MIDDLEBURY_2014")),
        "--json",
        path(&json),
        "--limit",
        "1",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(report["images"][0]["name"], "Motorcycle");
    assert_eq!(report["total"]["n_valid"].as_u64().unwrap() as usize, expected);
    let iou = report["total"]["occ_iou"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&iou));
}
