//! Bindings for KITTI disparity files, calibration files, checkpoint conversion and metrics:
//! thin wrappers over `cstr_core::{convert, formats::{camera, kitti}, metrics}`.

use std::path::PathBuf;

use numpy::PyArray2;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{Plane, plane, to_numpy};
use crate::errors::to_py;

/// Converts an official PyTorch checkpoint (``.pth``/``.pth.tar``) to ``.safetensors``.
///
/// Example:
///     >>> report = cstr_rs.convert_checkpoint("kitti_finetuned.pth.tar", "cstr.safetensors")
///     >>> report["layers"], report["parameters"]
#[pyfunction]
pub fn convert_checkpoint<'py>(py: Python<'py>, src: PathBuf, dst: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let report = py.detach(|| cstr_core::convert::convert_checkpoint(&src, &dst)).map_err(to_py)?;
    let out = PyDict::new(py);
    out.set_item("layers", report.num_layers)?;
    out.set_item("parameters", report.num_parameters)?;
    out.set_item("kept_tensors", report.kept_tensors)?;
    out.set_item("dropped", report.dropped)?;
    Ok(out)
}

/// Reads a calibration file as the stereo camera that turns disparity into depth, as ``cstr-cli
/// predict --calib`` does: a Middlebury ``calib.txt`` (baseline in mm) or a KITTI
/// ``calib_cam_to_cam.txt`` or ``calib.txt`` (the colour pair; baseline in m). Returns
/// ``focal``, ``cx``, ``cy`` and ``doffs`` in pixels and ``baseline``; depth is
/// ``baseline * focal / (disparity + doffs)``, in the baseline's unit.
///
/// Example:
///     >>> cam = cstr_rs.read_calib("calib_cam_to_cam/000000.txt")
///     >>> depth_m = cam["baseline"] * cam["focal"] / (pred.disparity + cam["doffs"])
#[pyfunction]
pub fn read_calib<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let camera = py.detach(|| cstr_core::formats::camera::Camera::read_calib(&path)).map_err(to_py)?;
    let out = PyDict::new(py);
    out.set_item("focal", camera.focal)?;
    if let Some((cx, cy)) = camera.principal_point {
        out.set_item("cx", cx)?;
        out.set_item("cy", cy)?;
    }
    out.set_item("baseline", camera.baseline)?;
    out.set_item("doffs", camera.doffs)?;
    Ok(out)
}

/// Reads a KITTI 16-bit disparity PNG as an ``(H, W)`` float32 array in pixels; ``0`` marks
/// pixels without ground truth (``valid = gt > 0``).
///
/// Example:
///     >>> gt = cstr_rs.read_kitti_disparity("disp_occ_0/000000_10.png")
#[pyfunction]
pub fn read_kitti_disparity<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let d = py.detach(|| cstr_core::formats::kitti::read_disparity(&path)).map_err(to_py)?;
    to_numpy(py, d.disparity, d.height, d.width)
}

/// Writes an ``(H, W)`` float32 disparity array as a KITTI 16-bit PNG (``round(d * 256)``).
///
/// Example:
///     >>> cstr_rs.write_kitti_disparity("000000_10.png", pred.disparity)
#[pyfunction]
pub fn write_kitti_disparity(py: Python<'_>, path: PathBuf, array: &Bound<'_, PyAny>) -> PyResult<()> {
    let p = plane::<f32>(array, "array")?;
    py.detach(|| cstr_core::formats::kitti::write_disparity(&path, p.width, p.height, &p.data)).map_err(to_py)
}

/// Stereo metrics of a predicted disparity against ground truth.
///
/// Args:
///     pred, gt: ``(H, W)`` float32 disparities.
///     valid: optional ``(H, W)`` bool mask of pixels to score.
///     occlusion: optional ``(H, W)`` float32 predicted occlusion probability.
///     gt_occlusion: optional ``(H, W)`` bool ground-truth occlusion mask (for ``occ_iou``).
///
/// Returns:
///     dict with ``epe``, ``px3``, ``d1``, ``occ_iou`` and ``n_valid``.
///
/// Example:
///     >>> cstr_rs.metrics(pred.disparity, gt, valid=gt > 0)["epe"]
#[pyfunction]
#[pyo3(signature = (pred, gt, valid = None, occlusion = None, gt_occlusion = None))]
pub fn metrics<'py>(
    py: Python<'py>,
    pred: &Bound<'py, PyAny>,
    gt: &Bound<'py, PyAny>,
    valid: Option<&Bound<'py, PyAny>>,
    occlusion: Option<&Bound<'py, PyAny>>,
    gt_occlusion: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let pred = plane::<f32>(pred, "pred")?;
    let gt = same_size(&pred, plane::<f32>(gt, "gt")?, "gt")?;
    let valid = optional(&pred, valid, "valid")?;
    let occlusion = optional(&pred, occlusion, "occlusion")?;
    let gt_occlusion = optional(&pred, gt_occlusion, "gt_occlusion")?;
    let m = cstr_core::metrics::compute(
        &pred.data,
        &gt.data,
        valid.as_ref().map(|p: &Plane<bool>| p.data.as_slice()),
        occlusion.as_ref().map(|p: &Plane<f32>| p.data.as_slice()),
        gt_occlusion.as_ref().map(|p: &Plane<bool>| p.data.as_slice()),
    );
    let out = PyDict::new(py);
    out.set_item("epe", m.epe)?;
    out.set_item("px3", m.px3)?;
    out.set_item("d1", m.d1)?;
    out.set_item("occ_iou", m.occ_iou)?;
    out.set_item("n_valid", m.n_valid)?;
    Ok(out)
}

fn optional<T: numpy::Element + Copy>(
    pred: &Plane<f32>,
    obj: Option<&Bound<'_, PyAny>>,
    name: &str,
) -> PyResult<Option<Plane<T>>> {
    obj.map(|o| plane::<T>(o, name).and_then(|p| same_size(pred, p, name))).transpose()
}

fn same_size<T>(pred: &Plane<f32>, other: Plane<T>, name: &str) -> PyResult<Plane<T>> {
    if (other.height, other.width) != (pred.height, pred.width) {
        return Err(PyValueError::new_err(format!(
            "pred is ({}, {}) but {name} is ({}, {})",
            pred.height, pred.width, other.height, other.width
        )));
    }
    Ok(other)
}
