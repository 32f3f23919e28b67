"""Reading one route's per-frame arrays out of a rollout, and the per-frame route alignment.

Split from :mod:`semi_torchrl.evaluation.metrics` because it is a different question: how a
TorchRL rollout (or a plain mapping of arrays) is turned into 1-d numpy series, not how a route
or a town is scored.  ``metrics`` re-exports ``frame_similarity`` and
``DEFAULT_LATERAL_TOLERANCE_M``, so imports from there keep working.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["DEFAULT_LATERAL_TOLERANCE_M", "ROLLOUT_KEYS", "as_1d", "frame_similarity", "read_array"]

DEFAULT_LATERAL_TOLERANCE_M = 2.0
"""Half of a 4 m lane: a vehicle whose centre reaches the lane edge has similarity 0."""
# The keys every scored route needs (the paper's four metrics).
ROLLOUT_KEYS = ("collision", "speed", "route_heading_error", "route_lateral_offset")


def as_1d(x: Any, name: str) -> np.ndarray:
    """``x`` (a tensor, array or list of shape [T] or [T, 1]) as a 1-d numpy array."""
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1:
        raise ValueError(f"{name} must have shape [T] or [T, 1], got {a.shape}")
    return a


def frame_similarity(
    heading_error: Any, lateral_offset: Any, lateral_tolerance_m: float = DEFAULT_LATERAL_TOLERANCE_M
) -> np.ndarray:
    """Per-frame route alignment s_t in [0, 1] (formula in the ``metrics`` module docstring)."""
    if not lateral_tolerance_m > 0:
        raise ValueError(f"lateral_tolerance_m must be > 0, got {lateral_tolerance_m}")
    he = as_1d(heading_error, "route_heading_error")
    lo = as_1d(lateral_offset, "route_lateral_offset")
    if he.shape != lo.shape:
        raise ValueError(f"heading_error has {he.size} frames, lateral_offset {lo.size}")
    return np.maximum(0.0, np.cos(he)) * np.maximum(0.0, 1.0 - np.abs(lo) / lateral_tolerance_m)


def read_array(source: Any, key: str, required: bool) -> np.ndarray | None:
    """Read ``key`` from a rollout TensorDict (under "next") or a plain mapping; None when
    absent and not ``required`` (an env that predates the key)."""
    if hasattr(source, "batch_size"):  # TensorDictBase, without importing tensordict
        if len(source.batch_size) != 1:
            raise ValueError(f"expected a rollout of one route, shape [T], got {tuple(source.batch_size)}")
        nk = ("next", key)
        if nk in source.keys(include_nested=True):
            return as_1d(source.get(nk), key)
    elif isinstance(source, Mapping):
        if key in source and source[key] is not None:
            return as_1d(source[key], key)
    else:
        raise ValueError(f"expected a TensorDict rollout or a mapping of arrays, got {type(source)}")
    if required:
        raise ValueError(f"rollout lacks required key {key!r}")
    return None
