//! What `predict` writes for one pair, in the format each output path's extension names, and
//! writing it all-or-nothing.

use std::path::{Path, PathBuf};

use super::bad_request;
use super::colormap;
use super::pointcloud;
use crate::formats::camera::Camera;
use crate::formats::{check_writable, folder_of, kitti, npy, pfm, png, write_atomic};
use crate::{Error, Prediction, Result};

/// Occlusion probability above which a pixel counts as occluded.
const OCCLUDED_ABOVE: f32 = 0.5;
/// In output templates, replaced by the pair's name.
pub const NAME_PLACEHOLDER: &str = "{name}";

#[derive(Debug, Clone, Copy, PartialEq)]
enum PlaneFormat {
    Pfm,
    Npy,
    Png,
}

const DISPARITY_FORMATS: &[PlaneFormat] = &[PlaneFormat::Pfm, PlaneFormat::Png, PlaneFormat::Npy];
const OCCLUSION_FORMATS: &[PlaneFormat] = &[PlaneFormat::Png, PlaneFormat::Pfm, PlaneFormat::Npy];
const COLOR_FORMATS: &[PlaneFormat] = &[PlaneFormat::Png];
const DEPTH_FORMATS: &[PlaneFormat] = &[PlaneFormat::Pfm, PlaneFormat::Npy];

fn plane_format(path: &Path, what: &str, allowed: &[PlaneFormat]) -> Result<PlaneFormat> {
    let extension = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let format = match extension.as_deref() {
        Some("pfm") => Some(PlaneFormat::Pfm),
        Some("npy") => Some(PlaneFormat::Npy),
        Some("png") => Some(PlaneFormat::Png),
        _ => None,
    };
    match format {
        Some(f) if allowed.contains(&f) => Ok(f),
        _ => {
            let names: Vec<&str> = allowed
                .iter()
                .map(|f| match f {
                    PlaneFormat::Pfm => ".pfm",
                    PlaneFormat::Npy => ".npy",
                    PlaneFormat::Png => ".png",
                })
                .collect();
            bad_request!("{}: unsupported {what} format (use {})", path.display(), names.join(", "))
        }
    }
}

/// Encodes a float plane as PFM or NPY.
fn encode_float(format: PlaneFormat, width: usize, height: usize, data: &[f32]) -> Result<Vec<u8>> {
    Ok(match format {
        PlaneFormat::Npy => npy::encode(width, height, data)?,
        _ => pfm::encode(width, height, data),
    })
}

/// The outputs asked for, as paths (or, for many pairs, templates with `{name}`).
#[derive(Debug, Clone, Default)]
pub struct OutputRequest {
    pub disparity: Option<PathBuf>,
    pub occlusion: Option<PathBuf>,
    /// Occlusion PNG as probability×255 instead of 0/255.
    pub occlusion_prob: bool,
    pub color: Option<PathBuf>,
    pub max_disparity: Option<f32>,
    pub depth: Option<PathBuf>,
    pub ply: Option<PathBuf>,
    pub camera: Option<Camera>,
}

impl OutputRequest {
    /// The requested outputs by kind (`disparity`, `occlusion`, `color`, `depth`, `ply`).
    pub fn named_paths(&self) -> impl Iterator<Item = (&'static str, &PathBuf)> {
        [
            ("disparity", &self.disparity),
            ("occlusion", &self.occlusion),
            ("color", &self.color),
            ("depth", &self.depth),
            ("ply", &self.ply),
        ]
        .into_iter()
        .filter_map(|(kind, path)| path.as_ref().map(|p| (kind, p)))
    }

    fn paths(&self) -> impl Iterator<Item = &PathBuf> {
        self.named_paths().map(|(_, path)| path)
    }

    /// Every requested output is there already (outputs are renamed into place whole, so one
    /// that exists is complete): a resumed run can skip the pair.
    pub fn all_exist(&self) -> bool {
        !self.is_empty() && self.paths().all(|p| p.is_file())
    }

    pub fn is_empty(&self) -> bool {
        self.paths().next().is_none()
    }

    pub fn needs_left_colors(&self) -> bool {
        self.ply.is_some()
    }

    /// Checks every extension and option before any work is done.
    pub fn validate(&self) -> Result<()> {
        let checks = [
            (&self.disparity, "disparity", DISPARITY_FORMATS),
            (&self.occlusion, "occlusion", OCCLUSION_FORMATS),
            (&self.color, "colour image", COLOR_FORMATS),
            (&self.depth, "depth", DEPTH_FORMATS),
        ];
        for (path, what, allowed) in checks {
            if let Some(path) = path {
                plane_format(path, what, allowed)?;
            }
        }
        if let Some(p) = &self.ply
            && !p.extension().is_some_and(|e| e.eq_ignore_ascii_case("ply"))
        {
            bad_request!("{}: a point cloud must be written as .ply", p.display());
        }
        if (self.depth.is_some() || self.ply.is_some()) && self.camera.is_none() {
            bad_request!("--depth and --ply need the camera: --calib calib.txt, or --focal and --baseline");
        }
        if let Some(max) = self.max_disparity
            && !(max > 0.0 && max.is_finite())
        {
            bad_request!("--max-disparity must be a positive number, got {max}");
        }
        Ok(())
    }

    /// Checks, before any work, that every output can be written where it is asked for (its
    /// folder exists and takes files; see [`check_writable`]).
    pub fn check_writable(&self) -> Result<()> {
        self.paths().try_for_each(|p| check_writable(p))
    }

    /// Makes the folders the outputs go in: a batch's templates may name subfolders of the
    /// output folder (`disp/{name}.png`, `{name}/occ.png`).
    pub fn create_folders(&self) -> Result<()> {
        self.paths()
            .map(|p| folder_of(p))
            .try_for_each(|dir| std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e)))
    }

    /// The request for one of many pairs: `{name}` replaced, paths put under `dir`.
    pub fn for_pair(&self, dir: &Path, name: &str) -> Self {
        let resolve =
            |p: &Option<PathBuf>| p.as_ref().map(|t| dir.join(t.to_string_lossy().replace(NAME_PLACEHOLDER, name)));
        Self {
            disparity: resolve(&self.disparity),
            occlusion: resolve(&self.occlusion),
            color: resolve(&self.color),
            depth: resolve(&self.depth),
            ply: resolve(&self.ply),
            ..self.clone()
        }
    }

    /// For many pairs, every template must hold `{name}`, or the pairs overwrite each other.
    pub fn check_templates(&self) -> Result<()> {
        if let Some(p) = self.paths().find(|p| !p.to_string_lossy().contains(NAME_PLACEHOLDER)) {
            bad_request!(
                "{}: with several pairs every output must contain {NAME_PLACEHOLDER} (for example {NAME_PLACEHOLDER}.pfm)",
                p.display()
            );
        }
        Ok(())
    }

    /// Encodes every requested output; `left_rgb` (interleaved) is needed for the point cloud.
    pub fn render(&self, pred: &Prediction, left_rgb: Option<&[u8]>) -> Result<Vec<(PathBuf, Vec<u8>)>> {
        use PlaneFormat::*;
        let (w, h) = (pred.width, pred.height);
        let occluded: Vec<bool> = pred.occlusion.iter().map(|&o| o > OCCLUDED_ABOVE).collect();
        let mut files = Vec::new();
        if let Some(path) = &self.disparity {
            let bytes = match plane_format(path, "disparity", DISPARITY_FORMATS)? {
                Png => kitti::encode_disparity(w, h, &pred.disparity)?,
                float => encode_float(float, w, h, &pred.disparity)?,
            };
            files.push((path.clone(), bytes));
        }
        if let Some(path) = &self.occlusion {
            let bytes = match plane_format(path, "occlusion", OCCLUSION_FORMATS)? {
                Png => {
                    let levels = pred
                        .occlusion
                        .iter()
                        .map(|&o| match self.occlusion_prob {
                            true => (o.clamp(0.0, 1.0) * 255.0).round() as u8,
                            false => {
                                if o > OCCLUDED_ABOVE {
                                    255
                                } else {
                                    0
                                }
                            }
                        })
                        .collect();
                    png::encode_gray8(w, h, levels)?
                }
                float => encode_float(float, w, h, &pred.occlusion)?,
            };
            files.push((path.clone(), bytes));
        }
        if let Some(path) = &self.color {
            let max = colormap::disparity_range(&pred.disparity, &occluded, self.max_disparity);
            files.push((path.clone(), png::encode_rgb8(w, h, colormap::colorize(&pred.disparity, &occluded, max))?));
        }
        if let (Some(path), Some(camera)) = (&self.depth, &self.camera) {
            let format = plane_format(path, "depth", DEPTH_FORMATS)?;
            files.push((path.clone(), encode_float(format, w, h, &camera.depth_map(&pred.disparity))?));
        }
        if let (Some(path), Some(camera)) = (&self.ply, &self.camera) {
            let rgb =
                left_rgb.ok_or_else(|| Error::BadRequest("a point cloud needs the left image's colours".into()))?;
            files.push((path.clone(), pointcloud::encode_ply(camera, w, &pred.disparity, &occluded, rgb)));
        }
        Ok(files)
    }
}

/// Writes every file atomically; if one fails, the ones already written are removed again, so
/// a failed run leaves no outputs behind.
pub fn write_all(files: &[(PathBuf, Vec<u8>)]) -> Result<()> {
    for (done, (path, bytes)) in files.iter().enumerate() {
        if let Err(err) = write_atomic(path, bytes) {
            for (written, _) in &files[..done] {
                let _ = std::fs::remove_file(written);
            }
            return Err(err);
        }
    }
    Ok(())
}
