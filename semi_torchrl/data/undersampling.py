"""Rare-event undersampling (paper §3.3): keep every braking/steering frame, subsample cruising.

"The brake and steer are less triggered compared to the throttle", so the paper keeps all the
rare frames and undersamples the abundant ones to rare : abundant ≈ 1 : 3. Implemented as an
index set (and a TorchRL :class:`IndexSampler` over it), never a copy of the data.

Thresholds: a frame is rare when ``brake > 0.1`` or ``|steer| > 0.4``. The ratio only binds
when fewer than 25 % of the candidates are rare. In the training town ``central`` with DART
noise 0.1 (the main job's 20k-frame dataset), the rare share is 48.9 % at
``|steer| > 0.1``, 25.5 % at 0.3 (1 : 2.9, nothing dropped) and 20.5 % at 0.4 (1 : 3.9, so 1 : 3
drops about a fifth of the frames, all cruising); brake > 0.1 alone is 13.6 %. 0.4 (18° of
steering) is still a real turn: junctions, roundabouts, bends. Before the town suite the
roundabout scenario gave 18 % at 0.3 without noise. ``recipes/summarize.py`` prints the rare
share of a dataset; ``end_frames`` reports the ratio before and after.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data.replay_buffers.samplers import Sampler

BRAKE_THRESHOLD = 0.1
STEER_THRESHOLD = 0.4


def _actions(actions: Tensor | TensorDictBase) -> Tensor:
    a = actions.get("action") if isinstance(actions, TensorDictBase) else actions
    a = torch.as_tensor(a)
    if a.ndim != 2 or a.shape[-1] != 3:
        raise ValueError(f"actions must be [N, 3] (throttle, brake, steer), got shape {tuple(a.shape)}")
    return a


def rare_mask(
    actions: Tensor | TensorDictBase, *, brake_threshold: float = BRAKE_THRESHOLD, steer_threshold: float = STEER_THRESHOLD
) -> Tensor:
    """Frames of the rare classes of §3.3: braking or steering (everything else is cruising)."""
    a = _actions(actions)
    return (a[:, 1] > brake_threshold) | (a[:, 2].abs() > steer_threshold)


def undersample_indices(
    actions: Tensor | TensorDictBase,
    *,
    brake_threshold: float = BRAKE_THRESHOLD,
    steer_threshold: float = STEER_THRESHOLD,
    abundant_per_rare: float = 3.0,
    brake_abundant_per_rare: float | None = None,
    candidates: Tensor | None = None,
    generator: torch.Generator | int | None = 0,
) -> Tensor:
    """Sorted row indices: every rare frame of ``candidates`` and a random subset of the rest.

    The paper undersamples the abundant cruising frames so that rare : abundant ≈ 1 : 3.
    ``actions`` is ``[N, 3]`` or the frames' TensorDict (its ``action``); ``candidates``
    (default: all rows) restricts the choice, e.g. to valid sequence end frames or to the
    training episodes. Returns indices only: the data is never copied. Without any rare frame
    there is nothing to balance against, so every candidate is kept (with a warning).

    ``brake_abundant_per_rare`` (default None: off) balances the braking frames on their own:
    they are repeated (whole repeats, so a uniform sampler draws each one more often) until
    kept cruising frames : braking frames ≤ that ratio. Why: the joint rare class is mostly
    steering, so braking for a moving leader was ~9 % of the end frames, and the nets did not
    fit it even on their own training episodes (benchmarks/results/brake_diagnosis.md). The paper names brake
    and steer as the two rare actions; this keeps each of them at its 1 : 3, not only their sum.
    Pair it with ``data.standstill_brake=release`` so that "braking" means slowing a moving car.
    """
    a = _actions(actions)
    rare = rare_mask(a, brake_threshold=brake_threshold, steer_threshold=steer_threshold)
    n = rare.numel()
    if not (isinstance(abundant_per_rare, int | float) and abundant_per_rare >= 0):
        raise ValueError(f"abundant_per_rare must be a number ≥ 0, got {abundant_per_rare!r}")
    cand = torch.arange(n) if candidates is None else torch.as_tensor(candidates).long().reshape(-1).unique()
    if cand.numel() and (int(cand.min()) < 0 or int(cand.max()) >= n):
        raise ValueError(f"candidates must lie in [0, {n}), got [{int(cand.min())}, {int(cand.max())}]")
    if isinstance(generator, int):
        generator = torch.Generator().manual_seed(generator)
    rare_idx, ab_idx = cand[rare[cand]], cand[~rare[cand]]
    if rare_idx.numel() == 0:
        warnings.warn("no rare (braking/steering) frame among the candidates: keeping all", stacklevel=2)
        return cand
    k = min(ab_idx.numel(), round(abundant_per_rare * rare_idx.numel()))
    keep = ab_idx[torch.randperm(ab_idx.numel(), generator=generator)[:k]]
    out = torch.cat([rare_idx, keep])
    if brake_abundant_per_rare is not None:
        if not (isinstance(brake_abundant_per_rare, int | float) and brake_abundant_per_rare > 0):
            raise ValueError(f"brake_abundant_per_rare must be a number > 0 or None, got {brake_abundant_per_rare!r}")
        brake = out[a[out, 1] > brake_threshold]
        if brake.numel():
            reps = max(1, math.ceil(keep.numel() / (brake_abundant_per_rare * brake.numel())))
            out = torch.cat([out] + [brake] * (reps - 1))
    return out.sort().values


def achieved_ratio(
    actions: Tensor | TensorDictBase,
    indices: Tensor | None = None,
    *,
    brake_threshold: float = BRAKE_THRESHOLD,
    steer_threshold: float = STEER_THRESHOLD,
) -> float:
    """Abundant frames per rare frame among ``indices`` (all rows by default; a repeated row
    counts each time, as a sampler draws it); inf without rare."""
    rare = rare_mask(actions, brake_threshold=brake_threshold, steer_threshold=steer_threshold)
    if indices is not None:
        rare = rare[torch.as_tensor(indices).long()]
    n_rare = int(rare.sum())
    return float(rare.numel() - n_rare) / n_rare if n_rare else math.inf


class IndexSampler(Sampler):
    """Uniform sampling with replacement over a fixed set of storage rows (no data copied).

    Plug :func:`undersample_indices` into a TorchRL buffer:
    ``load_dataset(path, sampler=IndexSampler(idx), batch_size=64)``.
    """

    def __init__(self, indices: Tensor) -> None:
        idx = torch.as_tensor(indices).long().reshape(-1)
        if idx.numel() == 0 or int(idx.min()) < 0:
            raise ValueError("indices must be a non-empty set of non-negative rows")
        self.indices = idx

    def sample(self, storage, batch_size: int) -> tuple[Tensor, dict]:
        if int(self.indices.max()) >= len(storage):
            raise RuntimeError(f"index {int(self.indices.max())} beyond the storage ({len(storage)} rows)")
        pick = torch.randint(self.indices.numel(), (batch_size,), generator=self._rng)
        return self.indices[pick], {}

    def state_dict(self) -> dict[str, Any]:
        return {"indices": self.indices.clone()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.indices = state_dict["indices"].clone()

    def _empty(self) -> None:
        pass

    def dumps(self, path) -> None:
        Path(path).mkdir(parents=True, exist_ok=True)
        torch.save(self.indices, Path(path) / "indices.pt")

    def loads(self, path) -> None:
        self.indices = torch.load(Path(path) / "indices.pt")


