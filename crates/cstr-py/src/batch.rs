//! Many pairs from Python: the CLI's pair discovery and its output writers
//! (`cstr_core::batch`), so that `cstr_rs.ray` finds the same pairs and writes the same files,
//! byte for byte, as `cstr-cli predict`.

use std::path::PathBuf;

use cstr_core::Prediction;
use cstr_core::batch::{Camera, NAME_PLACEHOLDER, OutputRequest, Pair, pairs, write_all};
use cstr_core::formats::png;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::plane;
use crate::errors::to_py;

/// The stereo pairs of a folder or list, found as ``cstr-cli predict`` finds them.
///
/// Args:
///     inputs: a list of one or two paths: a benchmark folder (KITTI ``image_2``/``image_3``,
///         Middlebury ``im0.png``/``im1.png`` scenes, ``left``/``right``), a list file of
///         ``LEFT RIGHT`` lines (relative to the file), two folders matched by file name, or
///         two images. Or a list of ``(left, right)`` tuples, each named by its left image.
///
/// Returns:
///     list of ``(name, left, right)`` tuples (``pathlib.Path`` paths); names are unique
///     (else ``ValueError``).
///
/// Example:
///     >>> name, left, right = cstr_rs.find_pairs(["KITTI_2015/training"])[0]
///     >>> name, left.name
///     ('000000_10', '000000_10.png')
#[pyfunction]
pub fn find_pairs(py: Python<'_>, inputs: &Bound<'_, PyAny>) -> PyResult<Vec<(String, PathBuf, PathBuf)>> {
    let found = match inputs.extract::<Vec<(PathBuf, PathBuf)>>() {
        Ok(explicit) => pairs::from_paths(explicit),
        Err(_) => {
            let paths: Vec<PathBuf> = inputs.extract()?;
            py.detach(|| pairs::find(&paths)).map_err(to_py)?
        }
    };
    pairs::check_unique_names(&found).map_err(to_py)?;
    Ok(found.into_iter().map(|Pair { name, left, right }| (name, left, right)).collect())
}

/// The files written for each pair, as ``cstr-cli predict --output-dir`` writes them: every path
/// is a template in which ``{name}`` is the pair's name, and the extension picks the format.
///
/// Args:
///     disparity: ``.pfm``, ``.png`` (KITTI uint16) or ``.npy``; default ``"{name}.pfm"`` when no
///         output is named.
///     occlusion: ``.png`` (0/255, or probability×255 with ``occlusion_prob``), ``.pfm`` or ``.npy``.
///     color: ``.png``, Turbo colours (``max_disparity`` sets the end of the scale).
///     depth, ply: depth map (``.pfm``/``.npy``) and point cloud (``.ply``); need the camera:
///         ``calib`` (a Middlebury calib.txt, depth in mm, or a KITTI calib_cam_to_cam.txt or
///         calib.txt, depth in m) or ``focal`` and ``baseline`` (and ``doffs``).
///
/// Raises:
///     ValueError: an unsupported extension, a template without ``{name}``, depth without camera.
///
/// Example:
///     >>> spec = cstr_rs.OutputSpec(disparity="{name}.png", occlusion="{name}_occ.png")
///     >>> {kind: str(p) for kind, p in spec.paths("out", "000000_10").items()}
///     {'disparity': 'out/000000_10.png', 'occlusion': 'out/000000_10_occ.png'}
#[pyclass(name = "OutputSpec", module = "cstr_rs", frozen)]
pub struct PyOutputSpec {
    request: OutputRequest,
}

#[pymethods]
impl PyOutputSpec {
    #[new]
    #[pyo3(signature = (
        disparity = None, occlusion = None, color = None, depth = None, ply = None, *,
        occlusion_prob = false, max_disparity = None, calib = None, focal = None, baseline = None, doffs = 0.0
    ))]
    #[allow(clippy::too_many_arguments)] // one keyword per `cstr-cli predict` option
    fn new(
        disparity: Option<PathBuf>,
        occlusion: Option<PathBuf>,
        color: Option<PathBuf>,
        depth: Option<PathBuf>,
        ply: Option<PathBuf>,
        occlusion_prob: bool,
        max_disparity: Option<f32>,
        calib: Option<PathBuf>,
        focal: Option<f64>,
        baseline: Option<f64>,
        doffs: f64,
    ) -> PyResult<Self> {
        let camera = Camera::from_options(calib.as_deref(), focal, baseline, doffs).map_err(to_py)?;
        let mut request =
            OutputRequest { disparity, occlusion, occlusion_prob, color, max_disparity, depth, ply, camera };
        if request.is_empty() {
            request.disparity = Some(PathBuf::from(format!("{NAME_PLACEHOLDER}.pfm")));
        }
        request.validate().map_err(to_py)?;
        request.check_templates().map_err(to_py)?;
        Ok(Self { request })
    }

    /// The output paths of pair ``name`` under ``directory``: a dict by kind (``disparity``, ...).
    fn paths<'py>(&self, py: Python<'py>, directory: PathBuf, name: &str) -> PyResult<Bound<'py, PyDict>> {
        paths_dict(py, &self.request.for_pair(&directory, name))
    }

    /// Whether every output of pair ``name`` exists already (outputs are renamed into place
    /// whole, so one that exists is complete): a resumed run skips such a pair.
    fn all_exist(&self, directory: PathBuf, name: &str) -> bool {
        self.request.for_pair(&directory, name).all_exist()
    }

    /// Writes the outputs of pair ``name`` under ``directory``, each atomically; the folders
    /// they go in (``directory``, and any subfolder a template names) are created if missing.
    /// If one output fails, those already written are removed again.
    ///
    /// Args:
    ///     disparity, occlusion: the ``(H, W)`` float32 arrays of a ``Prediction``.
    ///     left: the left image's path, needed for the point cloud's colours.
    ///
    /// Returns:
    ///     dict of the written paths by kind, as ``paths`` gives them.
    #[pyo3(signature = (directory, name, disparity, occlusion, left = None))]
    fn write<'py>(
        &self,
        py: Python<'py>,
        directory: PathBuf,
        name: &str,
        disparity: &Bound<'py, PyAny>,
        occlusion: &Bound<'py, PyAny>,
        left: Option<PathBuf>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let disparity = plane::<f32>(disparity, "disparity")?;
        let occlusion = plane::<f32>(occlusion, "occlusion")?;
        if (occlusion.width, occlusion.height) != (disparity.width, disparity.height) {
            return Err(pyo3::exceptions::PyValueError::new_err("disparity and occlusion differ in shape"));
        }
        let request = self.request.for_pair(&directory, name);
        let prediction = Prediction {
            width: disparity.width,
            height: disparity.height,
            disparity: disparity.data,
            occlusion: occlusion.data,
            disparity_low_res: Vec::new(), // no output is made from it
            low_res_width: 0,
            low_res_height: 0,
            // Not known for arrays handed in from Python; rendering reads only the maps.
            engine: cstr_core::Backend::default(),
        };
        py.detach(|| -> cstr_core::Result<()> {
            request.create_folders()?;
            let left_rgb = match (&left, request.needs_left_colors()) {
                (Some(path), true) => Some(png::open(path, "image")?.to_rgb8().into_raw()),
                _ => None,
            };
            write_all(&request.render(&prediction, left_rgb.as_deref())?)
        })
        .map_err(to_py)?;
        paths_dict(py, &request)
    }

    fn __repr__(&self) -> String {
        let fields: Vec<String> =
            self.request.named_paths().map(|(kind, path)| format!("{kind}='{}'", path.display())).collect();
        format!("OutputSpec({})", fields.join(", "))
    }
}

fn paths_dict<'py>(py: Python<'py>, request: &OutputRequest) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    for (kind, path) in request.named_paths() {
        dict.set_item(kind, path)?;
    }
    Ok(dict)
}
