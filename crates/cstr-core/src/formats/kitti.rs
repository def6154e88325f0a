//! KITTI disparity PNGs: 16-bit grayscale, disparity = value / 256, value 0 = no ground truth.

use std::path::Path;

use image::DynamicImage;

use crate::error::Result;

use super::{GroundTruth, bad_format, png, write_atomic};

const SCALE: f32 = 256.0;

/// Reads a KITTI disparity map. Anything but a 16-bit single-channel PNG is refused: an 8-bit
/// file would silently read as disparities 256 times too small.
pub fn read_disparity(path: &Path) -> Result<GroundTruth> {
    let DynamicImage::ImageLuma16(img) = png::open(path, "KITTI disparity PNG")? else {
        return Err(bad_format(path, "KITTI disparity PNG", "expected a 16-bit grayscale PNG"));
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

#[cfg(test)]
mod tests {
    use super::*;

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
