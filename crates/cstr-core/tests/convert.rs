//! Checkpoint conversion: the official training checkpoint converts and reproduces the golden
//! outputs; a non-CSTR checkpoint is refused naming the missing tensors; a pickle that would run
//! a command is read as data and never executed.

use std::path::{Path, PathBuf};

use cstr_core::{Backend, Error, Model, NormalizedImage, StateDict, convert_checkpoint};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn checkpoints() -> PathBuf {
    root().join("tests/fixtures/checkpoints")
}

fn scratch(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cstr-convert-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0f32, |m, x| m.max(x.abs()))
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()))
}

#[test]
fn official_training_checkpoint_converts_and_reproduces_golden_outputs() {
    let set = root().join("../../../shared/golden/syn-130x250-L1");
    let checkpoint = set.join("checkpoint.pth.tar");
    if !checkpoint.is_file() {
        eprintln!("note: {} not found; skipping", checkpoint.display());
        return;
    }
    let out = scratch("golden").join("cstr.safetensors");
    let report = convert_checkpoint(&checkpoint, &out).unwrap();
    assert_eq!(report.num_layers, 1);
    for entry in ["optimizer", "epoch", "lr_scheduler", "best_pred"] {
        assert!(report.dropped.iter().any(|d| d == entry), "{entry} not reported dropped: {:?}", report.dropped);
    }
    assert!(report.dropped.iter().any(|d| d.ends_with(".num_batches_tracked")));

    // Same parameters as the official state dict in safetensors form.
    let official = StateDict::from_safetensors_file(&set.join("weights.safetensors")).unwrap();
    let converted = StateDict::from_safetensors_file(&out).unwrap();
    // Converted weights are real weights: the converter never writes the random-weights marker.
    assert_eq!(converted.random_weights(), None);
    assert_eq!(report.num_parameters, official.num_parameters());
    assert_eq!(converted.num_parameters(), official.num_parameters());
    for (key, tensor) in converted.tensors() {
        assert_eq!(official.get(key), Some(tensor), "{key} differs from the official weights");
    }

    let model = Model::load(&out, Backend::Native).unwrap();
    let left = NormalizedImage::from_image(&image::open(set.join("left.png")).unwrap());
    let right = NormalizedImage::from_image(&image::open(set.join("right.png")).unwrap());
    let pred = model.predict_normalized(&left, &right).unwrap();
    let io = StateDict::from_safetensors_file(&set.join("io.safetensors")).unwrap();
    let (disp, occ) = (&io.get("disp_pred_f64").unwrap().data, &io.get("occ_pred_f64").unwrap().data);
    let disp_diff = max_diff(&pred.disparity, disp);
    assert!(disp_diff <= 1e-5 * max_abs(disp), "disparity max|Δ| {disp_diff}");
    assert!(max_diff(&pred.occlusion, occ) <= 1e-5);
}

#[test]
fn non_cstr_checkpoint_is_refused_listing_missing_tensors() {
    let out = scratch("mlp").join("out.safetensors");
    let err = convert_checkpoint(&checkpoints().join("not_cstr.pth"), &out).unwrap_err();
    let Error::MissingTensors { keys } = &err else {
        panic!("expected MissingTensors, got {err}");
    };
    assert!(keys.iter().any(|k| k.starts_with("backbone.in_conv.0.weight")), "{keys:?}");
    assert!(keys.iter().any(|k| k.starts_with("transformer.self_attn_layers.0.")), "{keys:?}");
    assert!(!out.exists(), "nothing is written for a refused checkpoint");
}

#[test]
fn pickle_with_a_command_is_read_as_data_and_never_run() {
    let marker = Path::new("/tmp/cstr-pickle-was-executed");
    let _ = std::fs::remove_file(marker);
    let out = scratch("evil").join("out.safetensors");
    let result = convert_checkpoint(&checkpoints().join("malicious.pth.tar"), &out);
    assert!(!marker.exists(), "the pickle's os.system call was executed");
    // Its state dict is the small MLP: refused as not CSTR, nothing written.
    assert!(matches!(result, Err(Error::MissingTensors { .. }) | Err(Error::BadCheckpoint { .. })), "{result:?}");
    assert!(!out.exists());
    let (dict, dropped) = cstr_core::convert::read_checkpoint(&checkpoints().join("malicious.pth.tar")).unwrap();
    assert_eq!(dict.get("fc1.weight").unwrap().data, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5]);
    assert_eq!(dict.get("fc1.bias").unwrap().shape, vec![2]);
    assert_eq!(dropped, ["best_pred", "bn.num_batches_tracked", "epoch", "payload"]);
}

#[test]
fn missing_or_non_checkpoint_files_are_errors_naming_the_file() {
    let dir = scratch("junk");
    let junk = dir.join("junk.pth");
    std::fs::write(&junk, b"definitely not a checkpoint").unwrap();
    for path in [junk.clone(), dir.join("absent.pth")] {
        let err = convert_checkpoint(&path, &dir.join("out.safetensors")).unwrap_err().to_string();
        assert!(err.contains(path.file_name().unwrap().to_str().unwrap()), "{err}");
    }
    assert!(!dir.join("out.safetensors").exists());
}

#[test]
fn half_bfloat16_and_double_tensors_become_f32() {
    let (dict, dropped) = cstr_core::convert::read_checkpoint(&checkpoints().join("dtypes.pth")).unwrap();
    assert!(dropped.is_empty(), "{dropped:?}");
    assert_eq!(dict.get("half").unwrap().data, vec![1.5, -2.25]);
    assert_eq!(dict.get("bfloat16").unwrap().data, vec![1.5, -2.25]);
    assert_eq!(dict.get("double").unwrap().data, vec![0.1f64 as f32, 1e-3f64 as f32]);
    assert_eq!(dict.get("double").unwrap().shape, vec![2]);
}
