//! `--isa` and `CSTR_ISA`: every level this CPU has reproduces the float64 reference, `info`
//! reports the detected level and the one in use, and a wrong level exits 2 with a message
//! that says what would be right.

mod common;

use common::*;
use cstr_core::{Isa, Level, formats::npy};

fn weights() -> String {
    path(&fixture().join("weights.safetensors")).to_string()
}

/// `cstr-cli predict` on the fixture, the disparity written to `disparity`.
fn predict(disparity: &std::path::Path, extra: &[&str], env: &[(&str, &str)]) -> std::process::Output {
    let dir = fixture();
    let (weights, left, right) = (weights(), dir.join("left.png"), dir.join("right.png"));
    let mut args = vec!["predict", "--weights", &weights, path(&left), path(&right), "--disparity", path(disparity)];
    args.extend_from_slice(extra);
    cli_with_env(&args, env)
}

fn assert_bad_input(out: &std::process::Output, needle: &str) {
    assert_eq!(out.status.code(), Some(2), "{}", stderr(out));
    assert!(stderr(out).contains(needle), "stderr lacks `{needle}`: {}", stderr(out));
}

/// The first level this machine lacks, with the features it is missing.
fn first_missing_level() -> Option<(Level, Vec<&'static str>)> {
    Level::ALL.into_iter().map(|l| (l, l.missing_features())).find(|(_, missing)| !missing.is_empty())
}

#[test]
fn every_level_this_cpu_has_reproduces_the_reference() {
    let levels: Vec<Level> = Level::ALL.into_iter().filter(|l| l.missing_features().is_empty()).collect();
    assert!(levels.contains(&Level::Portable));
    for level in levels {
        let out_dir = scratch(&format!("isa-{level}"));
        let disp = out_dir.join("d.npy");
        let out = predict(&disp, &["--isa", level.name()], &[]);
        assert!(out.status.success(), "--isa {level}: {}", stderr(&out));
        assert_disparity_close(&npy::read(&disp).unwrap().data, &reference(&fixture()).0);
    }
}

#[test]
fn info_reports_the_detected_level_and_the_one_in_use() {
    let out = cli(&["info", &weights()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let detected = Isa::detected().name();
    assert!(stdout(&out).contains(&format!("isa detected:     {detected}")), "{}", stdout(&out));
    assert!(stdout(&out).contains(&format!("isa in use:       {detected}")), "{}", stdout(&out));

    let out = cli(&["info", &weights(), "--isa", "portable"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stdout(&out).contains("isa in use:       portable"), "{}", stdout(&out));
}

#[test]
fn cstr_isa_caps_the_default_level() {
    let out = cli_with_env(&["info", &weights()], &[("CSTR_ISA", "portable")]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stdout(&out).contains("isa in use:       portable"), "{}", stdout(&out));
}

#[test]
fn a_misspelt_level_is_refused_listing_the_valid_ones() {
    let out_dir = scratch("isa-misspelt");
    let disp = out_dir.join("d.npy");
    let out = predict(&disp, &["--isa", "avx3"], &[]);
    assert_bad_input(&out, "valid: portable, avx2, avx512, amx");
    let out = predict(&disp, &[], &[("CSTR_ISA", "avx-2")]);
    assert_bad_input(
        &out,
        "CSTR_ISA=`avx-2` is not an instruction-set level (valid: portable, avx2, avx512, amx, neon)",
    );
    assert!(files_in(&out_dir).is_empty());
}

#[test]
fn a_level_this_cpu_lacks_is_refused_naming_what_is_missing() {
    let Some((level, missing)) = first_missing_level() else {
        eprintln!("skipped: this CPU has every level up to amx, so none can be refused");
        return;
    };
    let out_dir = scratch("isa-missing");
    let disp = out_dir.join("d.npy");
    let out = predict(&disp, &["--isa", level.name()], &[]);
    assert_bad_input(&out, &format!("instruction-set level {level} needs {}", missing.join(", ")));
    assert!(files_in(&out_dir).is_empty());
}

/// A level of the other architecture's ladder and what the error says it needs: `neon` on
/// x86-64, `avx2` on aarch64.
fn foreign_level() -> (&'static str, &'static str) {
    match cfg!(target_arch = "aarch64") {
        true => ("avx2", "an x86-64 CPU"),
        false => ("neon", "an aarch64 CPU with NEON"),
    }
}

#[test]
fn a_level_of_another_architecture_is_refused_naming_it() {
    let (level, needs) = foreign_level();
    let wanted = format!("instruction-set level {level} needs {needs}, which this machine lacks");
    let out_dir = scratch("isa-foreign");
    let disp = out_dir.join("d.npy");
    let out = predict(&disp, &["--isa", level], &[]);
    assert_bad_input(&out, &wanted);
    let out = predict(&disp, &[], &[("CSTR_ISA", level)]);
    assert_bad_input(&out, &wanted);
    let out = cli(&["info", &weights(), "--isa", level]);
    assert_bad_input(&out, &wanted);
    assert!(files_in(&out_dir).is_empty());
}

/// On flex the level caps the host kernels of the burn engine's custom operations.
#[test]
#[cfg(feature = "burn")]
fn a_level_on_flex_runs_its_host_kernels_at_that_level() {
    let out_dir = scratch("isa-flex");
    let disp = out_dir.join("d.npy");
    let out = predict(&disp, &["--backend", "flex", "--isa", "portable"], &[]);
    assert!(out.status.success(), "--backend flex --isa portable: {}", stderr(&out));
    assert_disparity_close(&npy::read(&disp).unwrap().data, &reference(&fixture()).0);
}
