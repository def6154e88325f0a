//! KITTI disparity PNGs (16-bit grayscale, disparity = value / 256, value 0 = no ground truth)
//! and calibration files (the colour pair's rectified projection matrices, for depth).

use std::path::Path;

use image::DynamicImage;

use crate::error::{Error, Result};

use super::camera::Camera;
use super::{GroundTruth, bad_format, png, write_atomic};

const SCALE: f32 = 256.0;
const DISPARITY: &str = "KITTI disparity PNG";

/// Reads a KITTI disparity map. Anything but a 16-bit single-channel PNG is refused: an 8-bit
/// file would silently read as disparities 256 times too small.
pub fn read_disparity(path: &Path) -> Result<GroundTruth> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_disparity(&bytes, path)
}

/// [`read_disparity`] of a file's bytes; `path` names it in errors.
pub fn decode_disparity(bytes: &[u8], path: &Path) -> Result<GroundTruth> {
    let DynamicImage::ImageLuma16(img) = png::decode(bytes, path, DISPARITY)? else {
        return Err(bad_format(path, DISPARITY, "expected a 16-bit grayscale PNG"));
    };
    let (width, height) = (img.width() as usize, img.height() as usize);
    let raw = img.into_raw();
    Ok(GroundTruth {
        width,
        height,
        disparity: raw.iter().map(|&v| v as f32 / SCALE).collect(),
        valid: raw.iter().map(|&v| v > 0).collect(),
    })
}

/// The KITTI code of one disparity: finite non-negative values become round(d·256) clamped to
/// 1..=65535 (so a valid pixel never reads back as "none"); anything else is 0.
pub fn encode_value(d: f32) -> u16 {
    if d.is_finite() && d >= 0.0 { (d * SCALE).round().clamp(1.0, 65535.0) as u16 } else { 0 }
}

pub fn encode_disparity(width: usize, height: usize, disparity: &[f32]) -> Result<Vec<u8>> {
    png::encode_gray16(width, height, disparity.iter().map(|&d| encode_value(d)).collect())
}

pub fn write_disparity(path: &Path, width: usize, height: usize, disparity: &[f32]) -> Result<()> {
    write_atomic(path, &encode_disparity(width, height, disparity)?)
}

/// The names the left and right colour cameras' rectified 3×4 projection matrices go by:
/// `calib_cam_to_cam.txt` of the stereo, flow and raw data sets, then `calib.txt` of the object
/// and odometry benchmarks. The colour pair (`image_2`, `image_3`) is the stereo benchmark's.
const PROJECTIONS: [[&str; 2]; 2] = [["P_rect_02", "P_rect_03"], ["P2", "P3"]];

/// Whether `text` looks like a KITTI calibration file (one of the projections is there).
pub fn is_calib(text: &str) -> bool {
    text.lines().filter_map(|l| l.split_once(':')).any(|(key, _)| PROJECTIONS.iter().any(|p| p[0] == key.trim()))
}

/// The stereo camera of a KITTI calibration file's colour pair (baseline in metres); `Err`
/// holds the reason. Each projection is `K·[I | t]` of one camera in the rectified frame,
/// row-major, so its `[0][3]` is `fx·t_x`: the baseline is the difference of those over `fx`
/// (KITTI's translations are in metres).
pub fn parse_calib(text: &str) -> std::result::Result<Camera, String> {
    let fields: std::collections::HashMap<&str, &str> =
        text.lines().filter_map(|l| l.split_once(':')).map(|(k, v)| (k.trim(), v.trim())).collect();
    let [left, right] = PROJECTIONS
        .into_iter()
        .find(|[left, _]| fields.contains_key(left))
        .ok_or("no `P_rect_02:` or `P2:` line (the left colour camera's projection)")?;
    let matrix = |key: &str| -> std::result::Result<[f64; 12], String> {
        let value = fields.get(key).ok_or_else(|| format!("`{left}` without `{key}`"))?;
        let numbers: Option<Vec<f64>> = value.split_whitespace().map(|v| v.parse().ok()).collect();
        numbers.and_then(|n| n.try_into().ok()).ok_or_else(|| format!("`{key}` is not 12 numbers (a 3x4 matrix)"))
    };
    let (p_left, p_right) = (matrix(left)?, matrix(right)?);
    let focal = p_left[0];
    if !(focal > 0.0 && focal.is_finite()) {
        return Err(format!("`{left}` has no positive focal length"));
    }
    let baseline = (p_left[3] - p_right[3]) / focal;
    if !(baseline > 0.0 && baseline.is_finite()) {
        return Err(format!("`{right}` is not to the right of `{left}` (baseline {baseline} m)"));
    }
    let principal_point = Some((p_left[2], p_left[6]));
    Ok(Camera { focal, baseline, doffs: p_right[2] - p_left[2], principal_point })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The colour pair's rows in the layout of `calib_cam_to_cam.txt` (the 2011_09_26 drives'
    /// values), among rows of other kinds; the CLI's and the wheel's tests read the same file.
    const CAM_TO_CAM: &str = include_str!("../../tests/fixtures/kitti_calib_cam_to_cam.txt");

    #[test]
    fn the_colour_pair_gives_focal_length_principal_point_and_baseline() {
        let calib = parse_calib(CAM_TO_CAM).unwrap();
        assert_eq!((calib.focal, calib.principal_point, calib.doffs), (721.5377, Some((609.5593, 172.854)), 0.0));
        assert!((calib.baseline - (44.85728 + 339.5242) / 721.5377).abs() < 1e-12, "{}", calib.baseline);
        assert!((calib.baseline - 0.5327).abs() < 1e-4, "KITTI's colour cameras are 0.53 m apart");
        assert!(is_calib(CAM_TO_CAM));

        // The object / odometry benchmarks' calib.txt names the matrices P0..P3.
        let object = CAM_TO_CAM
            .lines()
            .filter(|l| l.starts_with("P_rect_0"))
            .map(|l| l.replacen("P_rect_0", "P", 1))
            .chain(["R0_rect: 1 0 0 0 1 0 0 0 1".to_string()])
            .collect::<Vec<_>>()
            .join("\n");
        assert_eq!(parse_calib(&object).unwrap(), calib);
        assert!(is_calib(&object));
        assert!(!is_calib("cam0=[1 0 2; 0 1 3; 0 0 1]\nbaseline=193.001\n"), "a Middlebury calib.txt");
    }

    #[test]
    fn incomplete_or_inconsistent_files_are_errors_naming_the_row() {
        let without_right = CAM_TO_CAM.replace("P_rect_03", "P_rect_13");
        assert!(parse_calib(&without_right).unwrap_err().contains("without `P_rect_03`"));
        let short = CAM_TO_CAM.replace("2.729905e-03", "");
        assert!(parse_calib(&short).unwrap_err().contains("`P_rect_03` is not 12 numbers"));
        let swapped = CAM_TO_CAM
            .replace("P_rect_02", "P_rect_0x")
            .replace("P_rect_03", "P_rect_02")
            .replace("P_rect_0x", "P_rect_03");
        assert!(parse_calib(&swapped).unwrap_err().contains("is not to the right"));
        assert!(parse_calib("calib_time: 09-Jan-2012 14:00:15\n").unwrap_err().contains("P_rect_02"));
    }

    #[test]
    fn value_encoding_rounds_and_clamps() {
        assert_eq!(encode_value(1.0), 256);
        assert_eq!(encode_value(0.5 / 256.0 + 10.0), 2561); // 2560.5 rounds away from zero
        assert_eq!(encode_value(0.0), 1);
        assert_eq!(encode_value(1e6), 65535);
        assert_eq!(encode_value(-1.0), 0);
        assert_eq!(encode_value(f32::NAN), 0);
        assert_eq!(encode_value(f32::INFINITY), 0);
    }

    #[test]
    fn round_trip_through_a_file() {
        let dir = std::env::temp_dir().join(format!("cstr-kitti-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("d.png");
        write_disparity(&path, 3, 1, &[12.5, f32::NAN, 100.25]).unwrap();
        let gt = read_disparity(&path).unwrap();
        assert_eq!((gt.width, gt.height), (3, 1));
        assert_eq!(gt.disparity, vec![12.5, 0.0, 100.25]);
        assert_eq!(gt.valid, vec![true, false, true]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn malformed_and_8_bit_files_are_errors_naming_the_file() {
        let dir = std::env::temp_dir().join(format!("cstr-kitti-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let garbage = dir.join("garbage.png");
        std::fs::write(&garbage, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let err = read_disparity(&garbage).unwrap_err().to_string();
        assert!(err.contains("garbage.png"), "{err}");
        let eight = dir.join("eight.png");
        std::fs::write(&eight, png::encode_gray8(2, 2, vec![1, 2, 3, 4]).unwrap()).unwrap();
        let err = read_disparity(&eight).unwrap_err().to_string();
        assert!(err.contains("eight.png") && err.contains("16-bit"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
