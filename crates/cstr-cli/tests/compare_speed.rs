//! `scripts/compare-speed.sh`, the side-by-side timing that checks issue 22's targets, run on the
//! committed fixture with this build's `cstr-cli`: its limits must fail a run that is over them
//! and pass one that is under, or the targets it reports as met mean nothing.

mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::{fixture, path, stderr, stdout};

/// The script at the portable level (every CPU has it) on the fixture pair, one round, with
/// `env` added.
fn compare_speed(env: &[(&str, &str)]) -> Option<Output> {
    if !Path::new("/usr/bin/time").is_file() {
        eprintln!("skipped: the script times runs with /usr/bin/time, which this machine lacks");
        return None;
    }
    let (dir, script) = (fixture(), Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/compare-speed.sh"));
    let (weights, left, right) = (dir.join("weights.safetensors"), dir.join("left.png"), dir.join("right.png"));
    let output = Command::new("bash")
        .arg(script)
        .args([path(&weights), path(&left), path(&right), "1"])
        .env("CLI", env!("CARGO_BIN_EXE_cstr-cli"))
        .env("ENGINES", "native")
        .env("LEVELS", "portable")
        .envs(env.iter().copied())
        .output()
        .expect("run scripts/compare-speed.sh");
    Some(output)
}

/// The run's peak RSS in MB, from the summary line of `native-portable`.
fn peak_rss_mb(out: &Output) -> f64 {
    let text = stdout(out);
    let line = text
        .lines()
        .find(|l| l.starts_with("native-portable") && l.contains("peak RSS"))
        .unwrap_or_else(|| panic!("no summary line in:\n{text}"));
    let mb = line.split("peak RSS ").nth(1).and_then(|rest| rest.split(" MB").next()).expect("peak RSS field");
    mb.trim().parse().expect("peak RSS in MB")
}

#[test]
fn limits_fail_a_run_over_them() {
    // A configuration against itself is 1.0× in every round.
    let env = [("MAX_RSS", "native-portable=1"), ("MAX_RATIO", "native-portable/native-portable=0.5")];
    let Some(out) = compare_speed(&env) else { return };
    let (text, errors) = (stdout(&out), stderr(&out));
    assert_eq!(out.status.code(), Some(1), "stdout:\n{text}\nstderr:\n{errors}");
    let rss = peak_rss_mb(&out);
    assert!(rss > 1.0, "a whole predict in {rss} MB");
    assert!(
        text.contains(&format!("target native-portable peak RSS <= 1 MB: worst round {rss:.0} MB, OVER")),
        "{text}"
    );
    assert!(
        text.contains("target native-portable <= 0.5x the native-portable time: worst round 1.00x, OVER"),
        "{text}"
    );
    let over = "over target: native-portable <= 0.5x the native-portable time; native-portable peak RSS <= 1 MB";
    assert!(errors.contains(over), "{errors}");
}

#[test]
fn limits_pass_a_run_under_them() {
    let env = [("MAX_RSS", "native-portable=1024"), ("MAX_RATIO", "native-portable/native-portable=1")];
    let Some(out) = compare_speed(&env) else { return };
    let text = stdout(&out);
    assert!(out.status.success(), "stdout:\n{text}\nstderr:\n{}", stderr(&out));
    let rss = peak_rss_mb(&out);
    assert!(
        text.contains(&format!("target native-portable peak RSS <= 1024 MB: worst round {rss:.0} MB, ok")),
        "{text}"
    );
    assert!(text.contains("target native-portable <= 1x the native-portable time: worst round 1.00x, ok"), "{text}");
}

#[test]
fn a_limit_on_a_configuration_that_did_not_run_is_an_error() {
    let Some(out) = compare_speed(&[("MAX_RSS", "flex=100000")]) else { return };
    assert_eq!(out.status.code(), Some(1), "stdout:\n{}", stdout(&out));
    assert!(stderr(&out).contains("MAX_RSS names flex, but this run has no flex run"), "{}", stderr(&out));
}
