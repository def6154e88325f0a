"""File formats and package metadata."""

import ast
import importlib.metadata
import importlib.resources
import inspect
import struct

import numpy as np
import pytest

import cstr_rs

import pathlib

CORE_FIXTURES = pathlib.Path(__file__).resolve().parents[2] / "cstr-core" / "tests" / "fixtures"
CHECKPOINTS = CORE_FIXTURES / "checkpoints"
GOLDEN_CHECKPOINT = pathlib.Path(__file__).resolve().parents[4] / "shared" / "golden" / "syn-130x250-L1" / "checkpoint.pth.tar"


def test_pfm_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    disp = rng.normal(50, 20, (7, 5)).astype(np.float32)
    disp[0, 0], disp[6, 4] = np.inf, np.nan  # PFM stores invalid pixels as inf/NaN
    path = tmp_path / "disp.pfm"
    cstr_rs.write_pfm(path, disp)
    back = cstr_rs.read_pfm(str(path))
    assert back.dtype == np.float32 and back.shape == (7, 5)
    np.testing.assert_array_equal(back, disp)


def test_pfm_layout_is_little_endian_bottom_up(tmp_path):
    disp = np.arange(6, dtype=np.float32).reshape(2, 3)
    cstr_rs.write_pfm(tmp_path / "d.pfm", disp[:, ::-1])  # a non-contiguous view
    data = (tmp_path / "d.pfm").read_bytes()
    assert data.startswith(b"Pf\n3 2\n-1.0\n")
    body = np.frombuffer(data[len(b"Pf\n3 2\n-1.0\n"):], "<f4")
    np.testing.assert_array_equal(body, [5, 4, 3, 2, 1, 0])


def test_pfm_writes_fortran_ordered_arrays_in_c_order(tmp_path):
    disp = np.asfortranarray(np.arange(6, dtype=np.float32).reshape(2, 3))
    cstr_rs.write_pfm(tmp_path / "f.pfm", disp)
    np.testing.assert_array_equal(cstr_rs.read_pfm(tmp_path / "f.pfm"), [[0, 1, 2], [3, 4, 5]])


def test_reads_big_endian_pfm(tmp_path):
    path = tmp_path / "be.pfm"
    path.write_bytes(b"Pf\n2 2\n1.0\n" + struct.pack(">4f", 3.0, 4.0, 1.0, 2.0))
    np.testing.assert_array_equal(cstr_rs.read_pfm(path), [[1.0, 2.0], [3.0, 4.0]])


def test_version_matches_the_installed_wheel():
    assert cstr_rs.__version__ == importlib.metadata.version("cstr_rs")


def test_package_is_typed_and_stubs_cover_the_api():
    package = importlib.resources.files("cstr_rs")
    assert (package / "py.typed").is_file()
    stub = ast.parse((package / "__init__.pyi").read_text())
    declared = {n.name for n in stub.body if isinstance(n, (ast.ClassDef, ast.FunctionDef))}
    declared |= {n.target.id for n in stub.body if isinstance(n, ast.AnnAssign)}
    assert set(cstr_rs.__all__) <= declared


def _values_listed(error: ValueError, before: str) -> set:
    """The values an error message lists after ``before``: "(expected a, b or c)"."""
    listed = str(error).split(before, 1)[1].split(")", 1)[0]
    return set(listed.replace(" or ", ", ").split(", "))


def test_stub_literals_are_the_values_the_model_accepts():
    """The stub's ``Literal`` choices of ``Model(backend=, precision=, isa=)`` (what an IDE and
    a type checker offer) are the values the extension's own errors list as valid."""
    stub = ast.parse((importlib.resources.files("cstr_rs") / "__init__.pyi").read_text())
    model = next(n for n in stub.body if isinstance(n, ast.ClassDef) and n.name == "Model")
    init = next(n for n in model.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    def strings(annotation):
        return {c.value for c in ast.walk(annotation) if isinstance(c, ast.Constant) and isinstance(c.value, str)}

    annotated = [a for a in init.args.args if a.annotation is not None]
    literals = {a.arg: strings(a.annotation) for a in annotated if "Literal" in ast.unparse(a.annotation)}
    accepted = {}
    misspelt = [("backend", "cuda", "expected "), ("precision", "fp16", "expected "), ("isa", "avx3", "valid: ")]
    for keyword, bad, before in misspelt:
        with pytest.raises(ValueError) as raised:
            cstr_rs.Model(CORE_FIXTURES / "syn-136x212-L2" / "weights.safetensors", **{keyword: bad})
        accepted[keyword] = _values_listed(raised.value, before)
    assert literals == accepted


_NO_DEFAULT = "<no default>"


def _stub_parameters(function: ast.FunctionDef) -> list:
    """(name, keyword-only, default) of a stub function's parameters, ``self`` left out."""
    args = function.args
    positional = args.posonlyargs + args.args
    defaults = [None] * (len(positional) - len(args.defaults)) + list(args.defaults)
    keyword_only = list(zip(args.kwonlyargs, args.kw_defaults))
    pairs = [(a, d, False) for a, d in zip(positional, defaults)] + [(a, d, True) for a, d in keyword_only]
    return [(a.arg, kw, _NO_DEFAULT if d is None else ast.literal_eval(d)) for a, d, kw in pairs if a.arg != "self"]


def _runtime_parameters(obj) -> list:
    parameters = inspect.signature(obj).parameters.values()
    return [
        (p.name, p.kind == p.KEYWORD_ONLY, _NO_DEFAULT if p.default is p.empty else p.default)
        for p in parameters
        if p.name != "self"
    ]


def test_stub_signatures_are_the_extensions():
    """Every function and method the stub declares takes the parameters (names, keyword-only,
    defaults) the compiled extension takes: the stub is written by hand, this keeps it true."""
    stub = ast.parse((importlib.resources.files("cstr_rs") / "__init__.pyi").read_text())
    checked = 0
    for node in stub.body:
        if isinstance(node, ast.FunctionDef):
            assert _stub_parameters(node) == _runtime_parameters(getattr(cstr_rs, node.name)), node.name
            checked += 1
        elif isinstance(node, ast.ClassDef) and not any(ast.unparse(b) == "TypedDict" for b in node.bases):
            cls = getattr(cstr_rs, node.name)
            for method in (n for n in node.body if isinstance(n, ast.FunctionDef)):
                if method.name == "__init__":
                    runtime = _runtime_parameters(cls)
                elif method.name.startswith("__") or any(ast.unparse(d) == "property" for d in method.decorator_list):
                    continue
                else:
                    runtime = _runtime_parameters(getattr(cls, method.name))
                assert _stub_parameters(method) == runtime, f"{node.name}.{method.name}"
                checked += 1
    assert checked >= 15, f"only {checked} signatures found in the stub"


def test_docstrings_have_examples():
    for obj in (cstr_rs.Model, cstr_rs.Model.predict, cstr_rs.Model.predict_batch, cstr_rs.read_pfm, cstr_rs.write_pfm):
        assert ">>>" in obj.__doc__, obj


def test_kitti_disparity_round_trip(tmp_path):
    disp = np.array([[0.0, 1.5], [100.25, 255.0]], np.float32)
    cstr_rs.write_kitti_disparity(tmp_path / "d.png", disp)
    back = cstr_rs.read_kitti_disparity(tmp_path / "d.png")
    assert back.dtype == np.float32 and back.shape == (2, 2)
    np.testing.assert_allclose(back, disp, atol=1 / 256)


def test_metrics_epe_and_valid_mask():
    gt = np.full((4, 4), 10.0, np.float32)
    pred = gt.copy()
    pred[0] += 4.0  # 4 of 16 pixels off by 4 px
    all_pixels = cstr_rs.metrics(pred, gt)
    assert all_pixels["n_valid"] == 16
    assert all_pixels["epe"] == pytest.approx(1.0)
    valid = np.ones((4, 4), bool)
    valid[0] = False
    masked = cstr_rs.metrics(pred, gt, valid=valid)
    assert masked["n_valid"] == 12 and masked["epe"] == pytest.approx(0.0)


def test_metrics_size_mismatch_is_value_error():
    with pytest.raises(ValueError, match=r"pred is \(4, 4\) but gt is \(4, 5\)"):
        cstr_rs.metrics(np.zeros((4, 4), np.float32), np.zeros((4, 5), np.float32))


def test_convert_checkpoint_missing_source(tmp_path):
    with pytest.raises(FileNotFoundError):
        cstr_rs.convert_checkpoint(tmp_path / "missing.pth", tmp_path / "out.safetensors")


def test_read_calib_reads_middlebury_and_kitti_files(tmp_path):
    middlebury = tmp_path / "calib.txt"
    middlebury.write_text(
        "cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]\ncam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]\n"
        "doffs=32.778\nbaseline=193.001\nwidth=741\nheight=497\nndisp=70\n"
    )
    assert cstr_rs.read_calib(middlebury) == {
        "focal": 999.421, "cx": 294.182, "cy": 252.932, "baseline": 193.001, "doffs": 32.778
    }
    cam = cstr_rs.read_calib(CORE_FIXTURES / "kitti_calib_cam_to_cam.txt")
    assert (cam["focal"], cam["cx"], cam["cy"], cam["doffs"]) == (721.5377, 609.5593, 172.854, 0.0)
    assert cam["baseline"] == pytest.approx((44.85728 + 339.5242) / 721.5377, rel=1e-12)
    other = tmp_path / "velo_to_cam.txt"
    other.write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    with pytest.raises(cstr_rs.CstrError, match="neither a Middlebury calib.txt"):
        cstr_rs.read_calib(other)
    with pytest.raises(FileNotFoundError):
        cstr_rs.read_calib(tmp_path / "missing.txt")


def test_convert_checkpoint_checks_the_output_folder_before_reading(tmp_path):
    out = tmp_path / "no" / "such" / "out.safetensors"
    with pytest.raises(FileNotFoundError) as raised:
        cstr_rs.convert_checkpoint(tmp_path / "missing.pth", out)  # the source is missing too
    assert raised.value.filename == str(out)


def test_output_spec_makes_the_folders_its_templates_name(tmp_path):
    spec = cstr_rs.OutputSpec(disparity="disp/{name}.pfm", occlusion="{name}/occ.npy")
    disparity = np.arange(12, dtype=np.float32).reshape(3, 4)
    occlusion = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    written = spec.write(tmp_path / "out", "a", disparity, occlusion)
    assert {kind: pathlib.Path(p) for kind, p in written.items()} == {
        "disparity": tmp_path / "out" / "disp" / "a.pfm",
        "occlusion": tmp_path / "out" / "a" / "occ.npy",
    }
    np.testing.assert_array_equal(cstr_rs.read_pfm(written["disparity"]), disparity)
    np.testing.assert_array_equal(np.load(written["occlusion"]), occlusion)
    assert spec.all_exist(tmp_path / "out", "a") and not spec.all_exist(tmp_path / "out", "b")


def test_convert_checkpoint_refuses_a_non_cstr_checkpoint_and_writes_nothing(tmp_path):
    src = CHECKPOINTS / "not_cstr.pth"
    out = tmp_path / "out.safetensors"
    with pytest.raises(cstr_rs.CstrError, match="missing"):
        cstr_rs.convert_checkpoint(src, out)
    assert not out.exists()


def test_convert_checkpoint_reads_a_malicious_pickle_as_data(tmp_path):
    # The pickle's __reduce__ would run a shell command that creates this file.
    marker = pathlib.Path("/tmp/cstr-pickle-was-executed")
    marker.unlink(missing_ok=True)
    with pytest.raises(cstr_rs.CstrError):
        cstr_rs.convert_checkpoint(CHECKPOINTS / "malicious.pth.tar", tmp_path / "out.safetensors")
    assert not marker.exists()


@pytest.mark.skipif(not GOLDEN_CHECKPOINT.exists(), reason="../shared/golden not present")
def test_convert_checkpoint_reports_the_official_checkpoint(tmp_path):
    out = tmp_path / "cstr.safetensors"
    report = cstr_rs.convert_checkpoint(GOLDEN_CHECKPOINT, out)
    assert report["layers"] == 1 and report["parameters"] > 1_000_000
    assert any("optimizer" in d for d in report["dropped"])
    assert cstr_rs.Model(out).num_layers == 1


def test_read_image_decodes_the_fixture_as_rgb8():
    img = cstr_rs.read_image(CORE_FIXTURES / "syn-136x212-L2" / "left.png")
    assert img.shape == (136, 212, 3) and img.dtype == np.uint8
    with pytest.raises(FileNotFoundError):
        cstr_rs.read_image(CORE_FIXTURES / "missing.png")


def test_readme_example_runs_on_the_fixture():
    fixture = CORE_FIXTURES / "syn-136x212-L2"
    model = cstr_rs.Model(fixture / "weights.safetensors")
    left, right = cstr_rs.read_image(fixture / "left.png"), cstr_rs.read_image(fixture / "right.png")
    pred = model.predict(left, right)
    assert pred.disparity.shape == (136, 212) and pred["occlusion"].shape == (136, 212)


def test_the_readme_python_example_runs(tmp_path, monkeypatch):
    repo = pathlib.Path(__file__).resolve().parents[3]
    text = (repo / "README.md").read_text()
    block = text.split("```python\n", 1)[1].split("```", 1)[0]
    block = block.replace('"crates/', f'"{repo}/crates/')
    monkeypatch.chdir(tmp_path)  # the example writes disp.pfm
    scope: dict = {}
    exec(compile(block, "README.md", "exec"), scope)
    assert scope["pred"].disparity.shape == (136, 212)
    assert np.array_equal(scope["gt"], scope["pred"].disparity), "the PFM it writes reads back"
