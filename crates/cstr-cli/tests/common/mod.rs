//! Helpers shared by the CLI integration tests: the committed fixture, scratch folders, running
//! the built binary, and the tolerance checks against the float64 reference.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Output;

use cstr_core::StateDict;

pub const DISPARITY_REL_TOL: f32 = 1e-5;
pub const OCCLUSION_ABS_TOL: f32 = 1e-5;

/// A KITTI `calib_cam_to_cam.txt` (the colour pair's rows and a few others): focal length
/// 721.5377 px, `P_rect_02[0][3]` 44.85728 and `P_rect_03[0][3]` −339.5242.
pub fn kitti_calib() -> PathBuf {
    fixture().join("../kitti_calib_cam_to_cam.txt")
}

pub fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../cstr-core/tests/fixtures/syn-136x212-L2")
}

/// `../shared` next to the worktree, when present.
pub fn shared() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("note: {} not found; skipping", dir.display());
        None
    }
}

/// A fresh, empty scratch folder for one test, removed when the test is done with it (kept
/// when the test fails, for a look).
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = PathBuf;

    fn deref(&self) -> &PathBuf {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

pub fn scratch(tag: &str) -> Scratch {
    let dir = std::env::temp_dir().join(format!("cstr-cli-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    Scratch(dir)
}

pub fn cli(args: &[&str]) -> Output {
    cli_with_env(args, &[])
}

/// `cstr-cli` with extra environment variables set for the child only. Where `CSTR_CLI_RUNNER`
/// names a program (`qemu-aarch64`, set by scripts/test-aarch64.sh: a cross-built test runs
/// under QEMU, and the host cannot start an aarch64 binary by itself), the binary runs through it.
pub fn cli_with_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let binary = env!("CARGO_BIN_EXE_cstr-cli");
    let mut command = match std::env::var_os("CSTR_CLI_RUNNER").filter(|runner| !runner.is_empty()) {
        Some(runner) => {
            let mut command = std::process::Command::new(runner);
            command.arg(binary);
            command
        }
        None => std::process::Command::new(binary),
    };
    command.args(args).envs(env.iter().copied());
    command.output().expect("run cstr-cli")
}

pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The warning line for weights marked random (the committed fixture's), which precedes a run's
/// own output on stderr.
pub fn is_random_weights_warning(line: &str) -> bool {
    line.starts_with("warning: ") && line.contains(": these weights are random (")
}

pub fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

pub fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The reference outputs of a golden folder (`disp_pred_f64`, `occ_pred_f64`).
pub fn reference(dir: &Path) -> (Vec<f32>, Vec<f32>) {
    let io = StateDict::from_safetensors_file(&dir.join("io.safetensors")).unwrap();
    (io.get("disp_pred_f64").unwrap().data.clone(), io.get("occ_pred_f64").unwrap().data.clone())
}

pub fn max_abs_diff(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len(), "sizes differ");
    got.iter().zip(want).fold(0f32, |m, (g, w)| m.max((g - w).abs()))
}

pub fn assert_disparity_close(got: &[f32], want: &[f32]) {
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    let diff = max_abs_diff(got, want);
    assert!(diff <= DISPARITY_REL_TOL * scale, "disparity max|Δ| {diff} > {DISPARITY_REL_TOL} × {scale}");
}

pub fn assert_occlusion_close(got: &[f32], want: &[f32]) {
    let diff = max_abs_diff(got, want);
    assert!(diff <= OCCLUSION_ABS_TOL, "occlusion max|Δ| {diff} > {OCCLUSION_ABS_TOL}");
}

/// Files left in a folder (none must be left after a failed run).
pub fn files_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}
