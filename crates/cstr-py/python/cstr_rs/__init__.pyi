"""Type stubs for cstr_rs, the Python bindings of the CSTR stereo-depth engine."""

import os
from typing import Any, Dict, Iterator, List, Literal, Optional, Sequence, Tuple, TypedDict, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, "os.PathLike[str]"]
_Image = Union[npt.NDArray[np.uint8], npt.NDArray[np.float32]]
_Key = Literal["disparity", "occlusion", "disparity_low_res"]

class CstrError(Exception):
    """An engine error that is not a bad argument or a missing file: weights that are not a
    CSTR state dict, a corrupt PFM file, and the like."""

class RandomWeightsWarning(UserWarning):
    """Warned by ``Model(...)`` when the weights' file marks them random (the committed test
    fixture's): the outputs check the pipeline and are not depth."""

class Prediction:
    """What the model predicts for one pair. Dict-like: ``pred["disparity"]``, ``pred.keys()``,
    ``dict(pred)``.

    Example:
        >>> pred = model.predict(left, right)
        >>> pred.disparity.shape == left.shape[:2]
        True
    """

    @property
    def disparity(self) -> npt.NDArray[np.float32]:
        """``(H, W)`` disparity in pixels of the input."""
    @property
    def occlusion(self) -> npt.NDArray[np.float32]:
        """``(H, W)`` probability that the left pixel is occluded in the right image."""
    @property
    def disparity_low_res(self) -> npt.NDArray[np.float32]:
        """``(ceil(H/4), ceil(W/4))`` disparity before upsampling, in full-size pixels."""
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    def __getitem__(self, key: _Key) -> npt.NDArray[np.float32]: ...
    def __contains__(self, key: object) -> bool: ...
    def __len__(self) -> int: ...
    def __iter__(self) -> Iterator[str]: ...
    def keys(self) -> List[str]:
        """``["disparity", "occlusion", "disparity_low_res"]``."""

class Model:
    """A CSTR model loaded from a ``.safetensors`` file with the official parameter names.

    Args:
        path: the weights file; ``None`` looks at ``$CSTR_WEIGHTS``, then the user's data
            folder (``$XDG_DATA_HOME/cstr-rs`` or ``~/.local/share/cstr-rs`` on Linux).
        backend: ``"native"`` (default, the host kernels), or the burn engine on ``"flex"``,
            ``"ndarray"`` or ``"wgpu"`` (wgpu only in a wheel built with the ``wgpu``
            feature, else ``ValueError``).
        precision: ``"f32"`` (default, matches the official code) or ``"bf16"`` (the
            transformer's and the fusion's products with bf16 inputs and f32 sums: faster,
            not bit-faithful; needs a bf16 dot product: AVX512-BF16, AMX-BF16 or Arm
            FEAT_BF16).
        threads: size of the process-wide compute thread pool; ``None`` keeps the size it has,
            or starts it at ``RAYON_NUM_THREADS``, else one thread per physical core this
            process may use (``physical_cores()``). It can be set once per process.
        max_memory: refuse (``ValueError``) inputs whose estimated peak memory in bytes is
            above this, before any work starts; ``None`` (default) sets no limit.
        isa: instruction-set level of the host kernels (the native engine's, and on flex and
            ndarray the burn engine's custom operations'): ``"portable"``, ``"avx2"``,
            ``"avx512"`` or ``"amx"`` on x86-64, ``"portable"`` or ``"neon"`` on aarch64;
            ``None`` takes the highest this CPU has, capped by the ``CSTR_ISA`` environment
            variable.

    Raises:
        FileNotFoundError: ``path`` does not exist, or none was given and none was found
            (the message names the places tried).
        CstrError: the file is not CSTR weights.
        ValueError: unknown backend, precision or isa, bf16 on a CPU without a bf16 dot
            product or at an isa without one (``"portable"``, ``"avx2"``), an isa this CPU
            lacks, or bad thread count.

    Warns:
        RandomWeightsWarning: the file's metadata marks its weights random.

    Example:
        >>> import numpy as np, cstr_rs
        >>> model = cstr_rs.Model("cstr.safetensors")
        >>> pred = model.predict(left, right)       # (H, W, 3) uint8 arrays
        >>> pred.disparity.shape
        (375, 1242)
    """

    def __init__(
        self,
        path: Optional[_Path] = None,
        backend: Literal["native", "flex", "ndarray", "wgpu"] = "native",
        threads: Optional[int] = None,
        max_memory: Optional[int] = None,
        precision: Literal["f32", "bf16"] = "f32",
        isa: Optional[Literal["portable", "avx2", "avx512", "amx", "neon"]] = None,
    ) -> None: ...
    @property
    def num_layers(self) -> int:
        """Number of transformer attention layers in the weights."""
    @property
    def backend(self) -> str:
        """The engine: ``"native"``, ``"flex"``, ``"ndarray"`` or ``"wgpu"``."""
    @property
    def precision(self) -> str:
        """``"f32"`` or ``"bf16"``."""
    @property
    def isa(self) -> Optional[str]:
        """The host kernels' instruction-set level: ``"portable"``, ``"avx2"``, ``"avx512"``,
        ``"amx"`` or ``"neon"``, for the native engine and for the burn engine's custom
        operations on flex and ndarray; ``None`` on a device that runs no host kernels (wgpu)."""
    def predict(self, left: _Image, right: _Image) -> Prediction:
        """Predicts one rectified pair: ``(H, W, 3)`` RGB or ``(H, W)`` grayscale, ``uint8``
        (0-255) or ``float32`` (0-1), both of one size. Runs without the GIL.

        Raises:
            ValueError: bad shape or dtype, different sizes, non-finite or out-of-range floats.

        Example:
            >>> pred = model.predict(left, right)
            >>> depth_m = focal_px * baseline_m / pred.disparity
        """
    def predict_batch(self, pairs: Sequence[Tuple[_Image, _Image]], jobs: Optional[int] = None) -> List[Prediction]:
        """Predicts several ``(left, right)`` pairs; each result equals ``predict`` on that pair.
        ``jobs`` pairs run at once, each on the pool's threads ÷ ``jobs``, with the same results
        bit for bit; ``None`` picks it as ``default_plan`` does (1 where one pair uses the
        threads well, and on the burn engine). Runs without the GIL.

        Raises:
            ValueError: a bad pair (naming it), or ``jobs`` < 1.

        Example:
            >>> preds = model.predict_batch([(l0, r0), (l1, r1)], jobs=2)
        """

def physical_cores() -> int:
    """The physical cores this process may run on (SMT siblings counted once, within its CPU
    affinity and cgroup quota): where ``Model(threads=None)`` starts the pool, unless
    ``RAYON_NUM_THREADS`` is set."""

def default_plan(
    threads: Optional[int] = None, height: int = 375, width: int = 1242, *, memory_limit: Optional[int] = None
) -> Tuple[int, int]:
    """``(jobs, threads_per_job)`` for many ``height`` × ``width`` pairs on ``threads`` threads
    (``None``: ``physical_cores()``), as ``cstr-cli predict`` and ``predict_batch(jobs=None)``
    choose: each pair on the most threads the native engine's scaling curve runs at 80 %
    efficiency or more, as many pairs at once as fill ``threads`` and fit in ``memory_limit``
    bytes. The same split of one machine's CPUs gives Ray actors and threads per actor.

    Example:
        >>> cstr_rs.default_plan(64)
        (2, 32)
    """

def isa_levels() -> List[str]:
    """The instruction-set levels this CPU has, lowest first (``"portable"``, ``"avx2"``,
    ``"avx512"``, ``"amx"`` on x86-64; ``"portable"``, ``"neon"`` on aarch64): the values
    ``Model(isa=...)`` accepts here. ``CSTR_ISA`` caps only the default level, not this list."""

def read_pfm(path: _Path) -> npt.NDArray[np.float32]:
    """Reads a PFM file as an ``(H, W)`` float32 array, rows top-down.

    Example:
        >>> gt = cstr_rs.read_pfm("disp0GT.pfm")
    """

def write_pfm(path: _Path, array: npt.NDArray[np.float32]) -> None:
    """Writes an ``(H, W)`` float32 array as a little-endian PFM (atomically replaced).

    Example:
        >>> cstr_rs.write_pfm("disp.pfm", pred.disparity)
    """

class Calib(TypedDict):
    focal: float
    cx: float
    cy: float
    baseline: float
    doffs: float

def read_calib(path: _Path) -> Calib:
    """Reads a calibration file as ``cstr-cli predict --calib`` does: a Middlebury
    ``calib.txt`` (baseline in mm) or a KITTI ``calib_cam_to_cam.txt`` / ``calib.txt`` (the
    colour pair; baseline in m). Depth is ``baseline * focal / (disparity + doffs)``.

    Example:
        >>> cam = cstr_rs.read_calib("calib_cam_to_cam/000000.txt")
        >>> depth_m = cam["baseline"] * cam["focal"] / (pred.disparity + cam["doffs"])
    """

class Metrics(TypedDict):
    epe: float
    px3: float
    d1: float
    occ_iou: Optional[float]
    n_valid: int

def convert_checkpoint(src: _Path, dst: _Path) -> Dict[str, Any]:
    """Converts an official PyTorch checkpoint to ``.safetensors``; returns a report with
    ``layers``, ``parameters``, ``kept_tensors`` and ``dropped`` (entries left out).

    Example:
        >>> report = cstr_rs.convert_checkpoint("kitti_finetuned.pth.tar", "cstr.safetensors")
        >>> report["layers"], report["parameters"]
    """

def read_image(path: _Path) -> npt.NDArray[np.uint8]:
    """Decodes a PNG/JPEG as an ``(H, W, 3)`` uint8 array (gray, RGBA, 16-bit → 8-bit RGB).

    Example:
        >>> left = cstr_rs.read_image("left.png")
    """

def read_kitti_disparity(path: _Path) -> npt.NDArray[np.float32]:
    """Reads a KITTI 16-bit disparity PNG in pixels; ``0`` marks pixels without ground truth.

    Example:
        >>> gt = cstr_rs.read_kitti_disparity("disp_occ_0/000000_10.png")
    """

def write_kitti_disparity(path: _Path, array: npt.NDArray[np.float32]) -> None:
    """Writes an ``(H, W)`` float32 disparity as a KITTI 16-bit PNG.

    Example:
        >>> cstr_rs.write_kitti_disparity("000000_10.png", pred.disparity)
    """

def metrics(
    pred: npt.NDArray[np.float32],
    gt: npt.NDArray[np.float32],
    valid: Optional[npt.NDArray[np.bool_]] = None,
    occlusion: Optional[npt.NDArray[np.float32]] = None,
    gt_occlusion: Optional[npt.NDArray[np.bool_]] = None,
) -> Metrics:
    """End-point error, >3 px and D1 outlier rates, occlusion IoU over the valid pixels.

    Example:
        >>> cstr_rs.metrics(pred.disparity, gt, valid=gt > 0)["epe"]
    """

def find_pairs(
    inputs: Union[Sequence[_Path], Sequence[Tuple[_Path, _Path]]],
) -> List[Tuple[str, "os.PathLike[str]", "os.PathLike[str]"]]:
    """The stereo pairs of a folder or list, found as ``cstr-cli predict`` finds them:
    ``[folder]`` (KITTI, Middlebury or left/right layout), ``[list_file]``, ``[left_dir,
    right_dir]`` (matched by file name), ``[left, right]`` images, or ``(left, right)`` tuples.
    Returns ``(name, left, right)`` tuples with unique names (else ``ValueError``).

    Example:
        >>> name, left, right = cstr_rs.find_pairs(["KITTI_2015/training"])[0]
    """

class OutputSpec:
    """The files ``cstr-cli predict --output-dir`` writes per pair: ``{name}`` templates whose
    extension picks the format (disparity .pfm/.png/.npy, occlusion .png/.pfm/.npy, color
    .png, depth .pfm/.npy, ply .ply; depth and ply need ``calib`` or ``focal`` + ``baseline``).
    With no output named, the disparity goes to ``{name}.pfm``.

    Raises:
        ValueError: unsupported extension, a template without ``{name}``, depth without camera.

    Example:
        >>> spec = cstr_rs.OutputSpec(disparity="{name}.png", occlusion="{name}_occ.png")
        >>> spec.write("out", "000000_10", pred.disparity, pred.occlusion)
    """

    def __init__(
        self,
        disparity: Optional[_Path] = None,
        occlusion: Optional[_Path] = None,
        color: Optional[_Path] = None,
        depth: Optional[_Path] = None,
        ply: Optional[_Path] = None,
        *,
        occlusion_prob: bool = False,
        max_disparity: Optional[float] = None,
        calib: Optional[_Path] = None,
        focal: Optional[float] = None,
        baseline: Optional[float] = None,
        doffs: float = 0.0,
    ) -> None: ...
    def paths(self, directory: _Path, name: str) -> Dict[str, "os.PathLike[str]"]:
        """The output paths of pair ``name`` under ``directory``, by kind."""
    def all_exist(self, directory: _Path, name: str) -> bool:
        """Whether every output of pair ``name`` exists (a resumed run skips the pair)."""
    def write(
        self,
        directory: _Path,
        name: str,
        disparity: npt.NDArray[np.float32],
        occlusion: npt.NDArray[np.float32],
        left: Optional[_Path] = None,
    ) -> Dict[str, "os.PathLike[str]"]:
        """Writes every output atomically (``left``: the left image, for the point cloud's
        colours), making the folders they go in (``directory`` and any subfolder a template
        names), and returns the paths by kind."""
