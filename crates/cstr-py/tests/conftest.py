"""Shared fixtures: the committed random-weight CSTR fixture and its reference outputs."""

from pathlib import Path

import numpy as np
import pytest

import cstr_rs
from helpers import read_png, read_safetensors

FIXTURE = Path(__file__).resolve().parents[2] / "cstr-core" / "tests" / "fixtures" / "syn-136x212-L2"
WEIGHTS = FIXTURE / "weights.safetensors"


@pytest.fixture(scope="session")
def model() -> cstr_rs.Model:
    return cstr_rs.Model(WEIGHTS)


@pytest.fixture(scope="session")
def pair() -> tuple:
    left, right = read_png(FIXTURE / "left.png"), read_png(FIXTURE / "right.png")
    for image in (left, right):
        image.flags.writeable = False  # shared between tests: nobody may change it
    return left, right


@pytest.fixture(scope="session")
def reference() -> dict:
    """The official outputs of the fixture weights, computed in float64."""
    return {k: v[0] for k, v in read_safetensors(FIXTURE / "io.safetensors").items() if k.endswith("_f64")}


@pytest.fixture(scope="session")
def baseline(model, pair) -> cstr_rs.Prediction:
    """One prediction of the fixture pair, for tests that compare other inputs against it."""
    return model.predict(*pair)


def assert_matches_reference(pred: cstr_rs.Prediction, reference: dict) -> None:
    """The project's bar: max|d| <= 1e-5 max|ref| for disparities, <= 1e-5 for occlusion."""
    for key, ref_key in (("disparity", "disp_pred_f64"), ("disparity_low_res", "disp_pred_low_res_f64")):
        ref = reference[ref_key]
        assert pred[key].shape == ref.shape
        assert np.abs(pred[key] - ref).max() <= 1e-5 * np.abs(ref).max(), key
    assert np.abs(pred.occlusion - reference["occ_pred_f64"]).max() <= 1e-5


def assert_same(a: cstr_rs.Prediction, b: cstr_rs.Prediction) -> None:
    for key in a.keys():
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
