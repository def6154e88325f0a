//! What the CLI tells about itself and its weights: `--version` (version, commit, engines and
//! features of the build), and the one-line warning for weights whose file marks them random.

mod common;

use std::path::{Path, PathBuf};

use common::*;
use cstr_core::StateDict;
use cstr_core::formats::pfm;

/// The fixture's weights, rewritten by the converter's writer: the same tensors, no marker.
fn unmarked_weights(dir: &Path) -> PathBuf {
    let dict = StateDict::from_safetensors_file(&fixture().join("weights.safetensors")).unwrap();
    assert!(dict.random_weights().is_some(), "the committed fixture must carry the random-weights marker");
    let out = dir.join("unmarked.safetensors");
    std::fs::write(&out, dict.to_safetensors_bytes().unwrap()).unwrap();
    out
}

/// The warning lines of a run's stderr that name `weights` as random.
fn random_warnings(out: &std::process::Output, weights: &Path) -> usize {
    let needle = format!("warning: {}: these weights are random", weights.display());
    stderr(out).lines().filter(|line| line.starts_with(&needle)).count()
}

/// A one-scene Middlebury folder of the fixture's pair, ground truth 1 px everywhere.
fn middlebury_scene(root: &Path) {
    let scene = root.join("trainingQ/Fixture");
    std::fs::create_dir_all(&scene).unwrap();
    std::fs::copy(fixture().join("left.png"), scene.join("im0.png")).unwrap();
    std::fs::copy(fixture().join("right.png"), scene.join("im1.png")).unwrap();
    pfm::write(&scene.join("disp0GT.pfm"), 212, 136, &vec![1.0; 212 * 136]).unwrap();
}

#[test]
fn predict_eval_and_info_warn_once_on_marked_weights_and_never_on_others() {
    let dir = scratch("random-warning");
    let marked = fixture().join("weights.safetensors");
    let unmarked = unmarked_weights(&dir);
    middlebury_scene(&dir.join("mb"));
    let (left, right) = (fixture().join("left.png"), fixture().join("right.png"));
    for (weights, want) in [(&marked, 1), (&unmarked, 0)] {
        let disparity = dir.join("d.pfm");
        let runs = [
            cli(&["predict", "--weights", path(weights), path(&left), path(&right), "--disparity", path(&disparity)]),
            cli(&["eval", "--weights", path(weights), "--dataset", "middlebury", path(&dir.join("mb"))]),
            cli(&["info", path(weights)]),
        ];
        for out in &runs {
            assert!(out.status.success(), "{}", stderr(out));
            assert_eq!(random_warnings(out, weights), want, "{}: {}", weights.display(), stderr(out));
        }
        let info = stdout(&runs[2]);
        let marker_line = info.lines().find(|l| l.starts_with("random weights:")).expect("info tells");
        assert_eq!(marker_line.contains("golden set syn-136x212-L2"), want == 1, "{info}");
    }
}

#[test]
fn version_tells_the_version_the_commit_and_the_engines_built() {
    let out = cli(&["--version"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    let field = |name: &str| {
        let line = text.lines().find(|l| l.starts_with(name)).unwrap_or_else(|| panic!("no `{name}` in {text}"));
        line[name.len()..].trim().to_owned()
    };
    assert_eq!(text.lines().next(), Some(format!("cstr-cli {}", env!("CARGO_PKG_VERSION")).as_str()));
    // Built from this checkout: its HEAD (the tests are built with the binary, from one tree).
    let head = std::process::Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned());
    match head {
        Some(head) => assert_eq!(field("commit:"), head),
        None => {
            eprintln!("note: not a git checkout: the commit is checked to say so");
            assert!(field("commit:").starts_with("unknown"), "{text}");
        }
    }
    let built: Vec<&str> = cstr_core::Backend::ALL.iter().filter(|b| b.is_built()).map(|b| b.name()).collect();
    assert_eq!(field("engines:"), built.join(", "));
    assert!(built.contains(&"native"));
    let wgpu = if cstr_core::Backend::Wgpu.is_built() { "on" } else { "off" };
    assert_eq!(field("features:"), format!("wgpu {wgpu}"));
}
