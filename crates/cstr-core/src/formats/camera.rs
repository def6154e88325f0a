//! The pinhole stereo camera that turns disparity into depth, as the options give it or as a
//! calibration file does (Middlebury's `calib.txt`, KITTI's calibration files).

use std::path::Path;

use super::{bad_format, kitti, middlebury};
use crate::error::{Error, Result};

/// Pinhole stereo camera: focal length and principal point in pixels, baseline in the unit depth
/// comes out in (Middlebury: mm, KITTI: m), `doffs` = x-difference of the principal points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub focal: f64,
    pub baseline: f64,
    pub doffs: f64,
    /// `(cx, cy)`; without a calibration, the image centre is used.
    pub principal_point: Option<(f64, f64)>,
}

impl Camera {
    /// The camera given as a calibration file (see [`Self::read_calib`]), or as focal length
    /// and baseline; `None` when neither is given.
    pub fn from_options(
        calib: Option<&Path>,
        focal: Option<f64>,
        baseline: Option<f64>,
        doffs: f64,
    ) -> Result<Option<Self>> {
        if let Some(calib) = calib {
            return Ok(Some(Self::read_calib(calib)?));
        }
        let refuse = |why: &str| Err(Error::BadRequest(why.to_string()));
        match (focal, baseline) {
            (Some(focal), Some(baseline)) if focal > 0.0 && baseline > 0.0 => {
                Ok(Some(Camera { focal, baseline, doffs, principal_point: None }))
            }
            (Some(_), Some(_)) => refuse("the focal length and the baseline must be positive"),
            (None, None) => Ok(None),
            _ => refuse("the camera needs both the focal length and the baseline"),
        }
    }

    /// A Middlebury `calib.txt` (`cam0=[…]`; baseline, so depth, in mm) or a KITTI calibration
    /// file (`P_rect_02:`/`P_rect_03:` or `P2:`/`P3:` rows, the colour pair; in m), told apart
    /// by what they hold.
    pub fn read_calib(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse_calib(&text, path)
    }

    /// [`Self::read_calib`] of a file's text; `path` names it in errors.
    pub fn parse_calib(text: &str, path: &Path) -> Result<Self> {
        if kitti::is_calib(text) {
            return kitti::parse_calib(text).map_err(|reason| bad_format(path, "KITTI calibration", reason));
        }
        if !text.lines().any(|l| l.trim_start().starts_with("cam0")) {
            let reason = "neither a Middlebury calib.txt (a `cam0=` line) nor a KITTI one (`P_rect_02:` or `P2:`)";
            return Err(bad_format(path, "calibration", reason));
        }
        let calib = middlebury::parse_calib(text).map_err(|reason| bad_format(path, middlebury::CALIB, reason))?;
        Ok(calib.camera())
    }

    pub fn depth(&self, disparity: f32) -> f32 {
        depth_from_disparity(disparity, self.focal, self.baseline, self.doffs)
    }

    pub fn depth_map(&self, disparity: &[f32]) -> Vec<f32> {
        disparity.iter().map(|&d| self.depth(d)).collect()
    }
}

/// `baseline · focal / (disparity + doffs)`; non-finite or non-positive denominators give +inf
/// (a point at infinity, or no measurement).
pub fn depth_from_disparity(disparity: f32, focal: f64, baseline: f64, doffs: f64) -> f32 {
    let denom = disparity as f64 + doffs;
    if disparity.is_finite() && denom > 0.0 { (baseline * focal / denom) as f32 } else { f32::INFINITY }
}
