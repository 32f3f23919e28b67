"""``backend: local | ray``: one switch, one call per stage, whichever backend runs it.

Why dispatchers rather than an ``if`` in every caller: the main job's stages, the recipes and
the benchmarks then all pick the backend the same way, with the same arguments, and a
misspelt backend or a missing Ray install is the same clear error everywhere.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

from semi_torchrl.data.collection import collect
from semi_torchrl.data.storage import DatasetInfo
from semi_torchrl.distributed.ray import RayOptions, evaluate_ray, require_ray
from semi_torchrl.distributed.ray_collection import collect_ray
from semi_torchrl.evaluation.evaluate import evaluate_rows_local
from semi_torchrl.evaluation.metrics import RouteResult

__all__ = ["BACKENDS", "check_backend", "collect_with", "evaluate_rows"]

BACKENDS = ("local", "ray")


def check_backend(backend: str) -> str:
    """``backend`` if valid and usable here; a ValueError / an install hint otherwise."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        require_ray()
    return backend


def collect_with(
    backend: str, out_dir: str | os.PathLike, *, ray: RayOptions | Mapping[str, Any] | None = None,
    **kwargs: Any,
) -> DatasetInfo:
    """``semi_torchrl.data.collect(out_dir, **kwargs)`` locally or on Ray (same dataset).

    On Ray the worker count is ``ray.num_workers`` (``kwargs['num_workers']`` counts local
    worker processes)."""
    if check_backend(backend) == "local":
        return collect(out_dir, **kwargs)
    kwargs.pop("num_workers", None)
    return collect_ray(out_dir, options=ray, **kwargs)


def evaluate_rows(
    rows: Sequence[Mapping[str, Any]], *, backend: str = "local",
    ray: RayOptions | Mapping[str, Any] | None = None,
    jsonl_path: str | os.PathLike | None = None, retry_failed: bool = False,
) -> list[RouteResult]:
    """``evaluate_policy(**row, jsonl_path=, retry_failed=)`` for each row, locally (every row's
    routes in one worker pool, ``evaluate_rows_local``) or on Ray (in parallel): the same
    results, in the same order, the same ``jsonl_path``."""
    if check_backend(backend) == "ray":
        return evaluate_ray(rows, jsonl_path=jsonl_path, retry_failed=retry_failed, options=ray)
    return evaluate_rows_local(rows, jsonl_path=jsonl_path, retry_failed=retry_failed)
