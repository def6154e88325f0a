"""Throughput of cstr_rs.ray against the CLI: pairs per minute at 188x621.

Makes N copies of the KITTI pairs downscaled to 188x621 (under /tmp), then runs them with
`cstr_rs.ray.predict_dataset` on a local Ray cluster (1 actor x 2 threads, 2 actors x 1
thread) and with `cstr-cli predict --threads 2`, alternating, and prints pairs per minute.
Each Ray time runs from the `predict_dataset` call to its return on an already started
cluster, so it includes starting the actors and loading the weights; the CLI time is the whole
process.

Usage (in a venv with the wheel installed with its extra: pip install "cstr_rs-*.whl[ray]"):
    python scripts/ray-throughput.py WEIGHTS KITTI_TRAINING_DIR CSTR_CLI [--pairs 24] [--rounds 2]
"""

import argparse
import os
import shutil
import struct
import subprocess
import tempfile
import time
import zlib
from pathlib import Path

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import numpy as np  # noqa: E402
import ray  # noqa: E402

import cstr_rs  # noqa: E402
import cstr_rs.ray as cray  # noqa: E402

HEIGHT, WIDTH = 188, 621


def write_png(path: Path, rgb: np.ndarray) -> None:
    """An 8-bit RGB PNG, unfiltered (enough for a test input)."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    body = chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + body)


def downscale(rgb: np.ndarray) -> np.ndarray:
    """Bilinear resize to HEIGHT x WIDTH (pixel centres aligned)."""
    h, w, _ = rgb.shape
    ys = (np.arange(HEIGHT) + 0.5) * h / HEIGHT - 0.5
    xs = (np.arange(WIDTH) + 0.5) * w / WIDTH - 0.5
    y0 = np.clip(np.floor(ys).astype(int), 0, h - 1)
    x0 = np.clip(np.floor(xs).astype(int), 0, w - 1)
    y1, x1 = np.clip(y0 + 1, 0, h - 1), np.clip(x0 + 1, 0, w - 1)
    fy = np.clip(ys - y0, 0, 1)[:, None, None]
    fx = np.clip(xs - x0, 0, 1)[None, :, None]
    img = rgb.astype(np.float64)
    top = img[y0][:, x0] * (1 - fx) + img[y0][:, x1] * fx
    bottom = img[y1][:, x0] * (1 - fx) + img[y1][:, x1] * fx
    return np.round(top * (1 - fy) + bottom * fy).astype(np.uint8)


def make_dataset(kitti: Path, count: int, root: Path) -> Path:
    sources = cray.pair_rows(kitti)
    for side in ("image_2", "image_3"):
        (root / side).mkdir(parents=True)
    for i in range(count):
        src = sources[i % len(sources)]
        for side, key in (("image_2", "left"), ("image_3", "right")):
            write_png(root / side / f"{i:06d}_10.png", downscale(cstr_rs.read_image(src[key])))
    return root


def per_minute(count: int, seconds: float) -> float:
    return count * 60.0 / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("weights")
    parser.add_argument("kitti")
    parser.add_argument("cli")
    parser.add_argument("--pairs", type=int, default=24)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="cstr-ray-throughput-"))
    data = make_dataset(Path(args.kitti), args.pairs, work / "pairs")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray.data.DataContext.get_current().enable_progress_bars = False
    configs = {
        "ray 1 actor x 2 threads": dict(concurrency=1, threads_per_actor=2),
        "ray 2 actors x 1 thread": dict(concurrency=2, threads_per_actor=1),
        "cli --threads 2": None,
    }
    results = {name: [] for name in configs}
    for round_ in range(args.rounds):
        for name, config in configs.items():
            out = work / "out"
            shutil.rmtree(out, ignore_errors=True)
            started = time.monotonic()
            if config is None:
                cmd = [args.cli, "predict", "--weights", args.weights, "--threads", "2", str(data)]
                subprocess.run([*cmd, "--output-dir", str(out)], check=True, capture_output=True)
            else:
                summary = cray.predict_dataset(data, args.weights, out, **config)
                assert summary.ok and len(summary.done) == args.pairs, summary
            elapsed = time.monotonic() - started
            results[name].append(elapsed)
            rate = per_minute(args.pairs, elapsed)
            print(f"round {round_ + 1}: {name}: {args.pairs} pairs in {elapsed:.1f} s = {rate:.1f} pairs/min", flush=True)
    ray.shutdown()
    print(f"\n{args.pairs} pairs of {HEIGHT}x{WIDTH}, best of {args.rounds} rounds (load: {os.getloadavg()[0]:.2f}):")
    for name, times in results.items():
        print(f"| {name} | {per_minute(args.pairs, min(times)):.1f} pairs/min | {min(times):.1f} s |")
    shutil.rmtree(work)


if __name__ == "__main__":
    main()
