//! `cstr_rs.Model` and `cstr_rs.Prediction`.
//!
//! Inputs are converted while holding the GIL (they borrow numpy memory); the forward pass
//! then runs with the GIL released, so other Python threads, and other predictions on the same
//! model, proceed in parallel.

use std::path::PathBuf;

use cstr_core::batch::{JobPlan, default_plan};
use cstr_core::{Backend, Level, Model, NormalizedImage, Precision, Prediction};
use numpy::PyArray2;
use pyo3::exceptions::{PyKeyError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyList;

use crate::arrays::{image, to_numpy};
use crate::errors::{to_py, with_context};

/// The names of a prediction's arrays, in `keys()` order.
const KEYS: [&str; 3] = ["disparity", "occlusion", "disparity_low_res"];

/// A CSTR model loaded from a `.safetensors` file with the official parameter names.
///
/// Args:
///     path: the weights file (``str`` or ``os.PathLike``). ``None`` (default) looks where the
///         CLI does: ``$CSTR_WEIGHTS``, then the user's data folder (``$XDG_DATA_HOME/cstr-rs``
///         or ``~/.local/share/cstr-rs`` on Linux); ``FileNotFoundError`` names the places tried.
///     backend: ``"native"`` (default, the host kernels), or the burn engine on ``"flex"``,
///         ``"ndarray"`` or ``"wgpu"`` (wgpu only in a wheel built with the ``wgpu`` feature,
///         else ``ValueError``).
///     precision: ``"f32"`` (default, matches the official code) or ``"bf16"`` (the
///         transformer's and the fusion's products with bf16 inputs and f32 sums: faster, not
///         bit-faithful; needs a bf16 dot product: AVX512-BF16 (AMD Zen 4/5, Intel Cooper Lake
///         and later), AMX-BF16 or Arm FEAT_BF16, else ``ValueError``).
///     threads: size of the process-wide compute thread pool; ``None`` keeps the size it has,
///         or starts it at ``RAYON_NUM_THREADS``, else one thread per physical core this
///         process may use (``physical_cores()``). It can be set once per process.
///     max_memory: refuse (``ValueError``) inputs whose estimated peak memory in bytes is
///         above this, before any work starts; ``None`` (default) sets no limit.
///     isa: instruction-set level of the host kernels (on flex and ndarray, those of the burn
///         engine's custom operations): ``"portable"``, ``"avx2"``, ``"avx512"`` or
///         ``"amx"`` on x86-64, ``"portable"`` or ``"neon"`` on aarch64; ``None`` (default)
///         takes the highest this CPU has, capped by ``CSTR_ISA``. A level the CPU lacks (or
///         one of the other architecture) is a ``ValueError`` naming what is missing.
///
/// Example:
///     >>> import numpy as np, cstr_rs
///     >>> model = cstr_rs.Model("cstr.safetensors")
///     >>> left = np.zeros((136, 212, 3), np.uint8); right = left.copy()
///     >>> pred = model.predict(left, right)
///     >>> pred.disparity.shape
///     (136, 212)
#[pyclass(name = "Model", module = "cstr_rs", frozen)]
pub struct PyModel {
    inner: Model,
    path: PathBuf,
}

#[pymethods]
impl PyModel {
    #[new]
    #[pyo3(signature = (path = None, backend = "native", threads = None, max_memory = None, precision = "f32", isa = None))]
    fn new(
        py: Python<'_>,
        path: Option<PathBuf>,
        backend: &str,
        threads: Option<usize>,
        max_memory: Option<u64>,
        precision: &str,
        isa: Option<&str>,
    ) -> PyResult<Self> {
        let path = path.map_or_else(cstr_core::find_weights, Ok).map_err(to_py)?;
        let backend: Backend = backend.parse().map_err(to_py)?;
        let precision: Precision = precision.parse().map_err(to_py)?;
        let isa = isa.map(str::parse::<Level>).transpose().map_err(|e| to_py(e.into()))?;
        match threads {
            Some(threads) => cstr_core::set_num_threads(threads).map_err(to_py)?,
            None => cstr_core::use_default_threads(),
        }
        if backend == Backend::Native {
            // mimalloc's options only: the process's other libraries keep their pages.
            cstr_alloc::tune_for_native(cstr_alloc::Scope::Allocator);
        }
        let inner = py
            .detach(|| {
                let model = Model::load(&path, backend)?;
                let model = match isa {
                    Some(level) => model.with_isa(level)?,
                    None => model,
                };
                model.with_precision(precision)
            })
            .map_err(to_py)?
            .with_max_memory(max_memory);
        crate::errors::warn_if_random(py, &path, inner.random_weights())?;
        Ok(Self { inner, path })
    }

    /// Predicts disparity and occlusion for one rectified stereo pair.
    ///
    /// Args:
    ///     left, right: ``(H, W, 3)`` RGB or ``(H, W)`` grayscale arrays, ``uint8`` (0-255)
    ///         or ``float32`` (0-1), of one size. Any strides; read-only arrays are fine.
    ///
    /// Returns:
    ///     Prediction: ``disparity`` and ``occlusion`` ``(H, W)`` float32 arrays, and
    ///     ``disparity_low_res`` ``(ceil(H/4), ceil(W/4))``.
    ///
    /// Raises:
    ///     ValueError: bad shape or dtype, different sizes, non-finite or out-of-range floats.
    ///
    /// Example:
    ///     >>> pred = model.predict(left, right)
    ///     >>> depth_m = focal_px * baseline_m / pred.disparity
    fn predict(&self, py: Python<'_>, left: &Bound<'_, PyAny>, right: &Bound<'_, PyAny>) -> PyResult<PyPrediction> {
        let (left, right) = (image(left, "left")?, image(right, "right")?);
        let prediction = py.detach(|| self.inner.predict_normalized(&left, &right)).map_err(to_py)?;
        PyPrediction::new(py, prediction)
    }

    /// Predicts several pairs; each result equals what ``predict`` gives for that pair alone.
    ///
    /// Args:
    ///     pairs: a sequence of ``(left, right)`` tuples (pairs may differ in size).
    ///     jobs: how many pairs run at once, each on the pool's threads ÷ ``jobs``; the results
    ///         are the same, bit for bit, whatever ``jobs``. ``None`` (default) picks it as
    ///         ``default_plan`` does for the pool's size, the largest pair and ``max_memory``
    ///         (1 where one pair uses the threads well, and on the burn engine).
    ///
    /// Returns:
    ///     list[Prediction], in the order of ``pairs``.
    ///
    /// Raises:
    ///     ValueError: a bad pair (naming it), or ``jobs`` < 1.
    ///
    /// Example:
    ///     >>> preds = model.predict_batch([(l0, r0), (l1, r1)], jobs=2)
    ///     >>> [p.disparity.mean() for p in preds]
    #[pyo3(signature = (pairs, jobs = None))]
    fn predict_batch(
        &self,
        py: Python<'_>,
        pairs: Vec<(Bound<'_, PyAny>, Bound<'_, PyAny>)>,
        jobs: Option<usize>,
    ) -> PyResult<Vec<PyPrediction>> {
        let inputs = pairs
            .iter()
            .enumerate()
            .map(|(i, (l, r))| batch_pair(l, r).map_err(|e| with_context(py, e, &format!("pair {i}"))))
            .collect::<PyResult<Vec<_>>>()?;
        let threads = cstr_core::pool_threads();
        let plan = match jobs {
            Some(0) => return Err(PyValueError::new_err("jobs must be at least 1")),
            Some(jobs) => JobPlan::split(threads, jobs, inputs.len()),
            None => {
                let largest = inputs.iter().map(|(l, _)| (l.height, l.width)).max_by_key(|&(h, w)| h * w);
                let (backend, limit) = (self.inner.backend(), self.inner.max_memory());
                default_plan(backend, threads, limit, largest.unwrap_or((0, 0)), inputs.len())
            }
        };
        let predictions = py.detach(|| self.inner.predict_batch_in_flight(&inputs, plan)).map_err(to_py)?;
        predictions.into_iter().map(|p| PyPrediction::new(py, p)).collect()
    }

    /// Number of transformer attention layers in the loaded weights.
    #[getter]
    fn num_layers(&self) -> usize {
        self.inner.num_layers()
    }

    /// The engine, ``"native"``, ``"flex"``, ``"ndarray"`` or ``"wgpu"``.
    #[getter]
    fn backend(&self) -> &'static str {
        self.inner.backend().name()
    }

    /// The arithmetic, ``"f32"`` or ``"bf16"``.
    #[getter]
    fn precision(&self) -> &'static str {
        self.inner.precision().name()
    }

    /// The instruction-set level the host kernels run at (the native engine's, or the burn
    /// engine's custom operations' on flex and ndarray); ``None`` where none run (wgpu).
    #[getter]
    fn isa(&self) -> Option<&'static str> {
        self.inner.isa().map(|isa| isa.name())
    }

    fn __repr__(&self) -> String {
        format!(
            "Model('{}', backend='{}', precision='{}', isa={}, num_layers={})",
            self.path.display(),
            self.inner.backend().name(),
            self.inner.precision().name(),
            self.inner.isa().map_or("None".to_string(), |isa| format!("'{isa}'")),
            self.inner.num_layers()
        )
    }
}

/// One pair of a batch, normalised and size-checked (so the error can name the pair).
fn batch_pair(left: &Bound<'_, PyAny>, right: &Bound<'_, PyAny>) -> PyResult<(NormalizedImage, NormalizedImage)> {
    let (left, right) = (image(left, "left")?, image(right, "right")?);
    cstr_core::input::check_pair(&left, &right).map_err(to_py)?;
    Ok((left, right))
}

/// What the model predicts for one pair: float32 numpy arrays, also reachable as
/// ``pred["disparity"]`` (``keys()`` lists them, ``dict(pred)`` copies them out).
#[pyclass(name = "Prediction", module = "cstr_rs", frozen)]
pub struct PyPrediction {
    /// ``(H, W)`` disparity in pixels of the input (left image's x minus matched right x).
    #[pyo3(get)]
    disparity: Py<PyArray2<f32>>,
    /// ``(H, W)`` probability that the left pixel is occluded in the right image.
    #[pyo3(get)]
    occlusion: Py<PyArray2<f32>>,
    /// ``(ceil(H/4), ceil(W/4))`` raw disparity before upsampling, already in full-size pixels.
    #[pyo3(get)]
    disparity_low_res: Py<PyArray2<f32>>,
    /// Input width.
    #[pyo3(get)]
    width: usize,
    /// Input height.
    #[pyo3(get)]
    height: usize,
    /// The engine that computed it: ``"native"``, or the burn backend that ran the burn engine.
    #[pyo3(get)]
    engine: &'static str,
}

impl PyPrediction {
    fn new(py: Python<'_>, p: Prediction) -> PyResult<Self> {
        Ok(Self {
            disparity: to_numpy(py, p.disparity, p.height, p.width)?.unbind(),
            occlusion: to_numpy(py, p.occlusion, p.height, p.width)?.unbind(),
            disparity_low_res: to_numpy(py, p.disparity_low_res, p.low_res_height, p.low_res_width)?.unbind(),
            width: p.width,
            height: p.height,
            engine: p.engine.name(),
        })
    }

    fn get(&self, key: &str) -> Option<&Py<PyArray2<f32>>> {
        match key {
            "disparity" => Some(&self.disparity),
            "occlusion" => Some(&self.occlusion),
            "disparity_low_res" => Some(&self.disparity_low_res),
            _ => None,
        }
    }
}

#[pymethods]
impl PyPrediction {
    fn __getitem__(&self, py: Python<'_>, key: &str) -> PyResult<Py<PyArray2<f32>>> {
        self.get(key)
            .map(|a| a.clone_ref(py))
            .ok_or_else(|| PyKeyError::new_err(format!("{key:?} (keys: {})", KEYS.join(", "))))
    }

    fn __contains__(&self, key: &str) -> bool {
        self.get(key).is_some()
    }

    fn __len__(&self) -> usize {
        KEYS.len()
    }

    fn __iter__<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        PyList::new(py, KEYS)?.try_iter().map(Bound::into_any)
    }

    /// The array names: ``["disparity", "occlusion", "disparity_low_res"]``.
    fn keys(&self) -> Vec<&'static str> {
        KEYS.to_vec()
    }

    fn __repr__(&self) -> String {
        format!("Prediction(height={}, width={}, keys={:?})", self.height, self.width, KEYS).replace('"', "'")
    }
}

/// The instruction-set levels this CPU has, lowest first: the values ``Model(isa=...)`` takes
/// here. ``CSTR_ISA`` does not shorten the list (it caps only the default level).
///
/// Example:
///     >>> cstr_rs.isa_levels()
///     ['portable', 'avx2']
#[pyfunction]
pub fn isa_levels() -> Vec<&'static str> {
    Level::ALL.into_iter().filter(|level| level.missing_features().is_empty()).map(Level::name).collect()
}

/// The physical cores this process may run on (SMT siblings counted once, within its CPU
/// affinity and cgroup quota): the size ``Model(threads=None)`` starts the pool at where
/// ``RAYON_NUM_THREADS`` is not set.
///
/// Example:
///     >>> cstr_rs.physical_cores()
///     16
#[pyfunction]
pub fn physical_cores() -> usize {
    cstr_core::physical_cores()
}

/// How to run many pairs of one size on ``threads`` threads, as ``cstr-cli predict`` and
/// ``Model.predict_batch(jobs=None)`` choose it: each pair on the most threads that the native
/// engine's scaling curve still runs at 80 % efficiency or more, as many pairs at once as fill
/// ``threads`` and fit in ``memory_limit`` bytes (``None``: no limit) by the engine's
/// peak-memory estimate. On a cluster, the same split of one machine's CPUs gives Ray actors and
/// threads per actor.
///
/// Args:
///     threads: the threads in all (``None``: ``physical_cores()``).
///     height, width: the pairs' size (default KITTI's).
///     memory_limit: bytes all pairs in flight may take together.
///
/// Returns:
///     ``(jobs, threads_per_job)``.
///
/// Example:
///     >>> cstr_rs.default_plan(64)
///     (2, 32)
#[pyfunction]
#[pyo3(name = "default_plan", signature = (threads = None, height = 375, width = 1242, *, memory_limit = None))]
pub fn default_plan_for(
    threads: Option<usize>,
    height: usize,
    width: usize,
    memory_limit: Option<u64>,
) -> PyResult<(usize, usize)> {
    let threads = threads.unwrap_or_else(cstr_core::physical_cores);
    if threads == 0 {
        return Err(PyValueError::new_err("threads must be at least 1"));
    }
    let plan = default_plan(Backend::Native, threads, memory_limit, (height, width), usize::MAX);
    Ok((plan.jobs, plan.threads_per_job))
}
