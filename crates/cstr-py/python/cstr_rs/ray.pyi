"""Type stubs for cstr_rs.ray: CSTR batch inference over a Ray cluster (Ray Data)."""

import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Type, Union

import numpy as np
import ray.data

_Path = Union[str, "os.PathLike[str]"]
PairSource = Union[_Path, Sequence[_Path], Sequence[Tuple[_Path, _Path]]]

BAD_PAIR_ERRORS: Tuple[Type[BaseException], ...]

def pair_rows(path_or_list: PairSource) -> List[Dict[str, str]]:
    """The pairs ``cstr-cli predict`` would run, as ``{"name", "left", "right"}`` rows."""

def pairs_dataset(path_or_list: PairSource) -> ray.data.Dataset:
    """A dataset with columns ``name``, ``left``, ``right`` (paths) from a benchmark folder, a
    list file, two folders matched by name, or a list of ``(left, right)`` paths."""

class Predictor:
    """A callable class for ``Dataset.map_batches(Predictor, fn_constructor_kwargs=...,
    concurrency=N, num_cpus=threads, batch_size=1)``; each actor loads the weights once.
    Adds ``status``/``error`` columns and either ``disparity``/``occlusion`` arrays or, with
    ``output_dir``, one path column per output written."""

    def __init__(
        self,
        weights: _Path,
        backend: str = "native",
        threads: Optional[int] = 1,
        precision: str = "f32",
        output_dir: Optional[_Path] = None,
        outputs: Optional[Mapping[str, Any]] = None,
        skip_existing: bool = False,
        **model_kwargs: Any,
    ) -> None: ...
    def __call__(self, batch: Dict[str, np.ndarray]) -> Dict[str, Any]: ...

class Summary:
    """Pair names done and skipped, and failed ones with their reasons."""

    done: List[str]
    skipped: List[str]
    failed: List[Tuple[str, str]]
    def __init__(
        self, done: List[str] = ..., skipped: List[str] = ..., failed: List[Tuple[str, str]] = ...
    ) -> None: ...
    @property
    def ok(self) -> bool: ...

def predict_dataset(
    path_or_list: PairSource,
    weights: _Path,
    output_dir: _Path,
    *,
    outputs: Optional[Mapping[str, Any]] = None,
    concurrency: Optional[int] = None,
    threads_per_actor: int = 1,
    skip_existing: bool = True,
    backend: str = "native",
    precision: str = "f32",
    ray_remote_args: Optional[Mapping[str, Any]] = None,
    predictor: Type[Predictor] = ...,
    **model_kwargs: Any,
) -> Summary:
    """Runs every pair on the Ray cluster, writes the CLI's files under ``output_dir`` and
    returns what was done, skipped and failed (with reasons)."""
