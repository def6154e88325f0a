//! Image decoding with a size limit, shared by the inputs and the benchmark formats (errors name
//! the file), and encoding 8/16-bit grayscale and 8-bit RGB planes to bytes (so callers can write
//! atomically).

use std::io::Cursor;
use std::path::Path;

use image::{DynamicImage, ImageFormat, ImageReader};

use crate::error::{Error, Result};

use super::bad_format;

/// The most pixels an image file may declare: 2²⁵ (8192 × 4096, 33.5 Mpx; the benchmarks' largest,
/// Middlebury's full size, is 5.9 Mpx). A PNG of a few hundred kilobytes can declare 60000 × 60000
/// pixels of one colour; the size is checked from the header before anything is decoded. At the
/// limit a decoded image takes at most 256 MiB (16-bit RGBA), its 8-bit RGB copy 96 MiB and the
/// network's f32 input 384 MiB.
pub const MAX_PIXELS: u64 = 1 << 25;

/// The most pixels an image file may declare per byte it holds. Deflate packs at most 1032
/// bytes into one, so an 8-bit PNG holds at most 1032 pixels per byte (only a 1- or 2-bit PNG
/// of one colour could hold more); a baseline JPEG needs at least 2 bits per 8×8 block (256
/// pixels per byte). A file declaring more is truncated, and its decoder would pad it out: a
/// 137-byte JPEG declaring 65288 × 248 pixels took over 10 s to decode and normalise under
/// AddressSanitizer (found by the `image` fuzz target).
pub const MAX_PIXELS_PER_BYTE: u64 = 4096;

/// Decodes an image (PNG or JPEG, told by its bytes, else by `hint`, the file's extension) of at
/// most [`MAX_PIXELS`]; `Err` holds the reason.
pub fn decode_limited(bytes: &[u8], hint: Option<ImageFormat>) -> std::result::Result<DynamicImage, String> {
    let reader = || -> std::result::Result<ImageReader<Cursor<&[u8]>>, String> {
        let mut reader = ImageReader::new(Cursor::new(bytes));
        if let Some(format) = hint {
            reader.set_format(format);
        }
        reader.with_guessed_format().map_err(|e| e.to_string())
    };
    let (width, height) = reader()?.into_dimensions().map_err(|e| e.to_string())?;
    let pixels = u64::from(width) * u64::from(height);
    if pixels > MAX_PIXELS {
        return Err(format!("{width}x{height} is {pixels} pixels, over the limit of {MAX_PIXELS} (2^25)"));
    }
    if pixels > MAX_PIXELS_PER_BYTE.saturating_mul(bytes.len() as u64) {
        return Err(format!("{width}x{height} pixels cannot be held in {} bytes (a truncated file?)", bytes.len()));
    }
    // The decoders keep the image crate's default allocation limit (512 MiB) besides.
    reader()?.decode().map_err(|e| e.to_string())
}

/// Decodes the bytes of an image file (see [`decode_limited`]); `path` names it in errors and
/// `format` says what it should have been.
pub fn decode(bytes: &[u8], path: &Path, format: &'static str) -> Result<DynamicImage> {
    decode_limited(bytes, None).map_err(|reason| bad_format(path, format, reason))
}

/// Decodes an image file; a missing file is an I/O error, undecodable bytes a format error.
pub fn open(path: &Path, format: &'static str) -> Result<DynamicImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode(&bytes, path, format)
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
