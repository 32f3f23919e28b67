"""Helpers shared by the VQ-VAE and BC training loops."""

from __future__ import annotations

import torch


def _check_every(cfg) -> None:
    for name in ("steps", "batch_size", "ckpt_every", "log_every", "val_every", "val_size"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "steps" else 1):
            raise ValueError(f"{name} must be a positive int, got {v!r}")


def _due(step: int, every: int, last: int) -> bool:
    return step % every == 0 or step == last


def _record(out: dict, keys) -> dict:
    """The step's scalars as floats, read in one transfer (one sync per step on an accelerator,
    not one per term; on the CPU the same values as ``float()`` of each)."""
    vals = torch.stack([out[k].detach() for k in keys]).tolist()
    return dict(zip(keys, vals, strict=True))
