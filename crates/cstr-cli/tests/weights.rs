//! `cstr-cli convert` and `cstr-cli info`.

mod common;

use common::*;

fn checkpoints() -> std::path::PathBuf {
    fixture().join("../checkpoints")
}

#[test]
fn info_reports_layers_parameters_dtype_and_size() {
    let weights = fixture().join("weights.safetensors");
    let out = cli(&["info", path(&weights)]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    let size = std::fs::metadata(&weights).unwrap().len();
    assert!(text.contains("attention layers: 2"), "{text}");
    assert!(text.contains("parameters:       3032435"), "{text}");
    assert!(text.contains("F32 (374 tensors)"), "{text}");
    assert!(text.contains(&format!("{size} bytes")), "{text}");
}

/// `info` lists every engine, and says which ones this build lacks and the feature each needs.
#[test]
fn info_lists_the_engines_and_which_are_not_built() {
    let out = cli(&["info", path(&fixture().join("weights.safetensors"))]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    let line = |name: &str| {
        let found = text.lines().find(|l| l.trim_start().starts_with(&format!("{name} ")));
        found.unwrap_or_else(|| panic!("no `{name}` engine line: {text}")).to_string()
    };
    assert!(!line("native").contains("not in this build"), "{text}");
    for burn in ["flex", "ndarray"] {
        let refused = line(burn).contains("not in this build (rebuild with --features burn)");
        assert_eq!(refused, !cfg!(feature = "burn"), "{text}");
    }
    let refused = line("wgpu").contains("not in this build (rebuild with --features wgpu)");
    assert_eq!(refused, !cfg!(feature = "wgpu"), "{text}");
}

#[test]
fn info_on_a_non_weights_file_exits_2() {
    let out = cli(&["info", path(&fixture().join("left.png"))]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("left.png") && stderr(&out).contains("safetensors"), "{}", stderr(&out));
}

#[test]
fn convert_refuses_a_non_cstr_checkpoint_and_writes_nothing() {
    let dir = scratch("convert-bad");
    let out_file = dir.join("out.safetensors");
    let out = cli(&["convert", path(&checkpoints().join("not_cstr.pth")), path(&out_file)]);
    assert_eq!(out.status.code(), Some(2));
    let err = stderr(&out);
    assert!(err.contains("missing tensors") && err.contains("backbone.in_conv.0.weight"), "{err}");
    assert!(files_in(&dir).is_empty());
}

/// An output folder that does not exist is the error, before the checkpoint is read (here it
/// does not exist either), and named as the output's own.
#[test]
fn convert_checks_its_output_folder_first() {
    let dir = scratch("convert-no-folder");
    let out_file = dir.join("no/such/dir/out.safetensors");
    let out = cli(&["convert", path(&dir.join("missing.pth")), path(&out_file)]);
    assert_eq!(out.status.code(), Some(2));
    let err = stderr(&out);
    assert!(err.starts_with(&format!("error: {}: No such file", out_file.display())), "{err}");
    assert!(!err.contains("missing.pth"), "{err}");
    assert!(files_in(&dir).is_empty());
}

#[test]
fn convert_then_predict_reproduces_the_golden_checkpoint_outputs() {
    let Some(shared) = shared() else { return };
    let set = shared.join("golden/syn-130x250-L1");
    if !set.join("checkpoint.pth.tar").is_file() {
        eprintln!("note: no golden checkpoint; skipping");
        return;
    }
    let dir = scratch("convert-golden");
    let weights = dir.join("cstr.safetensors");
    let out = cli(&["convert", path(&set.join("checkpoint.pth.tar")), path(&weights)]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(text.contains("attention layers: 1") && text.contains("- optimizer"), "{text}");

    let disp = dir.join("disp.pfm");
    let occ = dir.join("occ.pfm");
    let out = cli(&[
        "predict",
        "--weights",
        path(&weights),
        path(&set.join("left.png")),
        path(&set.join("right.png")),
        "--disparity",
        path(&disp),
        "--occlusion",
        path(&occ),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (want_disp, want_occ) = reference(&set);
    assert_disparity_close(&cstr_core::formats::pfm::read(&disp).unwrap().data, &want_disp);
    assert_occlusion_close(&cstr_core::formats::pfm::read(&occ).unwrap().data, &want_occ);
}

/// `predict` without `--weights`, run in `cwd` with a home folder of the test's own (never the
/// real one) and, when given, `$CSTR_WEIGHTS`.
fn predict_without_weights(
    cwd: &std::path::Path,
    home: &std::path::Path,
    env: Option<&std::path::Path>,
    disp: &std::path::Path,
) -> std::process::Output {
    let dir = fixture();
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_cstr-cli"));
    cmd.current_dir(cwd).env_remove("CSTR_WEIGHTS").env_remove("XDG_DATA_HOME").env("HOME", home);
    if let Some(weights) = env {
        cmd.env("CSTR_WEIGHTS", weights);
    }
    cmd.args(["predict", path(&dir.join("left.png")), path(&dir.join("right.png")), "--disparity", path(disp)]);
    cmd.output().expect("run cstr-cli")
}

#[test]
fn weights_default_to_cstr_weights_then_the_user_data_folder() {
    let root = scratch("default-weights");
    let (work, home) = (root.join("work"), root.join("home"));
    std::fs::create_dir_all(&work).unwrap();
    let disp = root.join("d.pfm");
    // The repository's development layout is not a place a user's run looks.
    let shared = root.join("shared/weights");
    std::fs::create_dir_all(&shared).unwrap();
    std::fs::copy(fixture().join("weights.safetensors"), shared.join("cstr.safetensors")).unwrap();

    let none = predict_without_weights(&work, &home, None, &disp);
    assert_eq!(none.status.code(), Some(2));
    let message = stderr(&none);
    assert!(message.contains("no weights found"), "{message}");
    assert!(message.contains("CSTR_WEIGHTS (not set)"), "{message}");
    assert!(message.contains(path(&home.join(".local/share/cstr-rs"))), "the data folder is named: {message}");
    assert!(!disp.exists());

    let from_env = predict_without_weights(&work, &home, Some(&fixture().join("weights.safetensors")), &disp);
    assert!(from_env.status.success(), "{}", stderr(&from_env));
    assert_disparity_close(&cstr_core::formats::pfm::read(&disp).unwrap().data, &reference(&fixture()).0);
    std::fs::remove_file(&disp).unwrap();

    let data = home.join(".local/share/cstr-rs");
    std::fs::create_dir_all(&data).unwrap();
    std::fs::copy(fixture().join("weights.safetensors"), data.join("cstr.safetensors")).unwrap();
    let from_data = predict_without_weights(&work, &home, None, &disp);
    assert!(from_data.status.success(), "{}", stderr(&from_data));
    assert!(disp.exists());
}
