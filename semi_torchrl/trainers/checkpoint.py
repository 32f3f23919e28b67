"""Checkpoint plumbing of the training loops: atomic `weights_only` files, clear mismatch errors.

Kept apart from `semi_torchrl.trainers.training` so the loops read as optimisation only. A checkpoint
is a dict of plain data (state dicts, config dicts, RNG states, the history) with a
`"kind"` tag, so loading it with `torch.load(weights_only=True)` is safe and a VQ-VAE file
passed where a policy is expected fails with a message instead of a shape error.
"""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path
from typing import Any

__all__ = ["RESUMABLE", "as_config", "atomic_save", "load_checkpoint", "check_compatible",
           "load_weights", "check_finite"]

import torch

from semi_torchrl.utils.config import config_diff
from semi_torchrl.utils.io import atomic_write_with

# Keys that may change between a run and its resumption: they do not change the weights
# (``device`` only within floating-point rounding: a run may go on on another device).
RESUMABLE = {"steps", "ckpt_every", "resume", "log_every", "val_every", "val_size", "device"}


def as_config(cls, cfg):
    if isinstance(cfg, cls):
        return cfg
    if isinstance(cfg, dict):
        unknown = set(cfg) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
        return cls(**cfg)
    raise TypeError(f"cfg must be a {cls.__name__} or a dict, got {type(cfg).__name__}")


def plain(x: Any) -> Any:
    """JSON round trip: tuples -> lists, so stored and current configs compare equal."""
    return json.loads(json.dumps(x))


def atomic_save(obj: dict, path: Path) -> None:
    """``torch.save`` that never leaves a torn checkpoint: a resume reads either the previous
    file or the new one (temporary file, fsync, ``os.replace``, directory fsync)."""
    atomic_write_with(path, lambda f: torch.save(obj, f))


def load_checkpoint(path: Path, kind: str) -> dict:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ValueError(f"{path} does not exist (expected a {kind} checkpoint)") from None
    except Exception as err:  # not a torch file at all (unpickling/zip errors vary by input)
        raise ValueError(f"{path} is not a {kind} checkpoint: torch.load failed "
                         f"({type(err).__name__}: {str(err).splitlines()[0][:200]})") from None
    if not isinstance(ckpt, dict) or ckpt.get("kind") != kind:
        got = ckpt.get("kind") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not a {kind} checkpoint (kind={got!r})")
    return ckpt


def check_compatible(path: Path, stored: dict, current: dict, *,
                     resumable: frozenset[str] | set[str] = RESUMABLE, why: str = "") -> None:
    """Refuse a resume whose config differs from the checkpoint's outside ``resumable`` (the
    keys a resumed run may change: length, logging, device). A trainer whose weights depend on
    one of those keys (a cosine schedule on ``steps``) passes a smaller set and says ``why``."""
    if stored.get("method") != current.get("method"):
        raise ValueError(
            f"checkpoint {path} was trained with method {stored.get('method')!r}, "
            f"but the config asks for {current.get('method')!r}"
        )
    diff = config_diff(plain(stored), plain(current), ignore=resumable)
    if diff:
        raise ValueError(
            f"checkpoint {path} has a different config for {[k for k, _, _ in diff]}: "
            + "; ".join(f"{k}: checkpoint {a!r} vs config {b!r}" for k, a, b in diff)
            + (f" ({why})" if why else "")
        )


def load_weights(module: torch.nn.Module, state: dict, path: Path) -> None:
    try:
        module.load_state_dict(state)
    except RuntimeError as err:
        raise ValueError(f"checkpoint {path} does not fit the model (wrong shapes?): {err}") from err


def check_finite(loss: torch.Tensor, step: int, ckpt: Path) -> None:
    if not torch.isfinite(loss):
        last = f"{ckpt} is the last good checkpoint" if ckpt.exists() else "no checkpoint was written"
        raise FloatingPointError(f"non-finite loss {loss.item()} at step {step + 1}; stopping ({last})")
