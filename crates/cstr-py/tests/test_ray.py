"""`cstr_rs.ray` on a real local Ray cluster (2 CPUs, no dashboard, no usage stats): the same
disparities as `cstr_rs.Model.predict`, the same files as `cstr-cli predict`, a corrupt pair
reported without stopping the others, a worker killed mid-run retried by Ray, and a resumed run
that does no work."""

import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # before ray is imported: no phoning home
ray = pytest.importorskip("ray", reason="ray is not installed: pip install 'cstr_rs[ray]'")

import cstr_rs  # noqa: E402
import cstr_rs.ray as cray  # noqa: E402
from conftest import FIXTURE, WEIGHTS  # noqa: E402
from ray_predictors import EXIT_MARKER_ENV, ExitOnce  # noqa: E402

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parents[2]
SHARED = REPO.parent / "shared"
# A hang guard, not a speed check: speed is measured by scripts/ray-throughput.py. On a 2-core
# machine busy with other builds one predict_dataset call took up to 186 s; a hang takes forever.
RUN_TIMEOUT_S = 900


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    marker = tmp_path_factory.mktemp("exit") / "exited"
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        configure_logging=False,
        runtime_env={
            "env_vars": {"PYTHONPATH": str(TESTS), EXIT_MARKER_ENV: str(marker), "RAY_USAGE_STATS_ENABLED": "0"}
        },
    )
    context = ray.data.DataContext.get_current()
    context.enable_progress_bars = False
    yield marker
    ray.shutdown()


def timed(fn, *args, **kwargs):
    """Runs `fn` and fails the test if it took longer than the bound (Ray's own waits are
    bounded by its retries; this catches a hang that would otherwise block CI)."""
    started = time.monotonic()
    result = fn(*args, **kwargs)
    elapsed = time.monotonic() - started
    assert elapsed < RUN_TIMEOUT_S, f"{fn.__name__} took {elapsed:.0f} s"
    return result


def kitti_folder(root: Path, names, corrupt=(), mismatched=()) -> Path:
    """A KITTI-style folder of fixture pairs; odd pairs swap left and right, so that the pairs'
    outputs differ."""
    for side in ("image_2", "image_3"):
        (root / side).mkdir(parents=True)
    for i, name in enumerate(names):
        left, right = ("left.png", "right.png") if i % 2 == 0 else ("right.png", "left.png")
        shutil.copy(FIXTURE / left, root / "image_2" / f"{name}.png")
        shutil.copy(FIXTURE / right, root / "image_3" / f"{name}.png")
        if name in corrupt:
            (root / "image_3" / f"{name}.png").write_bytes(b"not a png")
        if name in mismatched:  # a valid (16-bit gray) PNG of another size
            cstr_rs.write_kitti_disparity(root / "image_3" / f"{name}.png", np.ones((100, 150), np.float32))
    return root


def expected(model, rows):
    read = cstr_rs.read_image
    return {row["name"]: model.predict(read(row["left"]), read(row["right"])) for row in rows}


def test_import_error_names_the_extra():
    # The message a user without ray sees (the module is importable here, so read its source).
    source = Path(cray.__file__).read_text()
    assert 'pip install "cstr_rs[ray]"' in source


def test_dataset_disparities_are_bit_identical_to_model_predict(cluster, model, tmp_path):
    folder = kitti_folder(tmp_path / "kitti", ["000000_10", "000001_10", "000002_10"])
    ds = cray.pairs_dataset(folder)
    assert ds.columns() == ["name", "left", "right"]
    rows = ds.take_all()
    assert [r["name"] for r in rows] == ["000000_10", "000001_10", "000002_10"]
    out = timed(
        lambda: ds.map_batches(
            cray.Predictor,
            fn_constructor_kwargs={"weights": str(WEIGHTS), "threads": 1},
            compute=ray.data.ActorPoolStrategy(size=2),
            num_cpus=1,
            batch_size=1,
        ).take_all()
    )
    want = expected(model, rows)
    assert sorted(r["name"] for r in out) == sorted(want)
    for row in out:
        assert row["status"] == "done" and row["error"] == ""
        np.testing.assert_array_equal(row["disparity"], want[row["name"]].disparity)
        np.testing.assert_array_equal(row["occlusion"], want[row["name"]].occlusion)
    # Arrays in instead of paths: the same numbers.
    batch = {"left": [cstr_rs.read_image(rows[1]["left"])], "right": [cstr_rs.read_image(rows[1]["right"])]}
    local = cray.Predictor(WEIGHTS, threads=None)(batch)  # this process's pool is already running
    np.testing.assert_array_equal(local["disparity"][0], want["000001_10"].disparity)


def test_pairs_dataset_takes_what_the_cli_takes(cluster, tmp_path):
    folder = kitti_folder(tmp_path / "kitti", ["a", "b"])
    by_folder = cray.pair_rows(folder)
    assert cray.pair_rows([folder / "image_2", folder / "image_3"]) == by_folder
    listing = tmp_path / "pairs.txt"
    listing.write_text("kitti/image_2/a.png kitti/image_3/a.png\nkitti/image_2/b.png kitti/image_3/b.png\n")
    assert cray.pair_rows(listing) == by_folder
    explicit = [(r["left"], r["right"]) for r in by_folder]
    assert cray.pair_rows(explicit) == by_folder
    with pytest.raises(ValueError, match="both give outputs named"):
        cray.pair_rows([explicit[0], explicit[0]])
    with pytest.raises(FileNotFoundError):
        cray.pair_rows(tmp_path / "missing")


def cli_binary():
    candidates = [os.environ.get("CSTR_CLI", ""), str(REPO / "target" / "release" / "cstr-cli")]
    found = next((c for c in candidates if c and Path(c).is_file()), None)
    if found is None:
        pytest.skip(f"cstr-cli not built (looked at {candidates}): cargo build --release -p cstr-cli")
    return found


OUTPUTS = {"disparity": "{name}.png", "occlusion": "{name}_occ.png", "color": "{name}_color.png"}


def test_predict_dataset_writes_the_files_of_the_cli_and_a_rerun_does_no_work(cluster, tmp_path):
    cli = cli_binary()
    folder = kitti_folder(tmp_path / "kitti", ["000000_10", "000001_10", "000002_10"])
    ray_dir, cli_dir = tmp_path / "ray", tmp_path / "cli"
    summary = timed(cray.predict_dataset, folder, WEIGHTS, ray_dir, outputs=OUTPUTS, concurrency=2)
    assert summary.ok and sorted(summary.done) == ["000000_10", "000001_10", "000002_10"], summary
    templates = [a for kind, t in OUTPUTS.items() for a in (f"--{kind}", t)]
    run = subprocess.run(
        [cli, "predict", "--weights", str(WEIGHTS), str(folder), "--output-dir", str(cli_dir), *templates],
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S,
    )
    assert run.returncode == 0, run.stderr
    names = sorted(p.name for p in cli_dir.iterdir())
    assert len(names) == 9 and sorted(p.name for p in ray_dir.iterdir()) == names
    for name in names:
        assert (ray_dir / name).read_bytes() == (cli_dir / name).read_bytes(), name

    # A rerun finds every output there and does no work: no file is written again.
    stamps = {p.name: p.stat().st_mtime_ns for p in ray_dir.iterdir()}
    again = timed(cray.predict_dataset, folder, WEIGHTS, ray_dir, outputs=OUTPUTS, concurrency=2)
    assert again.done == [] and again.failed == [] and sorted(again.skipped) == sorted(summary.done), again
    assert {p.name: p.stat().st_mtime_ns for p in ray_dir.iterdir()} == stamps


def test_a_corrupt_pair_is_reported_and_the_others_go_on(cluster, model, tmp_path):
    names = ["a", "b", "c", "d"]
    folder = kitti_folder(tmp_path / "kitti", names, corrupt=["b"], mismatched=["d"])
    out_dir = tmp_path / "out"
    summary = timed(cray.predict_dataset, folder, WEIGHTS, out_dir, concurrency=2)
    assert sorted(summary.done) == ["a", "c"], summary
    failed = dict(summary.failed)
    assert sorted(failed) == ["b", "d"], summary
    assert "b.png: cannot decode image" in failed["b"], failed["b"]
    assert "a stereo pair must have one size" in failed["d"], failed["d"]
    assert not summary.ok and "2 done, 0 skipped, 2 failed" in str(summary)
    assert sorted(p.name for p in out_dir.iterdir()) == ["a.pfm", "c.pfm"], "nothing of b or d, no temporary file"
    want = expected(model, [r for r in cray.pair_rows(folder) if r["name"] == "c"])["c"]
    np.testing.assert_array_equal(cstr_rs.read_pfm(out_dir / "c.pfm"), want.disparity)

    # Resume after repairing b: only b and d run (d fails again), a and c are skipped.
    shutil.copy(FIXTURE / "left.png", folder / "image_3" / "b.png")
    resumed = timed(cray.predict_dataset, folder, WEIGHTS, out_dir, concurrency=2)
    assert resumed.done == ["b"] and sorted(resumed.skipped) == ["a", "c"], resumed
    assert [name for name, _ in resumed.failed] == ["d"]


def test_a_worker_killed_mid_run_is_retried_and_every_output_exists_once(cluster, model, tmp_path):
    marker = cluster
    names = [f"{i:06d}_10" for i in range(4)]
    folder = kitti_folder(tmp_path / "kitti", names)
    out_dir = tmp_path / "out"
    summary = timed(cray.predict_dataset, folder, WEIGHTS, out_dir, concurrency=2, predictor=ExitOnce)
    assert marker.exists(), "one worker exited mid-task"
    killed = marker.read_text()
    assert any(name in killed for name in names), killed
    assert summary.ok and sorted(summary.done) == names, f"each pair done exactly once: {summary}"
    assert sorted(p.name for p in out_dir.iterdir()) == [f"{n}.pfm" for n in names], "no duplicate, no temporary file"
    want = expected(model, cray.pair_rows(folder))
    for name in names:
        np.testing.assert_array_equal(cstr_rs.read_pfm(out_dir / f"{name}.pfm"), want[name].disparity, err_msg=name)


def test_real_samples_from_shared_data(cluster, model, tmp_path):
    kitti = SHARED / "data" / "KITTI_2015" / "training"
    if not kitti.is_dir():
        print(f"skipping: {kitti} not found (the real samples live outside the repository)")
        pytest.skip(f"{kitti} not found")
    rows = cray.pair_rows(kitti)
    out = timed(
        lambda: cray.pairs_dataset(kitti)
        .map_batches(
            cray.Predictor,
            fn_constructor_kwargs={"weights": str(WEIGHTS), "threads": 1},
            compute=ray.data.ActorPoolStrategy(size=2),
            num_cpus=1,
            batch_size=1,
        )
        .take_all()
    )
    want = expected(model, rows)
    assert sorted(r["name"] for r in out) == sorted(want)
    for row in out:
        np.testing.assert_array_equal(row["disparity"], want[row["name"]].disparity, err_msg=row["name"])
