"""Held-out episodes and the training end frames (undersampled, §3.3).

* Held-out episodes: the last ``val_fraction`` of the episodes (at least one when there
  are two or more) are for validation only, for the VQ-VAE and the policy. Episodes are
  stored contiguously in order, so the split is one row boundary and the training frames
  are a view of the memmap, never a copy.
* Rare-event undersampling picks which *end frames* the BC sampler draws:
  ``undersample_indices`` restricted to the training episodes. Every frame is a valid end
  frame (``semi_torchrl.data.sequences`` pads episode starts). Validation uses every
  held-out frame: it measures the distribution the policy will drive in, not the
  rebalanced one.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase

from semi_torchrl.data.undersampling import (
    BRAKE_THRESHOLD,
    achieved_ratio,
    rare_mask,
    undersample_indices,
)
from semi_torchrl.utils.config import ConfigError

__all__ = ["Split", "split_episodes", "end_frames", "ratio_summary"]


@dataclass(frozen=True)
class Split:
    """Rows ``[0, boundary)`` are training episodes, ``[boundary, n)`` held-out ones."""

    boundary: int
    n: int
    train_episodes: int
    val_episodes: int

    @property
    def val_rows(self) -> torch.Tensor:
        return torch.arange(self.boundary, self.n)

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


def split_episodes(frames: TensorDictBase, val_fraction: float) -> Split:
    """Hold out the last ``val_fraction`` of the episodes (≥ 1 of them if there are ≥ 2)."""
    if not 0.0 <= float(val_fraction) < 1.0:
        raise ConfigError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    ep = torch.as_tensor(frames.get("episode")).reshape(-1)
    uniq, counts = torch.unique_consecutive(ep, return_counts=True)
    n_ep = uniq.numel()
    n_val = 0
    if val_fraction > 0 and n_ep >= 2:
        n_val = min(max(1, round(val_fraction * n_ep)), n_ep - 1)
    boundary = int(counts[: n_ep - n_val].sum())
    return Split(boundary, int(ep.numel()), n_ep - n_val, n_val)


def end_frames(frames: TensorDictBase, split: Split, undersample: dict | None) -> torch.Tensor:
    """Training end frames: ``undersample_indices`` (§3.3) restricted to training rows."""
    rows = torch.arange(split.boundary)
    if not undersample:
        return rows
    try:
        idx = torch.as_tensor(undersample_indices(frames, candidates=rows, **undersample)).long().reshape(-1)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"data.undersample: {err}") from None
    idx = idx[idx < split.boundary]  # candidates already are; a guard, not a filter
    if idx.numel() == 0:
        raise ConfigError("undersampling kept no training frame; loosen data.undersample")
    return idx


def ratio_summary(frames: TensorDictBase, split: Split, ends: torch.Tensor,
                  undersample: dict | None) -> dict[str, float | int | str | None]:
    """Rare : abundant of the training frames before and after undersampling (for the report:
    a ratio that does not bind is visible). Rare uses ``undersample``'s thresholds (the
    defaults without it). A ratio without a rare or braking frame is None, with a
    ``<key>_note`` saying so."""
    th = {k: v for k, v in (undersample or {}).items() if k in ("brake_threshold", "steer_threshold")}
    rows = torch.arange(split.boundary)
    brake = float(th.get("brake_threshold", BRAKE_THRESHOLD))
    b = torch.as_tensor(frames.get("action"))[:, 1] > brake
    rare = rare_mask(frames, **th)

    def brake_ratio(idx: torch.Tensor) -> float:  # cruising (not rare) frames per braking frame
        n_b = int(b[idx].sum())
        n_ab = idx.numel() - int(rare[idx].sum())
        return n_ab / n_b if n_b else math.inf

    out: dict[str, float | int | str | None] = {
        "candidates": int(rows.numel()), "kept": int(ends.numel()), "unique_kept": int(ends.unique().numel()),
        "abundant_per_rare_before": achieved_ratio(frames, rows, **th),
        "abundant_per_rare_after": achieved_ratio(frames, ends, **th),
        "abundant_per_brake_before": brake_ratio(rows), "abundant_per_brake_after": brake_ratio(ends),
        "target": None if not undersample else undersample.get("abundant_per_rare", 3.0),
        "brake_target": None if not undersample else undersample.get("brake_abundant_per_rare")}
    # No rare (or braking) frame makes a ratio infinite, which strict JSON cannot hold (the stage
    # records are strict JSON): null, and a note saying why, so a reader does not take it for 0
    notes = {"abundant_per_rare": "no rare frame", "abundant_per_brake": "no braking frame"}
    for key, value in list(out.items()):
        if isinstance(value, float) and math.isinf(value):
            out[key] = None
            out[f"{key}_note"] = notes[key.rsplit("_", 1)[0]]
    return out
