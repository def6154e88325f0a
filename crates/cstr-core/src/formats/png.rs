//! PNG helpers shared by the benchmark formats: decoding with errors that name the file, and
//! encoding 8/16-bit grayscale and 8-bit RGB planes to bytes (so callers can write atomically).

use std::io::Cursor;
use std::path::Path;

use image::{DynamicImage, ImageFormat};

use crate::error::{Error, Result};

use super::bad_format;

/// Decodes an image file; a missing file is an I/O error, undecodable bytes a format error.
pub fn open(path: &Path, format: &'static str) -> Result<DynamicImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    image::load_from_memory(&bytes).map_err(|e| bad_format(path, format, e.to_string()))
}

fn encode(img: DynamicImage) -> Result<Vec<u8>> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, ImageFormat::Png).map_err(|e| Error::InvalidInput(format!("cannot encode PNG: {e}")))?;
    Ok(out.into_inner())
}

fn checked_size(width: usize, height: usize, len: usize, channels: usize) -> Result<(u32, u32)> {
    let (w, h) = (u32::try_from(width), u32::try_from(height));
    let expected = width.checked_mul(height).and_then(|n| n.checked_mul(channels));
    match (w, h) {
        (Ok(w), Ok(h)) if expected == Some(len) && width > 0 && height > 0 => Ok((w, h)),
        _ => Err(Error::InvalidInput(format!("{width}x{height}x{channels} image cannot hold {len} values"))),
    }
}

pub fn encode_gray8(width: usize, height: usize, data: Vec<u8>) -> Result<Vec<u8>> {
    let (w, h) = checked_size(width, height, data.len(), 1)?;
    let img = image::GrayImage::from_raw(w, h, data).ok_or_else(|| Error::InvalidInput("bad gray8 buffer".into()))?;
    encode(DynamicImage::ImageLuma8(img))
}

pub fn encode_gray16(width: usize, height: usize, data: Vec<u16>) -> Result<Vec<u8>> {
    let (w, h) = checked_size(width, height, data.len(), 1)?;
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, data)
        .ok_or_else(|| Error::InvalidInput("bad gray16 buffer".into()))?;
    encode(DynamicImage::ImageLuma16(img))
}

/// `data` is interleaved RGB, row-major.
pub fn encode_rgb8(width: usize, height: usize, data: Vec<u8>) -> Result<Vec<u8>> {
    let (w, h) = checked_size(width, height, data.len(), 3)?;
    let img = image::RgbImage::from_raw(w, h, data).ok_or_else(|| Error::InvalidInput("bad rgb8 buffer".into()))?;
    encode(DynamicImage::ImageRgb8(img))
}
