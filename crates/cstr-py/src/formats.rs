//! File formats: PFM reading and writing.

use std::path::PathBuf;

use cstr_core::formats::pfm;
use numpy::PyArray2;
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
    py.detach(|| pfm::write(&path, p.width, p.height, &p.data))
        .map_err(to_py)
}
