//! The format readers on the real benchmark samples in `../shared/data` (skipped when absent).

use std::path::{Path, PathBuf};

use cstr_core::formats::{kitti, middlebury, pfm};

fn data() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("note: {} not found; skipping", dir.display());
        None
    }
}

#[test]
fn kitti_2015_ground_truth() {
    let Some(data) = data() else { return };
    let gt = kitti::read_disparity(&data.join("KITTI_2015/training/disp_occ_0/000046_10.png")).unwrap();
    assert_eq!((gt.width, gt.height), (1242, 375));
    let valid: Vec<f32> = gt.disparity.iter().zip(&gt.valid).filter(|(_, v)| **v).map(|(d, _)| *d).collect();
    // KITTI ground truth is sparse (LiDAR) and covers the lower part of the image only.
    assert!(valid.len() > 10_000 && valid.len() < gt.disparity.len() / 2, "{} valid", valid.len());
    assert!(valid.iter().all(|d| *d > 0.0 && *d < 256.0));
    assert!(gt.valid[..1242 * 50].iter().all(|v| !v), "no ground truth in the sky rows");
}

#[test]
fn middlebury_2014_calib_mask_and_ground_truth() {
    let Some(data) = data() else { return };
    let scene = data.join("MIDDLEBURY_2014/trainingQ/Motorcycle");
    let calib = middlebury::read_calib(&scene.join("calib.txt")).unwrap();
    assert_eq!((calib.focal, calib.doffs, calib.baseline), (999.421, 32.778, 193.001));
    assert_eq!((calib.width, calib.height, calib.ndisp), (741, 497, 70));
    let gt = middlebury::read_ground_truth(&scene.join("disp0GT.pfm")).unwrap();
    assert_eq!((gt.width, gt.height), (741, 497));
    let unknown = gt.valid.iter().filter(|v| !**v).count();
    assert!(unknown > 0, "+inf marks unknown pixels");
    // known disparities lie within calib's ndisp
    assert!(gt.disparity.iter().filter(|d| d.is_finite()).all(|d| *d >= 0.0 && *d <= calib.ndisp as f32));
    let (w, h, mask) = middlebury::read_mask(&scene.join("mask0nocc.png")).unwrap();
    assert_eq!((w, h), (741, 497));
    let count = |class| mask.iter().filter(|c| **c == class).count();
    assert!(count(middlebury::MaskClass::Occluded) > 1000);
    assert!(count(middlebury::MaskClass::NonOccluded) > mask.len() / 2);
}

#[test]
fn scene_flow_pfm_with_trailing_spaces_in_the_header() {
    let Some(data) = data() else { return };
    let path = data.join("SCENE_FLOW/disparity/left/A-0032-0006.pfm");
    assert!(std::fs::read(&path).unwrap().starts_with(b"Pf \n960 540 \n"));
    let map = pfm::read(&path).unwrap();
    assert_eq!((map.width, map.height), (960, 540));
    assert!(map.data.iter().all(|d| d.is_finite() && *d > 0.0 && *d < 960.0));
}
