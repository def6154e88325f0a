//! File formats: images, PFM reading and writing.

use std::path::PathBuf;

use cstr_core::formats::pfm;
use numpy::{PyArray2, PyArray3, PyArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{plane, to_numpy};
use crate::errors::to_py;

/// Reads a PFM file as an ``(H, W)`` float32 array, rows top-down (a 3-channel file keeps its
/// first channel).
///
/// Example:
///     >>> disp = cstr_rs.read_pfm("disp0GT.pfm")
///     >>> disp.shape, disp.dtype
///     ((1988, 2964), dtype('float32'))
#[pyfunction]
pub fn read_pfm<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let pfm = py.detach(|| pfm::read(&path)).map_err(to_py)?;
    to_numpy(py, pfm.data, pfm.height, pfm.width)
}

/// Writes an ``(H, W)`` float32 array as a little-endian single-channel PFM. The file is
/// replaced atomically (written to a temporary file, then renamed).
///
/// Example:
///     >>> cstr_rs.write_pfm("disp.pfm", pred.disparity)
#[pyfunction]
pub fn write_pfm(py: Python<'_>, path: PathBuf, array: &Bound<'_, PyAny>) -> PyResult<()> {
    let p = plane::<f32>(array, "array")?;
    py.detach(|| pfm::write(&path, p.width, p.height, &p.data)).map_err(to_py)
}

/// Decodes an image file (PNG or JPEG; gray, RGBA and 16-bit are converted to 8-bit RGB as
/// the model sees them) as an ``(H, W, 3)`` uint8 array.
///
/// Example:
///     >>> left = cstr_rs.read_image("left.png")
///     >>> left.shape, left.dtype
///     ((375, 1242, 3), dtype('uint8'))
#[pyfunction]
pub fn read_image<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let img = py.detach(|| cstr_core::input::open_rgb8(&path)).map_err(to_py)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    numpy::PyArray1::from_vec(py, img.into_raw()).reshape([h, w, 3])
}
