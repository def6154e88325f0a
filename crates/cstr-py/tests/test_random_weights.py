"""Weights whose file marks them random (the committed fixture's) warn on loading, through
``warnings`` with ``cstr_rs.RandomWeightsWarning``; other weights load silently."""

import json
import struct
import warnings
from pathlib import Path

import pytest

import cstr_rs
from conftest import WEIGHTS

MARKER = "cstr_rs.random_weights"


def without_metadata(src: Path, dst: Path) -> Path:
    """A copy of a safetensors file with its ``__metadata__`` taken out (tensors untouched)."""
    data = src.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    assert MARKER in header.pop("__metadata__"), "the fixture must carry the marker"
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    dst.write_bytes(struct.pack("<Q", len(text)) + text + data[8 + n :])
    return dst


def test_the_fixture_warns_once_with_a_user_warning_naming_the_file():
    assert issubclass(cstr_rs.RandomWeightsWarning, UserWarning)
    with pytest.warns(cstr_rs.RandomWeightsWarning) as caught:
        cstr_rs.Model(WEIGHTS)
    assert len(caught) == 1
    message = str(caught[0].message)
    assert str(WEIGHTS) in message and "these weights are random" in message
    assert "golden set syn-136x212-L2" in message, "the marker's text is quoted"
    assert caught[0].filename == __file__, "the warning points at the caller's line"


def test_weights_without_the_marker_load_silently(tmp_path):
    plain = without_metadata(WEIGHTS, tmp_path / "plain.safetensors")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = cstr_rs.Model(plain)
    assert model is not None


def test_warnings_as_errors_refuse_the_fixture():
    with warnings.catch_warnings():
        warnings.simplefilter("error", cstr_rs.RandomWeightsWarning)
        with pytest.raises(cstr_rs.RandomWeightsWarning):
            cstr_rs.Model(WEIGHTS)
