//! Middlebury 2014: `calib.txt` (camera matrices, doffs, baseline, size, ndisp), the
//! `mask0nocc.png` occlusion masks, and `disp0GT.pfm` ground truth (+inf = unknown).

use std::path::Path;

use image::DynamicImage;

use crate::error::{Error, Result};

use super::camera::Camera;
use super::{GroundTruth, bad_format, pfm, png};

pub(crate) const CALIB: &str = "Middlebury calib.txt";
const MASK: &str = "Middlebury mask PNG";

/// The parts of `calib.txt` that turn disparity into depth.
#[derive(Debug, Clone, PartialEq)]
pub struct Calib {
    /// Focal length of cam0 in pixels (`cam0[0][0]`).
    pub focal: f64,
    /// Principal point of cam0 in pixels (`cam0[0][2]`, `cam0[1][2]`).
    pub cx: f64,
    pub cy: f64,
    /// x-difference of the principal points, `cam1.cx − cam0.cx`, in pixels.
    pub doffs: f64,
    /// Camera baseline in millimetres.
    pub baseline: f64,
    pub width: usize,
    pub height: usize,
    /// Upper bound on disparity the benchmark guarantees.
    pub ndisp: usize,
}

impl Calib {
    /// Depth in the unit of `baseline` (mm): `baseline · f / (d + doffs)`.
    pub fn depth(&self, disparity: f32) -> f32 {
        self.camera().depth(disparity)
    }

    /// The stereo camera: cam0's focal length and principal point, the baseline and doffs.
    pub fn camera(&self) -> Camera {
        Camera {
            focal: self.focal,
            baseline: self.baseline,
            doffs: self.doffs,
            principal_point: Some((self.cx, self.cy)),
        }
    }
}

/// The nine numbers of a `[a b c; d e f; g h i]` matrix, row-major.
fn matrix3(text: &str) -> Option<[f64; 9]> {
    let inner = text.trim().strip_prefix('[')?.strip_suffix(']')?;
    let values: Vec<f64> =
        inner.split([' ', ';', '\t']).filter(|s| !s.is_empty()).map(|s| s.parse().ok()).collect::<Option<_>>()?;
    values.try_into().ok()
}

/// Parses the text of a `calib.txt`; `Err` holds the reason.
pub fn parse_calib(text: &str) -> std::result::Result<Calib, String> {
    let mut fields = std::collections::HashMap::new();
    for line in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        let (key, value) = line.split_once('=').ok_or_else(|| format!("line `{line}` is not key=value"))?;
        fields.insert(key.trim(), value.trim());
    }
    let get = |key: &str| fields.get(key).copied().ok_or_else(|| format!("missing `{key}`"));
    let number = |key: &str| -> std::result::Result<f64, String> {
        get(key)?.parse::<f64>().map_err(|_| format!("`{key}` is not a number"))
    };
    let count = |key: &str| -> std::result::Result<usize, String> {
        get(key)?.parse::<usize>().map_err(|_| format!("`{key}` is not a whole number"))
    };
    let cam0 = matrix3(get("cam0")?).ok_or("`cam0` is not a 3x3 matrix")?;
    let calib = Calib {
        focal: cam0[0],
        cx: cam0[2],
        cy: cam0[5],
        doffs: number("doffs")?,
        baseline: number("baseline")?,
        width: count("width")?,
        height: count("height")?,
        ndisp: count("ndisp")?,
    };
    if !(calib.focal > 0.0 && calib.baseline > 0.0 && calib.doffs.is_finite()) {
        return Err("focal and baseline must be positive".into());
    }
    Ok(calib)
}

pub fn read_calib(path: &Path) -> Result<Calib> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_calib(&text).map_err(|reason| bad_format(path, CALIB, reason))
}

/// One pixel of a Middlebury occlusion mask.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MaskClass {
    /// 255: visible in both views, ground truth valid.
    NonOccluded,
    /// 128: ground truth valid, but the point is hidden in the other view.
    Occluded,
    /// 0: no ground truth.
    Unknown,
}

/// A mask as `(width, height, classes)` row-major.
pub fn read_mask(path: &Path) -> Result<(usize, usize, Vec<MaskClass>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_mask(&bytes, path)
}

/// [`read_mask`] of a file's bytes; `path` names it in errors.
pub fn decode_mask(bytes: &[u8], path: &Path) -> Result<(usize, usize, Vec<MaskClass>)> {
    let DynamicImage::ImageLuma8(img) = png::decode(bytes, path, MASK)? else {
        return Err(bad_format(path, MASK, "expected an 8-bit grayscale PNG"));
    };
    let (width, height) = (img.width() as usize, img.height() as usize);
    let classes = img
        .into_raw()
        .into_iter()
        .map(|v| match v {
            255 => Ok(MaskClass::NonOccluded),
            128 => Ok(MaskClass::Occluded),
            0 => Ok(MaskClass::Unknown),
            other => Err(bad_format(path, MASK, format!("value {other} is not 0, 128 or 255"))),
        })
        .collect::<Result<_>>()?;
    Ok((width, height, classes))
}

/// Reads a `disp0GT.pfm`: non-finite values (+inf) mark pixels without ground truth.
pub fn read_ground_truth(path: &Path) -> Result<GroundTruth> {
    let map = pfm::read(path)?;
    Ok(GroundTruth {
        width: map.width,
        height: map.height,
        valid: map.data.iter().map(|d| d.is_finite()).collect(),
        disparity: map.data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const MOTORCYCLE: &str = "cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]\n\
        cam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]\ndoffs=32.778\nbaseline=193.001\n\
        width=741\nheight=497\nndisp=70\nisint=0\nvmin=7\nvmax=65\ndyavg=0.23\ndymax=0.379\n";

    #[test]
    fn parses_a_real_calib_file() {
        let c = parse_calib(MOTORCYCLE).unwrap();
        assert_eq!(
            c,
            Calib {
                focal: 999.421,
                cx: 294.182,
                cy: 252.932,
                doffs: 32.778,
                baseline: 193.001,
                width: 741,
                height: 497,
                ndisp: 70
            }
        );
        // 193.001 · 999.421 / (40 + 32.778) = 2650.378… mm
        assert!((c.depth(40.0) - 2650.3786).abs() < 1e-2, "{}", c.depth(40.0));
        assert_eq!(c.depth(f32::NAN), f32::INFINITY);
    }

    #[test]
    fn missing_or_broken_fields_are_named() {
        let no_baseline = MOTORCYCLE.replace("baseline=193.001\n", "");
        assert!(parse_calib(&no_baseline).unwrap_err().contains("baseline"));
        let bad_cam = MOTORCYCLE.replace("cam0=[999.421", "cam0=[abc");
        assert!(parse_calib(&bad_cam).unwrap_err().contains("cam0"));
        assert!(parse_calib("garbage").unwrap_err().contains("key=value"));
        let err = read_calib(Path::new("/nonexistent/calib.txt")).unwrap_err().to_string();
        assert!(err.contains("/nonexistent/calib.txt"));
    }

    #[test]
    fn mask_values_map_to_classes() {
        let dir = std::env::temp_dir().join(format!("cstr-mb-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("mask0nocc.png");
        std::fs::write(&path, png::encode_gray8(3, 1, vec![255, 128, 0]).unwrap()).unwrap();
        let (w, h, classes) = read_mask(&path).unwrap();
        assert_eq!((w, h), (3, 1));
        assert_eq!(classes, vec![MaskClass::NonOccluded, MaskClass::Occluded, MaskClass::Unknown]);
        std::fs::write(&path, png::encode_gray8(1, 1, vec![7]).unwrap()).unwrap();
        let err = read_mask(&path).unwrap_err().to_string();
        assert!(err.contains("mask0nocc.png") && err.contains("value 7"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
