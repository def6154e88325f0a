"""`cstr_rs.Model()` without a path looks where the CLI does: $CSTR_WEIGHTS, then the user's
data folder. Each case runs in a child interpreter with a home folder of its own, so the real
home folder and environment never matter."""

import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from conftest import WEIGHTS

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="the data folder checked here is the Linux one")

SCRIPT = textwrap.dedent(
    """
    import cstr_rs
    try:
        print("loaded", cstr_rs.Model().num_layers)
    except FileNotFoundError as e:
        print("FileNotFoundError", e)
    """
)


def run_model_without_path(tmp_path, **env):
    child_env = {k: v for k, v in os.environ.items() if k not in ("CSTR_WEIGHTS", "XDG_DATA_HOME")}
    child_env.update(HOME=str(tmp_path / "home"), **env)
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=child_env, cwd=tmp_path, timeout=60
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_no_weights_anywhere_names_the_places_tried(tmp_path):
    # The repository's development layout (../shared/weights) is not looked at.
    (tmp_path / "work").mkdir()
    shared = tmp_path / "shared" / "weights"
    shared.mkdir(parents=True)
    shutil.copy(WEIGHTS, shared / "cstr.safetensors")
    out = run_model_without_path(tmp_path)
    assert out.startswith("FileNotFoundError no weights found"), out
    assert "CSTR_WEIGHTS (not set)" in out, out
    assert str(tmp_path / "home" / ".local" / "share" / "cstr-rs") in out, out


def test_cstr_weights_is_used(tmp_path):
    assert run_model_without_path(tmp_path, CSTR_WEIGHTS=str(WEIGHTS)) == "loaded 2"


def test_xdg_data_home_then_home_local_share(tmp_path):
    xdg = tmp_path / "xdg"
    (xdg / "cstr-rs").mkdir(parents=True)
    shutil.copy(WEIGHTS, xdg / "cstr-rs" / "cstr.safetensors")
    assert run_model_without_path(tmp_path, XDG_DATA_HOME=str(xdg)) == "loaded 2"
    # Without XDG_DATA_HOME, ~/.local/share/cstr-rs; with it set elsewhere, that folder only.
    local = tmp_path / "home" / ".local" / "share" / "cstr-rs"
    local.mkdir(parents=True)
    shutil.copy(WEIGHTS, local / "cstr.safetensors")
    assert run_model_without_path(tmp_path) == "loaded 2"
    out = run_model_without_path(tmp_path, XDG_DATA_HOME=str(tmp_path / "empty"))
    assert out.startswith("FileNotFoundError"), out
