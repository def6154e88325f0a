//! MPI Sintel disparity PNGs: 8-bit RGB holding a 24-bit fixed-point number with 14 fractional
//! bits, `d = R·4 + G/2⁶ + B/2¹⁴` (so disparities from 0 to just under 1024 px).

use std::path::Path;

use image::DynamicImage;

use crate::error::Result;

use super::pfm::Pfm;
use super::{bad_format, png, write_atomic};

const FORMAT: &str = "Sintel disparity PNG";
const FRACTION: f64 = (1u32 << 14) as f64;
const MAX_CODE: u32 = (1 << 24) - 1;

pub fn decode_pixel([r, g, b]: [u8; 3]) -> f32 {
    r as f32 * 4.0 + g as f32 / 64.0 + b as f32 / 16384.0
}

/// The nearest representable code; values out of range are clamped, non-finite ones give 0.
pub fn encode_pixel(d: f32) -> [u8; 3] {
    let code = if d.is_finite() { (d as f64 * FRACTION).round().clamp(0.0, MAX_CODE as f64) as u32 } else { 0 };
    [(code >> 16) as u8, (code >> 8) as u8, code as u8]
}

pub fn read_disparity(path: &Path) -> Result<Pfm> {
    let DynamicImage::ImageRgb8(img) = png::open(path, FORMAT)? else {
        return Err(bad_format(path, FORMAT, "expected an 8-bit RGB PNG"));
    };
    let (width, height) = (img.width() as usize, img.height() as usize);
    let data = img.pixels().map(|p| decode_pixel(p.0)).collect();
    Ok(Pfm { width, height, data })
}

pub fn encode_disparity(width: usize, height: usize, disparity: &[f32]) -> Result<Vec<u8>> {
    png::encode_rgb8(width, height, disparity.iter().flat_map(|&d| encode_pixel(d)).collect())
}

pub fn write_disparity(path: &Path, width: usize, height: usize, disparity: &[f32]) -> Result<()> {
    write_atomic(path, &encode_disparity(width, height, disparity)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_values() {
        assert_eq!(decode_pixel([1, 0, 0]), 4.0);
        assert_eq!(decode_pixel([0, 64, 0]), 1.0);
        assert_eq!(decode_pixel([0, 0, 1]), 1.0 / 16384.0);
        assert_eq!(decode_pixel([10, 32, 128]), 40.0 + 0.5 + 128.0 / 16384.0);
        assert_eq!(encode_pixel(40.507_813), [10, 32, 128]);
        assert_eq!(encode_pixel(-3.0), [0, 0, 0]);
        assert_eq!(encode_pixel(5000.0), [255, 255, 255]);
    }

    #[test]
    fn round_trip_through_a_file_is_exact_to_the_code_step() {
        let dir = std::env::temp_dir().join(format!("cstr-sintel-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("disp.png");
        let data = [0.0, 1.0 / 3.0, 17.25, 1023.9];
        write_disparity(&path, 2, 2, &data).unwrap();
        let back = read_disparity(&path).unwrap();
        assert_eq!((back.width, back.height), (2, 2));
        for (got, want) in back.data.iter().zip(data) {
            assert!((got - want).abs() <= 0.5 / 16384.0 + 1e-6, "{got} vs {want}");
        }
        std::fs::write(&path, b"nope").unwrap();
        assert!(read_disparity(&path).unwrap_err().to_string().contains("disp.png"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
