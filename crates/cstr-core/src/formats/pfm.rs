//! PFM (portable float map): `Pf` (1 channel) or `PF` (3 channels), width and height, a scale
//! whose sign gives the byte order (negative = little-endian), then rows bottom-up.

use std::path::Path;

use crate::error::{Error, Result};

use super::write_atomic;

/// A single-channel float image, rows top-down.
#[derive(Debug, Clone, PartialEq)]
pub struct Pfm {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// Encodes a single-channel little-endian PFM (scale −1), rows bottom-up.
pub fn encode(width: usize, height: usize, data: &[f32]) -> Vec<u8> {
    assert_eq!(data.len(), width * height, "PFM data must be width × height");
    let mut out = format!("Pf\n{width} {height}\n-1.0\n").into_bytes();
    out.reserve(data.len() * 4);
    for row in data.chunks(width.max(1)).rev() {
        for v in row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

pub fn write(path: &Path, width: usize, height: usize, data: &[f32]) -> Result<()> {
    write_atomic(path, &encode(width, height, data))
}

/// Reads the next whitespace-delimited header token; PFM headers vary in their whitespace.
fn token<'a>(bytes: &'a [u8], pos: &mut usize) -> Option<&'a str> {
    while *pos < bytes.len() && bytes[*pos].is_ascii_whitespace() {
        *pos += 1;
    }
    let start = *pos;
    while *pos < bytes.len() && !bytes[*pos].is_ascii_whitespace() {
        *pos += 1;
    }
    std::str::from_utf8(&bytes[start..*pos]).ok().filter(|t| !t.is_empty())
}

/// Decodes a PFM; a 3-channel file keeps its first channel.
pub fn decode(bytes: &[u8]) -> std::result::Result<Pfm, String> {
    let mut pos = 0;
    let channels = match token(bytes, &mut pos) {
        Some("Pf") => 1,
        Some("PF") => 3,
        _ => return Err("missing `Pf`/`PF` magic".into()),
    };
    let mut number = |what: &str| token(bytes, &mut pos).ok_or_else(|| format!("missing {what}"));
    let width: usize = number("width")?.parse().map_err(|_| "bad width".to_string())?;
    let height: usize = number("height")?.parse().map_err(|_| "bad height".to_string())?;
    let scale: f32 = number("scale")?.parse().map_err(|_| "bad scale".to_string())?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(format!("bad scale {scale}"));
    }
    // exactly one whitespace byte ends the header
    pos += 1;
    let count = width.checked_mul(height).and_then(|n| n.checked_mul(channels)).ok_or("size overflows")?;
    let need = count.checked_mul(4).ok_or("size overflows")?;
    let body = bytes.get(pos..).unwrap_or_default();
    if body.len() < need {
        return Err(format!("{width}x{height}x{channels} needs {need} data bytes, file has {}", body.len()));
    }
    let little = scale < 0.0;
    let mut data = vec![0f32; width * height];
    for (k, b) in body[..need].chunks_exact(4 * channels).enumerate() {
        let raw = [b[0], b[1], b[2], b[3]];
        let v = if little { f32::from_le_bytes(raw) } else { f32::from_be_bytes(raw) };
        let (row, col) = (k / width, k % width);
        data[(height - 1 - row) * width + col] = v;
    }
    Ok(Pfm { width, height, data })
}

pub fn read(path: &Path) -> Result<Pfm> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode(&bytes).map_err(|reason| Error::BadFormat { path: path.to_path_buf(), format: "PFM", reason })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_keeps_rows_top_down() {
        let data = vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let bytes = encode(3, 2, &data);
        assert!(bytes.starts_with(b"Pf\n3 2\n-1.0\n"));
        // first stored row is the bottom one
        assert_eq!(&bytes[12..16], &4.0f32.to_le_bytes());
        assert_eq!(decode(&bytes).unwrap(), Pfm { width: 3, height: 2, data });
    }

    #[test]
    fn big_endian_and_loose_whitespace() {
        let mut bytes = b"Pf \n2 1 \n1.0\n".to_vec();
        bytes.extend(1.5f32.to_be_bytes());
        bytes.extend((-2.0f32).to_be_bytes());
        assert_eq!(decode(&bytes).unwrap().data, vec![1.5, -2.0]);
    }

    #[test]
    fn truncated_body_is_an_error() {
        let mut bytes = encode(4, 4, &[0.0; 16]);
        bytes.truncate(bytes.len() - 1);
        assert!(decode(&bytes).unwrap_err().contains("needs 64 data bytes"));
    }
}
