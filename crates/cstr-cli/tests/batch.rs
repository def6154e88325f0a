//! `cstr-cli predict` on many pairs: benchmark layouts, two folders, list files, `{name}`
//! templates under `--output-dir`, and depth / point clouds from a Middlebury calib.txt.

mod common;

use std::path::Path;

use common::*;
use cstr_core::formats::{kitti, pfm};

fn copy_pair(left: &Path, right: &Path) {
    for (from, to) in [("left.png", left), ("right.png", right)] {
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(fixture().join(from), to).unwrap();
    }
}

fn weights() -> String {
    path(&fixture().join("weights.safetensors")).to_string()
}

/// `cstr-cli predict` on the folders `root/L` and `root/R`, outputs under `out_dir`.
fn predict_folders(root: &Path, out_dir: &Path, extra: &[&str]) -> std::process::Output {
    let (w, left, right) = (weights(), root.join("L"), root.join("R"));
    let mut args = vec!["predict", "--weights", &w, path(&left), path(&right), "--output-dir", path(out_dir)];
    args.extend_from_slice(extra);
    cli(&args)
}

#[test]
fn kitti_layout_writes_templated_outputs_per_pair() {
    let root = scratch("batch-kitti");
    for name in ["000001_10.png", "000002_10.png"] {
        copy_pair(&root.join("training/image_2").join(name), &root.join("training/image_3").join(name));
    }
    let out_dir = root.join("out");
    let out = cli(&[
        "predict",
        "--weights",
        &weights(),
        path(&root.join("training")),
        "--output-dir",
        path(&out_dir),
        "--disparity",
        "{name}.png",
        "--occlusion",
        "{name}_occ.png",
        "--color",
        "{name}_color.png",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("2 pair(s) in"), "timing summary: {}", stderr(&out));
    assert_eq!(
        files_in(&out_dir),
        [
            "000001_10.png",
            "000001_10_color.png",
            "000001_10_occ.png",
            "000002_10.png",
            "000002_10_color.png",
            "000002_10_occ.png"
        ]
    );
    let (reference, _) = reference(&fixture());
    let got = kitti::read_disparity(&out_dir.join("000002_10.png")).unwrap();
    for (got, want) in got.disparity.iter().zip(&reference) {
        assert!((got - kitti::encode_value(*want) as f32 / 256.0).abs() <= 1.0 / 256.0 + 1e-6);
    }
}

/// Templates may name subfolders of `--output-dir`, fixed or per pair: they are made as needed.
#[test]
fn templates_with_subfolders_get_their_folders() {
    let root = scratch("batch-subfolders");
    copy_pair(&root.join("L/a.png"), &root.join("R/a.png"));
    copy_pair(&root.join("L/b.png"), &root.join("R/b.png"));
    let out_dir = root.join("out");
    let out = predict_folders(&root, &out_dir, &["--disparity", "disp/{name}.pfm", "--occlusion", "{name}/occ.png"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(files_in(&out_dir), ["a", "b", "disp"]);
    assert_eq!(files_in(&out_dir.join("disp")), ["a.pfm", "b.pfm"]);
    assert_eq!(files_in(&out_dir.join("b")), ["occ.png"]);
    assert_disparity_close(&pfm::read(&out_dir.join("disp/b.pfm")).unwrap().data, &reference(&fixture()).0);
}

#[test]
fn two_folders_and_a_list_default_to_pfm() {
    let root = scratch("batch-folders");
    copy_pair(&root.join("L/a.png"), &root.join("R/a.png"));
    copy_pair(&root.join("L/b.png"), &root.join("R/only_left_has_b.png"));
    let out_dir = root.join("out");
    let out = predict_folders(&root, &out_dir, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(files_in(&out_dir), ["a.pfm"], "only pairs present in both folders run");
    assert_disparity_close(&pfm::read(&out_dir.join("a.pfm")).unwrap().data, &reference(&fixture()).0);

    let list = root.join("pairs.txt");
    std::fs::write(&list, "# left right\nL/a.png R/a.png\nL/b.png R/only_left_has_b.png\n").unwrap();
    let list_out = root.join("list_out");
    let out = cli(&[
        "predict",
        "--weights",
        &weights(),
        "--list",
        path(&list),
        "--output-dir",
        path(&list_out),
        "--disparity",
        "{name}.npy",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(files_in(&list_out), ["a.npy", "b.npy"]);
}

#[test]
fn middlebury_scene_with_calib_gives_depth_and_point_cloud() {
    let root = scratch("batch-mb");
    let scene = root.join("Synthetic");
    copy_pair(&scene.join("im0.png"), &scene.join("im1.png"));
    let calib = "cam0=[500 0 100; 0 500 60; 0 0 1]\ncam1=[500 0 110; 0 500 60; 0 0 1]\ndoffs=10\nbaseline=120\n\
                 width=212\nheight=136\nndisp=64\n";
    std::fs::write(scene.join("calib.txt"), calib).unwrap();
    let out_dir = root.join("out");
    let out = cli(&[
        "predict",
        "--weights",
        &weights(),
        path(&scene),
        "--calib",
        path(&scene.join("calib.txt")),
        "--output-dir",
        path(&out_dir),
        "--disparity",
        "{name}.pfm",
        "--depth",
        "{name}_depth.pfm",
        "--ply",
        "{name}.ply",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(files_in(&out_dir), ["Synthetic.pfm", "Synthetic.ply", "Synthetic_depth.pfm"]);
    let d = pfm::read(&out_dir.join("Synthetic.pfm")).unwrap().data;
    let z = pfm::read(&out_dir.join("Synthetic_depth.pfm")).unwrap().data;
    for (d, z) in d.iter().zip(&z) {
        if *d + 10.0 > 0.0 {
            let want = 120.0 * 500.0 / (*d as f64 + 10.0);
            assert!((*z as f64 - want).abs() <= 1e-5 * want, "{z} vs {want}");
        } else {
            assert_eq!(*z, f32::INFINITY);
        }
    }
    let ply = std::fs::read(out_dir.join("Synthetic.ply")).unwrap();
    assert!(ply.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
}

#[test]
fn batch_mistakes_exit_2_before_any_work() {
    let root = scratch("batch-bad");
    copy_pair(&root.join("L/a.png"), &root.join("R/a.png"));
    copy_pair(&root.join("L/b.png"), &root.join("R/b.png"));
    let (l, r, out_dir) = (root.join("L"), root.join("R"), root.join("out"));

    let out = cli(&[
        "predict",
        "--weights",
        &weights(),
        path(&l),
        path(&r),
        "--output-dir",
        path(&out_dir),
        "--disparity",
        "same.pfm",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("{name}"), "{}", stderr(&out));

    let out = cli(&["predict", "--weights", &weights(), path(&l), path(&r)]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--output-dir"), "{}", stderr(&out));

    // With --fail-fast, a missing input stops the run before any work.
    let list = root.join("list.txt");
    std::fs::write(&list, "L/a.png R/a.png\nL/b.png R/gone.png\n").unwrap();
    let w = weights();
    let list_run = |extra: &[&str]| {
        let mut args = vec!["predict", "--weights", &w, "--list", path(&list), "--output-dir", path(&out_dir)];
        args.extend_from_slice(extra);
        cli(&args)
    };
    let out = list_run(&["--fail-fast"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("gone.png"), "{}", stderr(&out));
    assert!(!out_dir.exists(), "nothing was written");
    // Without it, the missing pair is reported and the other one runs.
    let out = list_run(&[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("failed: pair `b`") && stderr(&out).contains("gone.png"), "{}", stderr(&out));
    assert_eq!(files_in(&out_dir), ["a.pfm"]);
}

/// Three pairs `a`, `b`, `c` in two folders, `b`'s right image corrupt.
fn folders_with_a_corrupt_pair(root: &Path) -> (String, String) {
    for name in ["a", "b", "c"] {
        copy_pair(&root.join(format!("L/{name}.png")), &root.join(format!("R/{name}.png")));
    }
    std::fs::write(root.join("R/b.png"), b"not a png").unwrap();
    (path(&root.join("L")).to_string(), path(&root.join("R")).to_string())
}

#[test]
fn a_corrupt_pair_is_reported_and_the_others_go_on() {
    let root = scratch("batch-corrupt");
    let (l, r) = folders_with_a_corrupt_pair(&root);
    let out_dir = root.join("out");
    let out = cli(&["predict", "--weights", &weights(), &l, &r, "--output-dir", path(&out_dir)]);
    assert_eq!(out.status.code(), Some(2));
    let message = stderr(&out);
    assert!(message.contains("failed: pair `b`: ") && message.contains("b.png: cannot decode image"), "{message}");
    assert!(message.contains("2 pair(s) in") && message.contains("1 failed"), "summary: {message}");
    assert!(message.contains("error: 1 of 3 pair(s) failed: b"), "{message}");
    assert_eq!(files_in(&out_dir), ["a.pfm", "c.pfm"], "no half-written or temporary file of b");
    let want = reference(&fixture()).0;
    assert_disparity_close(&pfm::read(&out_dir.join("c.pfm")).unwrap().data, &want);

    // --fail-fast keeps the old behaviour: stop at b, never run c.
    let fast_dir = root.join("fast");
    let out = cli(&["predict", "--weights", &weights(), &l, &r, "--output-dir", path(&fast_dir), "--fail-fast"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("pair `b`"), "{}", stderr(&out));
    assert_eq!(files_in(&fast_dir), ["a.pfm"]);
}

/// A right image whose 65-byte PNG header declares 60000 × 60000 pixels (3.6 Gpx, about 43 GB as
/// the network's f32 input) is refused from its header, reported, and the other pairs go on.
#[test]
fn a_pair_declaring_a_huge_image_is_reported_and_the_others_go_on() {
    let root = scratch("batch-huge");
    let (l, r) = folders_with_a_corrupt_pair(&root);
    let hostile = fixture().join("../hostile/60000x60000.png");
    std::fs::copy(hostile, root.join("R/b.png")).unwrap();
    let out_dir = root.join("out");
    let out = cli(&["predict", "--weights", &weights(), &l, &r, "--output-dir", path(&out_dir)]);
    assert_eq!(out.status.code(), Some(2));
    let message = stderr(&out);
    assert!(
        message.contains("failed: pair `b`: ") && message.contains("60000x60000 is 3600000000 pixels, over the limit"),
        "{message}"
    );
    assert!(message.contains("error: 1 of 3 pair(s) failed: b"), "{message}");
    assert_eq!(files_in(&out_dir), ["a.pfm", "c.pfm"]);
}

#[test]
fn skip_existing_resumes_a_run_without_redoing_finished_pairs() {
    let root = scratch("batch-resume");
    let (l, r) = folders_with_a_corrupt_pair(&root);
    let out_dir = root.join("out");
    let w = weights();
    let run = |extra: &[&str]| {
        let mut args = vec!["predict", "--weights", &w, &l, &r, "--output-dir", path(&out_dir)];
        args.extend_from_slice(&["--disparity", "{name}.pfm", "--occlusion", "{name}_occ.png"]);
        args.extend_from_slice(extra);
        cli(&args)
    };
    assert_eq!(run(&[]).status.code(), Some(2));
    assert_eq!(files_in(&out_dir), ["a.pfm", "a_occ.png", "c.pfm", "c_occ.png"]);
    // A marker in a's disparity shows whether a resumed run writes it again; c lost one output.
    std::fs::write(out_dir.join("a.pfm"), b"marker").unwrap();
    std::fs::remove_file(out_dir.join("c_occ.png")).unwrap();
    copy_pair(&root.join("L/b.png"), &root.join("R/b.png")); // b repaired

    let out = run(&["--skip-existing"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("2 pair(s) in") && stderr(&out).contains("1 skipped"), "{}", stderr(&out));
    assert_eq!(std::fs::read(out_dir.join("a.pfm")).unwrap(), b"marker", "a was skipped");
    assert_eq!(files_in(&out_dir), ["a.pfm", "a_occ.png", "b.pfm", "b_occ.png", "c.pfm", "c_occ.png"]);
    assert_disparity_close(&pfm::read(&out_dir.join("b.pfm")).unwrap().data, &reference(&fixture()).0);

    let again = run(&["--skip-existing"]);
    assert!(again.status.success(), "{}", stderr(&again));
    assert!(stderr(&again).contains("0 pair(s) in") && stderr(&again).contains("3 skipped"), "{}", stderr(&again));
}

/// Four pairs in `root/L` and `root/R` that each give other outputs (the fixture, its two images
/// swapped, both mirrored, and a crop), and a fifth, `e`, whose right image is corrupt.
fn distinct_pairs_and_a_corrupt_one(root: &Path) -> (String, String) {
    let open = |name: &str| image::open(fixture().join(name)).unwrap();
    let (left, right) = (open("left.png"), open("right.png"));
    let variants = [
        ("a", left.clone(), right.clone()),
        ("b", right.clone(), left.clone()),
        ("c", right.fliph(), left.fliph()),
        ("d", left.crop_imm(10, 6, 180, 120), right.crop_imm(10, 6, 180, 120)),
        ("e", left.clone(), right.clone()),
    ];
    for dir in ["L", "R"] {
        std::fs::create_dir_all(root.join(dir)).unwrap();
    }
    for (name, l, r) in variants {
        l.save(root.join(format!("L/{name}.png"))).unwrap();
        r.save(root.join(format!("R/{name}.png"))).unwrap();
    }
    std::fs::write(root.join("R/e.png"), b"not a png").unwrap();
    (path(&root.join("L")).to_string(), path(&root.join("R")).to_string())
}

/// The name and bytes of every file of `dir` (its subfolders left out).
fn read_all(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let files = files_in(dir).into_iter().filter(|name| dir.join(name).is_file());
    files.map(|name| (name.clone(), std::fs::read(dir.join(&name)).unwrap())).collect()
}

/// `--jobs 3` writes the files `--jobs 1` writes, byte for byte; the bad pair is reported and
/// the others go on; `--skip-existing` resumes with jobs as without.
#[test]
fn several_pairs_in_flight_write_the_same_bytes() {
    let root = scratch("batch-jobs");
    let (l, r) = distinct_pairs_and_a_corrupt_one(&root);
    let w = weights();
    let run = |out_dir: &Path, extra: &[&str]| {
        let mut args = vec!["predict", "--weights", &w, &l, &r, "--output-dir", path(out_dir)];
        args.extend_from_slice(&[
            "--disparity",
            "{name}.pfm",
            "--occlusion",
            "{name}_occ.png",
            "--color",
            "c/{name}.png",
        ]);
        args.extend_from_slice(extra);
        cli(&args)
    };
    let (one_dir, three_dir) = (root.join("one"), root.join("three"));
    let one = run(&one_dir, &["--jobs", "1", "--threads", "2"]);
    let three = run(&three_dir, &["--jobs", "3", "--threads", "3"]);
    for (out, plan) in [(&one, "1 at once on 2 thread(s) each"), (&three, "3 at once on 1 thread(s) each")] {
        let message = stderr(out);
        assert_eq!(out.status.code(), Some(2), "{message}");
        assert!(message.contains("failed: pair `e`: ") && message.contains("e.png: cannot decode image"), "{message}");
        assert!(message.contains("4 pair(s) in") && message.contains("1 failed"), "summary: {message}");
        assert!(message.contains(plan), "summary: {message}");
        assert!(message.contains("error: 1 of 5 pair(s) failed: e"), "{message}");
    }
    let names = ["a", "b", "c", "d"];
    let mut want: Vec<String> = names.iter().flat_map(|n| [format!("{n}.pfm"), format!("{n}_occ.png")]).collect();
    want.push("c".into()); // the colour images' folder
    want.sort();
    assert_eq!(files_in(&three_dir), want);
    assert_eq!(read_all(&three_dir), read_all(&one_dir));
    assert_eq!(read_all(&three_dir.join("c")), read_all(&one_dir.join("c")));
    assert_eq!(files_in(&three_dir.join("c")).len(), 4);
    let disparity = |name: &str| std::fs::read(one_dir.join(format!("{name}.pfm"))).unwrap();
    assert!(names.iter().all(|n| *n == "a" || disparity(n) != disparity("a")), "each pair's outputs differ");

    // Resumed with jobs: a marker stays, a lost output is made again, the fixed pair runs.
    std::fs::write(three_dir.join("a.pfm"), b"marker").unwrap();
    std::fs::remove_file(three_dir.join("c_occ.png")).unwrap();
    std::fs::copy(root.join("R/a.png"), root.join("R/e.png")).unwrap();
    let resumed = run(&three_dir, &["--jobs", "3", "--threads", "3", "--skip-existing"]);
    let message = stderr(&resumed);
    assert!(resumed.status.success(), "{message}");
    assert!(message.contains("2 pair(s) in") && message.contains("3 skipped"), "{message}");
    assert!(message.contains("2 at once on 1 thread(s) each"), "no more jobs than pairs left: {message}");
    assert_eq!(std::fs::read(three_dir.join("a.pfm")).unwrap(), b"marker", "a was skipped");
    assert_eq!(std::fs::read(three_dir.join("c_occ.png")).unwrap(), std::fs::read(one_dir.join("c_occ.png")).unwrap());
    // e, repaired, is a's pair again: a's bytes.
    assert_eq!(std::fs::read(three_dir.join("e.pfm")).unwrap(), std::fs::read(one_dir.join("a.pfm")).unwrap());
}

#[test]
fn jobs_must_be_at_least_one() {
    let root = scratch("batch-jobs-zero");
    copy_pair(&root.join("L/a.png"), &root.join("R/a.png"));
    let out = predict_folders(&root, &root.join("out"), &["--jobs", "0"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--jobs: the number of pairs at once must be at least 1"), "{}", stderr(&out));
}
