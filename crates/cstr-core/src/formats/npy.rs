//! NumPy `.npy` files holding one 2-D float32 array (C order): what `numpy.load` reads back as
//! an `[H, W]` array. The reader also takes `<f8` and big-endian floats, converting to f32.

use std::path::Path;

use crate::error::{Error, Result};

use super::pfm::Pfm;
use super::{bad_format, write_atomic};

const MAGIC: &[u8] = b"\x93NUMPY";
const FORMAT: &str = "NPY";

/// Encodes `[height, width]` float32 little-endian, format version 1.0.
pub fn encode(width: usize, height: usize, data: &[f32]) -> Result<Vec<u8>> {
    if data.len() != width * height {
        return Err(Error::InvalidInput(format!("{height}x{width} array cannot hold {} values", data.len())));
    }
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({height}, {width}), }}");
    // magic(6) + version(2) + header length(2) + header, padded with spaces to a multiple of 64
    // and ended by a newline, as the format asks so that the data is aligned.
    let unpadded = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    header.push('\n');
    let header_len = u16::try_from(header.len()).map_err(|_| Error::InvalidInput("NPY header too long".into()))?;
    let mut out = Vec::with_capacity(10 + header.len() + 4 * data.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&header_len.to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    Ok(out)
}

pub fn write(path: &Path, width: usize, height: usize, data: &[f32]) -> Result<()> {
    write_atomic(path, &encode(width, height, data)?)
}

/// The value of `'key': value` in the header dict, up to the next top-level comma or brace.
fn header_field<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let start = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[start..].trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') { rest.find(')')? + 1 } else { rest.find([',', '}'])? };
    Some(rest[..end].trim())
}

fn parse_shape(text: &str) -> Option<(usize, usize)> {
    let inner = text.strip_prefix('(')?.strip_suffix(')')?;
    let dims: Vec<usize> =
        inner.split(',').map(str::trim).filter(|s| !s.is_empty()).map(|s| s.parse().ok()).collect::<Option<_>>()?;
    match dims.as_slice() {
        [h, w] => Some((*h, *w)),
        _ => None,
    }
}

/// Decodes a 2-D float array; `Err` holds the reason.
pub fn decode(bytes: &[u8]) -> std::result::Result<Pfm, String> {
    if !bytes.starts_with(MAGIC) || bytes.len() < 10 {
        return Err("missing NPY magic".into());
    }
    let (header_len, header_start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        v => return Err(format!("unsupported NPY version {v}")),
    };
    let header = bytes.get(header_start..header_start.saturating_add(header_len)).ok_or("truncated header")?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
    let descr = header_field(header, "descr").ok_or("header lacks descr")?.trim_matches(['\'', '"']);
    let (little, size) = match descr {
        "<f4" | "=f4" => (true, 4),
        ">f4" => (false, 4),
        "<f8" | "=f8" => (true, 8),
        ">f8" => (false, 8),
        other => return Err(format!("dtype {other} is not a float32/float64 array")),
    };
    if header_field(header, "fortran_order") != Some("False") {
        return Err("only C-order arrays are supported".into());
    }
    let (height, width) = header_field(header, "shape").and_then(parse_shape).ok_or("shape is not 2-D")?;
    let count = width.checked_mul(height).ok_or("size overflows")?;
    let need = count.checked_mul(size).ok_or("size overflows")?;
    let body = &bytes[header_start + header_len..];
    if body.len() < need {
        return Err(format!("{height}x{width} array needs {need} data bytes, file has {}", body.len()));
    }
    let data = body[..need]
        .chunks_exact(size)
        .map(|b| match (size, little) {
            (4, true) => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            (4, false) => f32::from_be_bytes([b[0], b[1], b[2], b[3]]),
            (_, true) => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32,
            (_, false) => f64::from_be_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32,
        })
        .collect();
    Ok(Pfm { width, height, data })
}

pub fn read(path: &Path) -> Result<Pfm> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode(&bytes).map_err(|reason| bad_format(path, FORMAT, reason))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_what_numpy_writes_and_aligned() {
        let bytes = encode(3, 2, &[0.0; 6]).unwrap();
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
        assert!(header.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"));
        assert!(header.ends_with('\n'));
        assert_eq!(bytes.len(), 10 + header_len + 24);
    }

    #[test]
    fn round_trip() {
        let data = vec![1.0, -2.5, 3.25, f32::INFINITY, 0.0, 6.0];
        let back = decode(&encode(2, 3, &data).unwrap()).unwrap();
        assert_eq!(back, Pfm { width: 2, height: 3, data });
    }

    #[test]
    fn reads_float64_written_by_numpy() {
        // numpy.save of np.array([[1.5, -2.0]], dtype='>f8') (version 1.0 header)
        let header = "{'descr': '>f8', 'fortran_order': False, 'shape': (1, 2), }";
        let mut bytes = MAGIC.to_vec();
        bytes.extend([1, 0]);
        bytes.extend((header.len() as u16).to_le_bytes());
        bytes.extend(header.as_bytes());
        bytes.extend(1.5f64.to_be_bytes());
        bytes.extend((-2.0f64).to_be_bytes());
        assert_eq!(decode(&bytes).unwrap().data, vec![1.5, -2.0]);
    }

    #[test]
    fn malformed_inputs_are_errors_not_panics() {
        let good = encode(4, 4, &[1.0; 16]).unwrap();
        for cut in 0..good.len() {
            assert!(decode(&good[..cut]).is_err(), "prefix of {cut} bytes decoded");
        }
        // same-length edits of the header text
        let edit = |from: &str, to: &str| {
            let at = good.windows(from.len()).position(|w| w == from.as_bytes()).unwrap();
            let mut bytes = good.clone();
            bytes[at..at + to.len()].copy_from_slice(to.as_bytes());
            bytes
        };
        assert!(decode(&edit("(4, 4)", "(4,4,1")).is_err());
        assert!(decode(&edit("(4, 4)", "(4,)  ")).unwrap_err().contains("2-D"));
        assert!(decode(&edit("<f4", "<i4")).unwrap_err().contains("<i4"));
        assert!(decode(&edit("False", "True ")).unwrap_err().contains("C-order"));
        let err = read(Path::new("/nonexistent/x.npy")).unwrap_err().to_string();
        assert!(err.contains("/nonexistent/x.npy"), "{err}");
    }
}
