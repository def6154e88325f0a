//! bf16 against ground truth on trained weights: `../shared/weights/synthetic-590it.safetensors`
//! (peaked attention) on `../shared/data/SYNTH/` (12 scenes, 192×384, exact ground truth, Scene
//! Flow layout), through `cstr-cli eval` and `cstr-cli predict` as a user runs them: f32 at the
//! highest level, then bf16 on every bf16 path this CPU has. Each path must keep EPE ≤ f32's +
//! 0.05 px and occlusion IoU ≥ f32's − 0.01 (issue 34's bound); the bf16-vs-f32 disparity
//! differences (mean, p99, max over all pixels) are printed beside them for docs/engines.md.
//! Release builds only (a debug build would take many minutes); skips with a message when
//! `../shared` is absent.

mod common;

use std::path::{Path, PathBuf};

use common::*;
use cstr_core::formats::pfm;
use cstr_core::{Isa, Precision};

const EPE_SLACK_PX: f64 = 0.05;
const IOU_SLACK: f64 = 0.01;

/// The paths to measure: (label, isa, precision).
fn paths() -> Vec<(String, Isa, Precision)> {
    let top = Isa::available().into_iter().last().expect("portable at least");
    let mut all = vec![(format!("f32 {top}"), top, Precision::F32)];
    for isa in Isa::available().into_iter().filter(|isa| Precision::Bf16.runs_at(*isa)) {
        let dot = isa.bf16_dot().expect("a bf16 level");
        all.push((format!("bf16 {isa} ({dot})"), isa, Precision::Bf16));
    }
    all
}

/// `eval`'s totals (EPE, IoU) and `predict`'s disparity files for one path.
fn run(weights: &Path, data: &Path, out: &Path, isa: Isa, precision: Precision) -> (f64, f64, PathBuf) {
    let (isa, precision) = (isa.name(), precision.name());
    let json = out.join(format!("{precision}-{isa}.json"));
    let common = ["--weights", path(weights), "--isa", isa, "--precision", precision];
    let eval = cli(&[&["eval"][..], &common, &["--dataset", "sceneflow", path(data), "--json", path(&json)]].concat());
    assert!(eval.status.success(), "eval {precision} {isa}: {}", stderr(&eval));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let (epe, iou) = (report["total"]["epe"].as_f64().unwrap(), report["total"]["occ_iou"].as_f64().unwrap());
    let disp = out.join(format!("{precision}-{isa}"));
    let images = data.join("RGB_cleanpass");
    let args = [&["predict"][..], &common, &[path(&images), "--output-dir", path(&disp), "--disparity", "{name}.pfm"]];
    let predict = cli(&args.concat());
    assert!(predict.status.success(), "predict {precision} {isa}: {}", stderr(&predict));
    (epe, iou, disp)
}

/// |bf16 − f32| over every pixel of every scene: mean, 99th percentile, max.
fn differences(f32_dir: &Path, bf16_dir: &Path) -> (f64, f32, f32, usize) {
    let mut names: Vec<PathBuf> = std::fs::read_dir(f32_dir).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    let mut diffs = Vec::new();
    for file in &names {
        let (a, b) = (pfm::read(file).unwrap(), pfm::read(&bf16_dir.join(file.file_name().unwrap())).unwrap());
        assert_eq!(a.data.len(), b.data.len(), "{}", file.display());
        diffs.extend(a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()));
    }
    assert!(!diffs.is_empty(), "no disparities in {}", f32_dir.display());
    diffs.sort_by(f32::total_cmp);
    let mean = diffs.iter().map(|&d| d as f64).sum::<f64>() / diffs.len() as f64;
    let p99 = diffs[(diffs.len() - 1) * 99 / 100];
    (mean, p99, *diffs.last().unwrap(), names.len())
}

#[test]
fn bf16_keeps_epe_and_occlusion_iou_on_trained_weights_on_every_bf16_path() {
    if cfg!(debug_assertions) {
        eprintln!("skipped: run with --release (a debug build takes many minutes on 12 scenes)");
        return;
    }
    let Some(shared) = shared() else { return };
    let (weights, data) = (shared.join("weights/synthetic-590it.safetensors"), shared.join("data/SYNTH"));
    if !weights.is_file() || !data.is_dir() {
        eprintln!("skipped: {} or {} not found", weights.display(), data.display());
        return;
    }
    let paths = paths();
    if paths.len() == 1 {
        eprintln!("skipped: this CPU has no bf16 dot product (AVX512-BF16, AMX-BF16 or FEAT_BF16)");
        return;
    }
    let out = scratch("bf16-accuracy");
    let mut results = paths.iter().map(|(label, isa, precision)| (label, run(&weights, &data, &out, *isa, *precision)));
    let (f32_label, (f32_epe, f32_iou, f32_dir)) = results.next().unwrap();
    eprintln!("{f32_label}: EPE {f32_epe:.4} px, occlusion IoU {f32_iou:.4}");
    for (label, (epe, iou, dir)) in results {
        let (mean, p99, max, scenes) = differences(&f32_dir, &dir);
        eprintln!(
            "{label}: EPE {epe:.4} px ({:+.4}), occlusion IoU {iou:.4} ({:+.4}); |bf16 − f32| over {scenes} scenes: mean {mean:.4} px, p99 {p99:.4} px, max {max:.3} px",
            epe - f32_epe,
            iou - f32_iou
        );
        assert!(mean > 0.0, "{label}: identical to f32, so the bf16 kernels did not run");
        assert!(epe <= f32_epe + EPE_SLACK_PX, "{label}: EPE {epe} over f32's {f32_epe} + {EPE_SLACK_PX}");
        assert!(iou >= f32_iou - IOU_SLACK, "{label}: IoU {iou} under f32's {f32_iou} − {IOU_SLACK}");
    }
}
