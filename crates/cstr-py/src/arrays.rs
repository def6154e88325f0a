//! numpy ↔ Rust conversions: images in, float planes in and out.
//!
//! Inputs are read through `PyReadonlyArray`, which accepts read-only arrays and walks any
//! strides, so views, slices and Fortran-ordered arrays need no `np.ascontiguousarray`.

use cstr_core::NormalizedImage;
use numpy::ndarray::Array2;
use numpy::{
    Element, IntoPyArray, PyArray2, PyArrayDescrMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use crate::errors::to_py;

/// A row-major `height × width` plane copied out of a 2-D array.
pub struct Plane<T> {
    pub width: usize,
    pub height: usize,
    pub data: Vec<T>,
}

/// A stereo input: `(H, W, 3)` or `(H, W)` / `(H, W, 1)` grayscale, `uint8` or `float32` in
/// `[0, 1]`, normalised the way the official pipeline does.
pub fn image(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<NormalizedImage> {
    let array = untyped(obj, name)?;
    let (height, width, channels) = image_shape(array.shape(), name)?;
    let py = obj.py();
    let dtype = array.dtype();
    if dtype.is_equiv_to(&numpy::dtype::<u8>(py)) {
        rgb8_image(to_rgb(values::<u8>(obj)?, channels), width, height, name)
    } else if dtype.is_equiv_to(&numpy::dtype::<f32>(py)) {
        let values = values::<f32>(obj)?;
        check_unit_range(&values, name)?;
        NormalizedImage::from_unit_rgb(&to_planar(&values, channels), width, height).map_err(to_py)
    } else {
        Err(PyValueError::new_err(format!("{name} image has dtype {dtype}; expected uint8 (0-255) or float32 (0-1)")))
    }
}

/// 8-bit input goes through `from_rgb8`, the very path the CLI takes for decoded files.
fn rgb8_image(rgb: Vec<u8>, width: usize, height: usize, name: &str) -> PyResult<NormalizedImage> {
    let img = match (u32::try_from(width), u32::try_from(height)) {
        (Ok(w), Ok(h)) => image::RgbImage::from_raw(w, h, rgb),
        _ => None,
    };
    let img = img.ok_or_else(|| PyValueError::new_err(format!("{name} image is too large")))?;
    Ok(NormalizedImage::from_rgb8(&img))
}

/// A 2-D array of element type `T`, copied in row-major order.
pub fn plane<T: Element + Copy>(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Plane<T>> {
    let array = untyped(obj, name)?;
    let shape = array.shape();
    if shape.len() != 2 {
        return Err(PyValueError::new_err(format!(
            "{name} must be a 2-D (H, W) array, got shape {}",
            shape_str(shape)
        )));
    }
    let (height, width) = (shape[0], shape[1]);
    let want = numpy::dtype::<T>(obj.py());
    if !array.dtype().is_equiv_to(&want) {
        return Err(PyValueError::new_err(format!("{name} has dtype {}; expected {want}", array.dtype())));
    }
    Ok(Plane { width, height, data: values::<T>(obj)? })
}

/// A fresh `height × width` float32 array that takes ownership of `data` (no copy).
pub fn to_numpy<'py>(
    py: Python<'py>,
    data: Vec<f32>,
    height: usize,
    width: usize,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let array = Array2::from_shape_vec((height, width), data)
        .map_err(|e| PyValueError::new_err(format!("internal: {height}x{width} plane: {e}")))?;
    Ok(array.into_pyarray(py))
}

fn untyped<'a, 'py>(obj: &'a Bound<'py, PyAny>, name: &str) -> PyResult<&'a Bound<'py, PyUntypedArray>> {
    obj.cast::<PyUntypedArray>().map_err(|_| {
        let type_name = obj.get_type().name().map(|n| n.to_string()).unwrap_or_default();
        PyTypeError::new_err(format!("{name} must be a numpy.ndarray, got {type_name}"))
    })
}

/// `(height, width, channels)` of an image array, or a `ValueError` naming its shape.
fn image_shape(shape: &[usize], name: &str) -> PyResult<(usize, usize, usize)> {
    let dims = match *shape {
        [h, w] => (h, w, 1),
        [h, w, c @ (1 | 3)] => (h, w, c),
        _ => {
            return Err(PyValueError::new_err(format!(
                "{name} image has shape {}; expected (H, W, 3) RGB or (H, W) grayscale",
                shape_str(shape)
            )));
        }
    };
    if dims.0 == 0 || dims.1 == 0 {
        return Err(PyValueError::new_err(format!(
            "{name} image has shape {}; height and width must be at least 1",
            shape_str(shape)
        )));
    }
    Ok(dims)
}

/// All elements in logical (C) order, whatever the strides.
fn values<T: Element + Copy>(obj: &Bound<'_, PyAny>) -> PyResult<Vec<T>> {
    let array = obj.extract::<PyReadonlyArrayDyn<'_, T>>()?;
    // `as_slice` also accepts Fortran-contiguous arrays, whose memory order is not C order.
    if array.is_c_contiguous()
        && let Ok(contiguous) = array.as_slice()
    {
        return Ok(contiguous.to_vec());
    }
    Ok(array.as_array().iter().copied().collect())
}

/// Interleaved RGB bytes; grayscale is replicated to three channels.
fn to_rgb(values: Vec<u8>, channels: usize) -> Vec<u8> {
    if channels == 3 { values } else { values.iter().flat_map(|&v| [v; 3]).collect() }
}

/// Interleaved `H×W×channels` to planar `[3, H, W]`; grayscale is replicated.
fn to_planar(values: &[f32], channels: usize) -> Vec<f32> {
    let pixels = values.len() / channels;
    (0..3).flat_map(|c| (0..pixels).map(move |i| values[i * channels + c.min(channels - 1)])).collect()
}

/// Float images must be finite and in `[0, 1]`; 0-255 floats would otherwise run silently wrong.
fn check_unit_range(values: &[f32], name: &str) -> PyResult<()> {
    if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
        return Err(PyValueError::new_err(format!("{name} image holds a non-finite value ({bad})")));
    }
    if let Some(bad) = values.iter().find(|v| !(0.0..=1.0).contains(*v)) {
        return Err(PyValueError::new_err(format!(
            "{name} image holds {bad}, outside [0, 1]; float images must be scaled to [0, 1] \
             (divide 8-bit values by 255)"
        )));
    }
    Ok(())
}

/// Python's tuple notation: `(136, 212, 4)`, `(5,)`.
fn shape_str(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    }
}
