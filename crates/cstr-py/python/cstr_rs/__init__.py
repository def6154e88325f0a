"""CSTR stereo depth in Rust: disparity and occlusion from a rectified stereo pair.

Example:
    >>> import numpy as np, cstr_rs
    >>> model = cstr_rs.Model("cstr.safetensors")            # backend="native", threads=None
    >>> pred = model.predict(left, right)                     # (H, W, 3) uint8 arrays
    >>> pred.disparity.shape, pred.occlusion.dtype
    ((375, 1242), dtype('float32'))
    >>> cstr_rs.write_pfm("disp.pfm", pred.disparity)

Whole datasets on a Ray cluster: ``cstr_rs.ray`` (``pip install "cstr_rs[ray]"``).
"""

from ._native import (
    CstrError,
    Model,
    OutputSpec,
    Prediction,
    RandomWeightsWarning,
    __version__,
    convert_checkpoint,
    default_plan,
    find_pairs,
    isa_levels,
    metrics,
    physical_cores,
    read_calib,
    read_image,
    read_kitti_disparity,
    read_pfm,
    write_kitti_disparity,
    write_pfm,
)

__all__ = [
    "CstrError",
    "Model",
    "OutputSpec",
    "Prediction",
    "RandomWeightsWarning",
    "__version__",
    "convert_checkpoint",
    "default_plan",
    "find_pairs",
    "isa_levels",
    "metrics",
    "physical_cores",
    "read_calib",
    "read_image",
    "read_kitti_disparity",
    "read_pfm",
    "write_kitti_disparity",
    "write_pfm",
]
