"""CSTR stereo depth in Rust: disparity and occlusion from a rectified stereo pair.

Example:
    >>> import numpy as np, cstr_rs
    >>> model = cstr_rs.Model("cstr.safetensors")            # backend="flex", threads=None
    >>> pred = model.predict(left, right)                     # (H, W, 3) uint8 arrays
    >>> pred.disparity.shape, pred.occlusion.dtype
    ((375, 1242), dtype('float32'))
    >>> cstr_rs.write_pfm("disp.pfm", pred.disparity)
"""

from . import _native
from ._native import CstrError, Model, Prediction, __version__, read_pfm, write_pfm

__all__ = ["CstrError", "Model", "Prediction", "__version__", "read_pfm", "write_pfm"]

# Present only when the wheel is built with the `formats-ext` feature.
for _name in ("convert_checkpoint", "read_kitti_disparity", "write_kitti_disparity", "metrics"):
    if hasattr(_native, _name):
        globals()[_name] = getattr(_native, _name)
        __all__.append(_name)
del _name
