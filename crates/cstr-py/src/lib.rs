//! `cstr_rs`: Python bindings for the CSTR stereo-depth engine in `cstr-core`.
//!
//! Thin by design: each binding extracts its arguments, calls the core and converts the
//! result. The native module is `cstr_rs._native`; `python/cstr_rs/__init__.py` re-exports it.

use pyo3::prelude::*;

// The extension's own allocations (the interpreter keeps its own) go to mimalloc, the global
// allocator of `cstr-alloc`, as in the CLI.
use cstr_alloc as _;

mod arrays;
mod batch;
mod errors;
mod ext;
mod formats;
mod model;

#[pymodule]
#[pyo3(name = "_native")]
fn cstr_rs(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("CstrError", m.py().get_type::<errors::CstrError>())?;
    m.add("RandomWeightsWarning", m.py().get_type::<errors::RandomWeightsWarning>())?;
    m.add_class::<model::PyModel>()?;
    m.add_class::<model::PyPrediction>()?;
    m.add_class::<batch::PyOutputSpec>()?;
    m.add_function(wrap_pyfunction!(batch::find_pairs, m)?)?;
    m.add_function(wrap_pyfunction!(model::isa_levels, m)?)?;
    m.add_function(wrap_pyfunction!(model::physical_cores, m)?)?;
    m.add_function(wrap_pyfunction!(model::default_plan_for, m)?)?;
    m.add_function(wrap_pyfunction!(formats::read_image, m)?)?;
    m.add_function(wrap_pyfunction!(formats::read_pfm, m)?)?;
    m.add_function(wrap_pyfunction!(formats::write_pfm, m)?)?;
    m.add_function(wrap_pyfunction!(ext::convert_checkpoint, m)?)?;
    m.add_function(wrap_pyfunction!(ext::read_calib, m)?)?;
    m.add_function(wrap_pyfunction!(ext::read_kitti_disparity, m)?)?;
    m.add_function(wrap_pyfunction!(ext::write_kitti_disparity, m)?)?;
    m.add_function(wrap_pyfunction!(ext::metrics, m)?)?;
    Ok(())
}
