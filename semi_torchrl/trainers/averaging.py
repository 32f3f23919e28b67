"""An exponential moving average (EMA) of the BC weights: the policy that is validated and saved.

Why (docs/DESIGN.md, "Policy and heads"): trained on the same DAgger dataset with three seeds, one SEMI
policy's closed-loop driving score in ``central`` scattered from 38 to 64 (sigmoid heads, last
weights), while the *mean action* of the three drove 66.2 on the evaluation routes and 66.1 on
validation routes, above every member's mean. An EMA of the weights along one run (Polyak
averaging) is the cheap relative of that ensemble: one net, no extra training. Built on
``torch.optim.swa_utils`` (``AveragedModel`` + ``get_ema_multi_avg_fn``), not by hand.
Measured with the clamp heads (decay 0.998, two seeds): no gain (the held-out loss then picked
early, crawling checkpoints; the last averaged weights drove no better than the clamp alone), so
it is an option, off by default.

With ``ema_decay > 0`` the trainer validates, snapshots (``best``) and saves (``model``,
``vqvae``) the averaged weights, and keeps the raw ones it trains under ``"train"`` so a resume
continues both exactly. A fine-tuned encoder (published OREO) is averaged alongside the policy.
"""

from __future__ import annotations

import math

import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

__all__ = ["WeightEMA", "check_ema_decay"]


def check_ema_decay(decay: float) -> float:
    """``decay`` as a float in ``[0, 1)`` (0: off), else a ValueError naming it."""
    if isinstance(decay, bool) or not isinstance(decay, (int, float)) or not math.isfinite(decay) \
            or not 0.0 <= decay < 1.0:
        raise ValueError(f"ema_decay must be a number in [0, 1) (0: off), got {decay!r}")
    return float(decay)


class WeightEMA:
    """``avg ← decay · avg + (1 − decay) · weights`` after every optimiser step, for the policy and
    (when given) the trainable encoder; the first update copies the weights."""

    def __init__(self, policy: torch.nn.Module, encoder: torch.nn.Module | None, decay: float) -> None:
        fn = get_ema_multi_avg_fn(check_ema_decay(decay))
        self._avg = [AveragedModel(m, multi_avg_fn=fn) if m is not None else None for m in (policy, encoder)]

    @property
    def policy(self) -> torch.nn.Module:
        return self._avg[0].module

    @property
    def encoder(self) -> torch.nn.Module | None:
        return self._avg[1].module if self._avg[1] is not None else None

    @torch.no_grad()
    def update(self, policy: torch.nn.Module, encoder: torch.nn.Module | None) -> None:
        for avg, m in zip(self._avg, (policy, encoder), strict=True):
            if avg is not None:
                avg.update_parameters(m)

    def n_averaged(self) -> int:
        return int(self._avg[0].n_averaged)

    def set_n_averaged(self, n: int) -> None:
        """After loading averaged weights into ``policy``/``encoder`` (a resume)."""
        for avg in self._avg:
            if avg is not None:
                avg.n_averaged.fill_(int(n))
