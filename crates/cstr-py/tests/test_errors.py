"""Every failure surfaces as a Python exception of the right type, never a crash."""

import platform
import subprocess
import sys

import numpy as np
import pytest

import cstr_rs
from conftest import FIXTURE, WEIGHTS


def test_missing_weights_is_file_not_found(tmp_path):
    missing = tmp_path / "nope.safetensors"
    with pytest.raises(FileNotFoundError) as info:
        cstr_rs.Model(missing)
    assert info.value.filename == str(missing)


def test_weights_path_that_is_a_directory_is_an_os_error(tmp_path):
    with pytest.raises(OSError):
        cstr_rs.Model(tmp_path)


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("garbage.safetensors", b"definitely not safetensors", "not a safetensors file"),
        ("empty.safetensors", b"", "not a safetensors file"),
        ("io.safetensors", None, "tensor"),  # valid safetensors, but not CSTR weights
    ],
)
def test_bad_weights_are_cstr_errors(tmp_path, name, content, message):
    path = FIXTURE / name if content is None else tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(cstr_rs.CstrError, match=message):
        cstr_rs.Model(path)


def test_cstr_error_is_a_module_level_exception():
    assert issubclass(cstr_rs.CstrError, Exception)
    assert not issubclass(cstr_rs.CstrError, ValueError)
    assert cstr_rs.CstrError.__module__ == "cstr_rs"


def test_unknown_backend_is_value_error():
    with pytest.raises(ValueError, match="unknown backend `cuda`"):
        cstr_rs.Model(WEIGHTS, backend="cuda")


def test_wgpu_without_the_feature_or_bf16_on_burn_is_value_error():
    try:
        cstr_rs.Model(WEIGHTS, backend="wgpu")
    except ValueError as err:
        assert "wgpu" in str(err) and "feature" in str(err)
    with pytest.raises(ValueError, match="native engine only"):
        cstr_rs.Model(WEIGHTS, backend="flex", precision="bf16")


def test_unknown_precision_is_value_error():
    with pytest.raises(ValueError, match="unknown precision `fp16`"):
        cstr_rs.Model(WEIGHTS, precision="fp16")


def test_zero_threads_is_value_error():
    with pytest.raises(ValueError, match="at least 1"):
        cstr_rs.Model(WEIGHTS, threads=0)


def test_thread_pool_is_sized_once_per_process():
    # A fresh interpreter: the test process's pool is already running.
    script = (
        "import cstr_rs, sys\n"
        f"w = {str(WEIGHTS)!r}\n"
        "cstr_rs.Model(w, threads=1)\n"
        "cstr_rs.Model(w, threads=1)\n"
        "try:\n"
        "    cstr_rs.Model(w, threads=2)\n"
        "except ValueError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert "already runs 1 threads and cannot be resized to 2" in out.stdout


@pytest.mark.parametrize(
    "shape, message",
    [
        ((136, 212, 4), r"shape \(136, 212, 4\)"),
        ((136,), r"shape \(136,\)"),
        ((1, 136, 212, 3), r"shape \(1, 136, 212, 3\)"),
        ((0, 212, 3), r"shape \(0, 212, 3\).*at least 1"),
    ],
)
def test_bad_shapes_are_value_errors(model, pair, shape, message):
    with pytest.raises(ValueError, match="left image has " + message):
        model.predict(np.zeros(shape, np.uint8), pair[1])


@pytest.mark.parametrize("dtype", [np.float64, np.int64, np.uint16, np.bool_])
def test_bad_dtypes_are_value_errors(model, pair, dtype):
    with pytest.raises(ValueError, match=f"right image has dtype {np.dtype(dtype)}; expected uint8"):
        model.predict(pair[0], pair[1].astype(dtype))


def test_non_array_is_type_error(model, pair):
    with pytest.raises(TypeError, match="left must be a numpy.ndarray, got list"):
        model.predict(pair[0].tolist(), pair[1])


def test_size_mismatch_names_both_sizes(model, pair):
    with pytest.raises(ValueError, match="left image is 212x136 but right image is 200x130"):
        model.predict(pair[0], pair[1][:130, :200])


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.nan, r"holds a non-finite value \(NaN\)"),
        (np.inf, r"holds a non-finite value \(inf\)"),
        (255.0, r"holds 255, outside \[0, 1\]; float images must be scaled"),
        (-0.5, r"holds -0.5, outside \[0, 1\]"),
    ],
)
def test_bad_float_values_are_value_errors(model, pair, bad, message):
    left = pair[0].astype(np.float32) / 255
    left[7, 9, 1] = bad
    with pytest.raises(ValueError, match="left image " + message):
        model.predict(left, pair[1].astype(np.float32) / 255)


def test_batch_errors_name_the_pair(model, pair):
    left, right = pair
    with pytest.raises(ValueError, match="pair 1: left image is 212x136 but right image is 100x136"):
        model.predict_batch([pair, (left, right[:, :100])])
    with pytest.raises(ValueError, match="pair 0: right image has dtype float64"):
        model.predict_batch([(left, right.astype(np.float64))])


def test_read_pfm_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        cstr_rs.read_pfm(tmp_path / "missing.pfm")
    corrupt = tmp_path / "corrupt.pfm"
    corrupt.write_bytes(b"Pf\n4 4\n-1.0\n" + b"\0" * 10)
    with pytest.raises(cstr_rs.CstrError, match="needs 64 data bytes, file has 10"):
        cstr_rs.read_pfm(corrupt)
    (tmp_path / "magic.pfm").write_bytes(b"P6\n1 1\n255\n\0\0\0")
    with pytest.raises(cstr_rs.CstrError, match="magic"):
        cstr_rs.read_pfm(tmp_path / "magic.pfm")


def test_write_pfm_errors(tmp_path):
    with pytest.raises(ValueError, match=r"array must be a 2-D \(H, W\) array, got shape \(2, 3, 3\)"):
        cstr_rs.write_pfm(tmp_path / "a.pfm", np.zeros((2, 3, 3), np.float32))
    with pytest.raises(ValueError, match="array has dtype float64; expected float32"):
        cstr_rs.write_pfm(tmp_path / "a.pfm", np.zeros((2, 3)))
    with pytest.raises(FileNotFoundError):
        cstr_rs.write_pfm(tmp_path / "no" / "such" / "dir.pfm", np.zeros((2, 3), np.float32))


def test_inputs_over_max_memory_are_value_errors_with_the_estimate():
    model = cstr_rs.Model(WEIGHTS, max_memory=50 << 20)
    img = np.zeros((200, 300, 3), np.uint8)
    with pytest.raises(ValueError, match=r"300x200 pair needs about \d+ MB, over the memory limit of 50 MB"):
        model.predict(img, img)


def test_unknown_isa_is_value_error_listing_the_levels():
    with pytest.raises(ValueError, match=r"valid: portable, avx2, avx512, amx"):
        cstr_rs.Model(WEIGHTS, isa="avx3")


def test_isa_the_cpu_lacks_is_value_error_naming_what_is_missing():
    lacking = [level for level in ("portable", "avx2", "avx512", "amx") if level not in cstr_rs.isa_levels()]
    if not lacking:
        pytest.skip("this CPU has every level up to amx, so none can be refused")
    with pytest.raises(ValueError, match=rf"instruction-set level {lacking[0]} needs .*which this machine lacks"):
        cstr_rs.Model(WEIGHTS, isa=lacking[0])


def _foreign_level():
    """A level of the other architecture's ladder, and what the error says it needs."""
    if platform.machine().lower() in ("aarch64", "arm64"):
        return "avx2", "an x86-64 CPU"
    return "neon", "an aarch64 CPU with NEON"


def test_a_level_of_another_architecture_is_value_error_naming_it():
    level, needs = _foreign_level()
    with pytest.raises(ValueError, match=rf"instruction-set level {level} needs {needs}, which this machine lacks"):
        cstr_rs.Model(WEIGHTS, isa=level)
    assert level not in cstr_rs.isa_levels()


def test_cstr_isa_of_another_architecture_is_value_error_naming_it(monkeypatch):
    level, needs = _foreign_level()
    monkeypatch.setenv("CSTR_ISA", level)
    with pytest.raises(ValueError, match=rf"instruction-set level {level} needs {needs}"):
        cstr_rs.Model(WEIGHTS)


def test_isa_on_flex_caps_the_burn_engines_host_kernels():
    # On a CPU device the burn engine's custom operations run the host kernels at that level.
    assert cstr_rs.Model(WEIGHTS, backend="flex", isa="portable").isa == "portable"
    assert cstr_rs.Model(WEIGHTS, backend="flex").isa == cstr_rs.isa_levels()[-1]
