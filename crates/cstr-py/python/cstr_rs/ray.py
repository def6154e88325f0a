"""CSTR over a Ray cluster: whole datasets of stereo pairs with Ray Data.

Ray schedules the actors, streams the pairs to them and retries the tasks of an actor that
died; this module only says what one actor does with one pair. Needs ``pip install
"cstr_rs[ray]"``.

Example:
    >>> import ray, cstr_rs.ray
    >>> ray.init()                                   # or ray.init(address="auto") on a cluster
    >>> summary = cstr_rs.ray.predict_dataset(
    ...     "KITTI_2015/training", "cstr.safetensors", "out",
    ...     outputs={"disparity": "{name}.png"}, concurrency=4, threads_per_actor=2)
    >>> len(summary.done), len(summary.skipped), summary.failed
    (200, 0, [])

Or step by step, with any Ray Data pipeline around it:
    >>> ds = cstr_rs.ray.pairs_dataset("KITTI_2015/training")
    >>> ds = ds.map_batches(cstr_rs.ray.Predictor, fn_constructor_kwargs={"weights": "cstr.safetensors",
    ...     "threads": 2, "output_dir": "out"}, compute=ray.data.ActorPoolStrategy(size=4),
    ...     num_cpus=2, batch_size=1)
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

try:
    import ray
    import ray.data
except ImportError as error:  # pragma: no cover - exercised in a venv without ray
    raise ImportError('cstr_rs.ray needs Ray Data: pip install "cstr_rs[ray]"') from error

import numpy as np

from . import CstrError, Model, OutputSpec, find_pairs, read_image

PathLike = Union[str, "os.PathLike[str]"]
PairSource = Union[PathLike, Sequence[PathLike], Sequence[Tuple[PathLike, PathLike]]]

#: Exceptions that mean "this pair is bad" (unreadable, corrupt, mismatched sizes): the pair is
#: recorded as failed and the others go on. Anything else is a bug and fails the task.
BAD_PAIR_ERRORS = (OSError, ValueError, CstrError)

__all__ = ["BAD_PAIR_ERRORS", "Predictor", "Summary", "pairs_dataset", "predict_dataset", "pair_rows"]


def pair_rows(path_or_list: PairSource) -> List[Dict[str, str]]:
    """The pairs ``cstr-cli predict`` would run, as rows ``{"name", "left", "right"}``.

    ``path_or_list`` is a benchmark folder or a list file (one path), two folders matched by
    file name (two paths), or a list of ``(left, right)`` image paths.
    """
    if isinstance(path_or_list, (str, os.PathLike)):
        inputs: Any = [path_or_list]
    elif len(path_or_list) > 0 and not isinstance(path_or_list[0], (str, os.PathLike)):
        inputs = [(os.fspath(left), os.fspath(right)) for left, right in path_or_list]
    else:
        inputs = [os.fspath(p) for p in path_or_list]
    return [{"name": name, "left": str(left), "right": str(right)} for name, left, right in find_pairs(inputs)]


def pairs_dataset(path_or_list: PairSource) -> "ray.data.Dataset":
    """A Ray dataset of stereo pairs with columns ``name``, ``left``, ``right`` (paths).

    Takes what the CLI takes (see ``pair_rows``); the pairs are found on the driver, the
    images are read by the actors, so only paths travel.
    """
    return ray.data.from_items(pair_rows(path_or_list))


def _output_spec(outputs: Optional[Mapping[str, Any]]) -> OutputSpec:
    """The outputs travel to the actors as a dict (pickled); each actor builds its spec."""
    if isinstance(outputs, OutputSpec):
        raise TypeError("outputs is a dict of cstr_rs.OutputSpec keywords, e.g. {'disparity': '{name}.png'}")
    return OutputSpec(**dict(outputs or {}))


class Predictor:
    """A callable class for ``Dataset.map_batches``: each actor loads the weights once.

    Args:
        weights: the ``.safetensors`` file; every actor opens this path, so on a cluster it
            must be readable on every node (a shared file system, or the same path on each).
        backend, precision: passed to ``cstr_rs.Model``.
        threads: the actor's compute threads (give ``map_batches`` the same ``num_cpus``).
        output_dir: when set, each pair's files are written there (the CLI's formats and
            ``{name}`` templates, atomically) and the batch carries their paths instead of
            the arrays, so nothing large returns to the driver.
        outputs: what to write: a dict of ``cstr_rs.OutputSpec`` keywords, e.g.
            ``{"disparity": "{name}.png", "occlusion": "{name}_occ.png"}`` (default
            ``{name}.pfm`` disparity).
        skip_existing: with ``output_dir``, skip pairs whose outputs all exist.
        model_kwargs: other ``cstr_rs.Model`` keywords (``max_memory``, ...).

    ``__call__`` takes a batch with ``left`` and ``right`` (paths, or ``(H, W, 3)`` uint8
    arrays) and optionally ``name``, and returns it with ``status`` (``"done"``,
    ``"skipped"`` or ``"failed"``) and ``error`` (the reason, or ``""``), plus ``disparity``
    and ``occlusion`` float32 arrays (without ``output_dir``; empty for a failed pair) or one
    path column per output (with it; ``""`` where nothing was written).
    """

    def __init__(
        self,
        weights: PathLike,
        backend: str = "native",
        threads: Optional[int] = 1,
        precision: str = "f32",
        output_dir: Optional[PathLike] = None,
        outputs: Optional[Mapping[str, Any]] = None,
        skip_existing: bool = False,
        **model_kwargs: Any,
    ) -> None:
        self.model = Model(weights, backend=backend, threads=threads, precision=precision, **model_kwargs)
        self.output_dir = None if output_dir is None else Path(output_dir)
        self.outputs = _output_spec(outputs)
        self.skip_existing = skip_existing
        self.kinds = list(self.outputs.paths(".", "x").keys())

    def __call__(self, batch: Dict[str, np.ndarray]) -> Dict[str, Any]:
        count = len(batch["left"])
        names = batch["name"] if "name" in batch else [str(i) for i in range(count)]
        rows = [self._one(str(names[i]), batch["left"][i], batch["right"][i]) for i in range(count)]
        out = dict(batch)
        for key in rows[0] if rows else []:
            values = [row[key] for row in rows]
            out[key] = values if key in ("disparity", "occlusion") else np.array(values)
        return out

    def _one(self, name: str, left: Any, right: Any) -> Dict[str, Any]:
        if self.output_dir is not None and self.skip_existing and self.outputs.all_exist(self.output_dir, name):
            return self._row("skipped", "", self.outputs.paths(self.output_dir, name))
        try:
            pred = self.model.predict(_image(left), _image(right))
            if self.output_dir is None:
                return {"status": "done", "error": "", "disparity": pred.disparity, "occlusion": pred.occlusion}
            left_path = left if isinstance(left, (str, os.PathLike)) else None
            written = self.outputs.write(self.output_dir, name, pred.disparity, pred.occlusion, left=left_path)
            return self._row("done", "", written)
        except BAD_PAIR_ERRORS as error:
            if self.output_dir is None:
                empty = np.zeros((0, 0), np.float32)
                return {"status": "failed", "error": _reason(error), "disparity": empty, "occlusion": empty}
            return self._row("failed", _reason(error), {})

    def _row(self, status: str, error: str, paths: Mapping[str, Any]) -> Dict[str, Any]:
        row = {"status": status, "error": error}
        row.update({kind: str(paths[kind]) if kind in paths else "" for kind in self.kinds})
        return row


def _image(value: Any) -> np.ndarray:
    """A path is decoded as the CLI decodes it; an array is used as it is."""
    if isinstance(value, (str, os.PathLike, bytes)):
        return read_image(os.fsdecode(value))
    return np.asarray(value)


def _reason(error: BaseException) -> str:
    """One line, like the CLI's: the exception's type where its text does not say it."""
    text = str(error).replace("\n", " ")
    return text if isinstance(error, CstrError) else f"{type(error).__name__}: {text}"


@dataclass
class Summary:
    """What ``predict_dataset`` did: pair names done and skipped, and failed ones with reasons."""

    done: List[str] = field(default_factory=list)
    skipped: List[str] = field(default_factory=list)
    failed: List[Tuple[str, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No pair failed."""
        return not self.failed

    def __str__(self) -> str:
        lines = [f"{len(self.done)} done, {len(self.skipped)} skipped, {len(self.failed)} failed"]
        lines += [f"failed: {name}: {reason}" for name, reason in self.failed]
        return "\n".join(lines)


def predict_dataset(
    path_or_list: PairSource,
    weights: PathLike,
    output_dir: PathLike,
    *,
    outputs: Optional[Mapping[str, Any]] = None,
    concurrency: Optional[int] = None,
    threads_per_actor: int = 1,
    skip_existing: bool = True,
    backend: str = "native",
    precision: str = "f32",
    ray_remote_args: Optional[Mapping[str, Any]] = None,
    predictor: type = Predictor,
    **model_kwargs: Any,
) -> Summary:
    """Runs every pair of ``path_or_list`` on the Ray cluster and writes the CLI's files.

    Args:
        path_or_list: what ``pairs_dataset`` takes.
        weights: the ``.safetensors`` file, readable at this path on every node.
        output_dir: where the files go (created if missing; on a cluster, a shared folder).
        outputs: what to write, as for ``Predictor`` (default: ``{name}.pfm`` disparity).
        concurrency: number of actors; default: the cluster's CPUs // ``threads_per_actor``
            (at most one per pair).
        threads_per_actor: compute threads (and CPUs reserved) per actor.
        skip_existing: skip pairs whose outputs all exist, so a restarted run resumes; the
            check runs on the driver, so a finished dataset starts no actor at all.
        ray_remote_args: more arguments for the actors (``resources``, ``scheduling_strategy``,
            ``max_restarts``...). By default Ray Data restarts an actor that died (a crash, a
            lost node) and retries its task on it.
        predictor: the callable class (a ``Predictor`` subclass, e.g. one that pre-processes).
        model_kwargs: other ``cstr_rs.Model`` keywords.

    Returns:
        Summary: done, skipped, and failed pairs with their reasons (``summary.ok``).
    """
    rows = pair_rows(path_or_list)
    spec = _output_spec(outputs)
    Path(output_dir).mkdir(parents=True, exist_ok=True)
    summary = Summary()
    todo = []
    for row in rows:
        if skip_existing and spec.all_exist(output_dir, row["name"]):
            summary.skipped.append(row["name"])
        else:
            todo.append(row)
    if not todo:
        return summary
    if concurrency is None:
        cpus = int(ray.cluster_resources().get("CPU", 1)) if ray.is_initialized() else os.cpu_count() or 1
        concurrency = max(1, cpus // max(1, threads_per_actor))
    concurrency = min(concurrency, len(todo))
    results = ray.data.from_items(todo).map_batches(
        predictor,
        fn_constructor_kwargs=dict(
            weights=os.fspath(weights),
            backend=backend,
            threads=threads_per_actor,
            precision=precision,
            output_dir=os.fspath(output_dir),
            outputs=None if outputs is None else dict(outputs),
            skip_existing=skip_existing,
            **model_kwargs,
        ),
        compute=ray.data.ActorPoolStrategy(size=concurrency),
        num_cpus=threads_per_actor,
        batch_size=1,
        **dict(ray_remote_args or {}),
    )
    for row in results.select_columns(["name", "status", "error"]).iter_rows():
        if row["status"] == "failed":
            summary.failed.append((row["name"], row["error"]))
        elif row["status"] == "skipped":
            summary.skipped.append(row["name"])
        else:
            summary.done.append(row["name"])
    return summary
