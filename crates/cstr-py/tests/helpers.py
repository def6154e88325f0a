"""Test helpers that need nothing beyond numpy and the standard library.

`read_png` decodes the non-interlaced 8-bit PNGs of the fixtures; `read_safetensors` reads
the reference outputs of `io.safetensors`.
"""

import json
import struct
import zlib
from pathlib import Path

import numpy as np

_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # PNG colour type -> samples per pixel
_DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "I64": np.int64, "U8": np.uint8}


def read_png(path: Path) -> np.ndarray:
    """Decodes an 8-bit, non-interlaced, non-palette PNG to (H, W) or (H, W, C) uint8."""
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path}: not a PNG"
    pos, idat, header = 8, [], None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    width, height, depth, colour, _, _, interlace = header
    assert depth == 8 and interlace == 0 and colour in _CHANNELS, f"{path}: unsupported PNG {header}"
    channels = _CHANNELS[colour]
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(height, 1 + width * channels)
    pixels = _unfilter(raw[:, 0], raw[:, 1:].astype(np.int32), channels)
    out = pixels.reshape(height, width, channels)
    return out[:, :, 0] if channels == 1 else out


def _unfilter(filters: np.ndarray, rows: np.ndarray, bpp: int) -> np.ndarray:
    """Undoes the per-row PNG filters (None, Sub, Up, Average, Paeth)."""
    out = np.zeros_like(rows)
    prev = np.zeros(rows.shape[1], np.int32)
    for y, kind in enumerate(filters):
        row, cur = rows[y], np.zeros(rows.shape[1], np.int32)
        for x in range(rows.shape[1]):
            left = cur[x - bpp] if x >= bpp else 0
            up_left = prev[x - bpp] if x >= bpp else 0
            predictor = (0, left, prev[x], (left + prev[x]) // 2, _paeth(left, prev[x], up_left))[kind]
            cur[x] = (row[x] + predictor) & 0xFF
        out[y], prev = cur, cur
    return out.astype(np.uint8)


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else (b if pb <= pc else c)


def read_safetensors(path: Path) -> dict:
    """All tensors of a .safetensors file as numpy arrays."""
    data = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    header.pop("__metadata__", None)
    body = data[8 + n :]
    return {
        name: np.frombuffer(body[t["data_offsets"][0] : t["data_offsets"][1]], _DTYPES[t["dtype"]]).reshape(t["shape"])
        for name, t in header.items()
    }
