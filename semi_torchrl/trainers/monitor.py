"""What a training loop shows and records besides the weights: progress bar, logger, validation.

Why a separate module: the loops in `semi_torchrl.trainers.training` stay about optimisation and
exact resumption; everything here is observation only and draws from no RNG the loops use,
so turning the bar, the logger or validation on or off never changes the trained weights.

* Progress: a tqdm bar over the optimiser steps (starting at the resumed step), showing
  the windowed training loss and the last validation loss. `progress=False` disables it.
* Logger: a TorchRL logger (``semi_torchrl.utils.loggers``: csv by default, tensorboard,
  wandb, mlflow). Every `log_every` steps the *mean* of each recorded term over the window is
  logged as `train/<term>` (means, not the last step's value: BC losses on 32-sample
  batches are noisy). Validation is logged as `val/<term>`. Both go through the logger's
  ``log_metrics`` (one call per window: one wandb history row per step, not one per term),
  so every backend receives the same names, values and steps. A resumed loop restarts at its
  checkpoint's step and logs the steps after it again, so the CSV files first drop their
  rows after that step (`trim_csv_logs`): each step appears once, as in an uninterrupted run.
  (TensorBoard event files are append-only: there a resumed run's later event of a step wins;
  wandb and mlflow start a new run.) A logger `make_logger` built is closed with the
  monitor (wandb's offline files are complete only after ``finish``).
* Validation: a fixed subset of held-out samples (chosen once by its own seeded generator),
  scored in eval mode without gradients; the same subset every time, so the numbers are
  comparable across steps and across a resume.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from torchrl.record.loggers import CSVLogger, Logger

from semi_torchrl.utils.io import atomic_write
from semi_torchrl.utils.loggers import LOGGERS, check_logger, close_logger, made_here, make_logger

__all__ = ["LOGGERS", "check_logger", "make_logger", "TrainMonitor", "trim_csv_logs", "val_subset",
           "val_summary"]


def trim_csv_logs(logger: Logger | None, last_step: int) -> None:
    """Drop the rows after ``last_step`` from a `CSVLogger`'s scalar files (``<step>,<value>``
    lines), before a loop resumed at ``last_step`` logs those steps again; other loggers are
    left as they are. The files are rewritten whole and atomically, before the logger opens
    them (it appends through handles it opens on the first `log_scalar`)."""
    if not isinstance(logger, CSVLogger):
        return
    for csv in sorted(Path(logger.experiment.log_dir, "scalars").rglob("*.csv")):
        lines = csv.read_text(encoding="utf-8").splitlines(keepends=True)
        kept = [ln for ln in lines if ln.endswith("\n") and _row_step(ln) <= last_step]
        if kept != lines:
            atomic_write(csv, "".join(kept))


def _row_step(line: str) -> float:
    """The step of a CSV row; a row that cannot be read (torn by a kill) counts as after any step."""
    try:
        return int(line.split(",", 1)[0])
    except ValueError:
        return math.inf


def val_subset(n: int, size: int, seed: int) -> torch.Tensor:
    """Positions `[k]` (sorted) of a fixed validation subset of `min(n, size)` out of `n`."""
    if n <= size:
        return torch.arange(n)
    g = torch.Generator().manual_seed(seed)
    return torch.randperm(n, generator=g)[:size].sort().values


def val_summary(history: Iterable[dict]) -> dict[str, float | int] | None:
    """Best and last validation loss of a history (entries with a `val_loss`), else None."""
    vals = [(h["step"], h["val_loss"]) for h in history if "val_loss" in h]
    if not vals:
        return None
    best_step, best = min(vals, key=lambda sv: sv[1])
    return {"best_val_loss": best, "best_val_step": best_step,
            "last_val_loss": vals[-1][1], "last_val_step": vals[-1][0]}


class TrainMonitor:
    """Progress bar + windowed-mean logging for one loop; `close()` (or `with`) when done."""

    def __init__(
        self,
        desc: str,
        total: int,
        start: int,
        *,
        progress: bool = True,
        logger: Logger | None = None,
        log_every: int = 50,
    ) -> None:
        from tqdm.auto import tqdm

        if isinstance(log_every, bool) or not isinstance(log_every, int) or log_every < 1:
            raise ValueError(f"log_every must be an int >= 1, got {log_every!r}")
        self.logger, self.log_every = logger, log_every
        trim_csv_logs(logger, start)  # a resume logs the steps after its checkpoint again
        self.bar = tqdm(total=total, initial=start, desc=desc, unit="step", disable=not progress,
                        dynamic_ncols=True, mininterval=1.0)
        self._sums: dict[str, float] = defaultdict(float)
        self._count = 0
        self._postfix: dict[str, str] = {}

    def step(self, step: int, record: dict[str, Any]) -> None:
        """One finished optimiser step with its recorded scalars (`record["step"]` ignored)."""
        for k, v in record.items():
            if k != "step":
                self._sums[k] += float(v)
        self._count += 1
        self.bar.update(1)
        if step % self.log_every == 0:
            means = {k: s / self._count for k, s in self._sums.items()}
            finite = {f"train/{k}": v for k, v in means.items() if math.isfinite(v)}
            if self.logger is not None and finite:
                self.logger.log_metrics(finite, step=step)
            self._postfix["loss"] = f"{means.get('loss', math.nan):.4g}"
            self.bar.set_postfix(self._postfix, refresh=False)
            self._sums.clear()
            self._count = 0

    def validation(self, step: int, record: dict[str, float]) -> None:
        """Validation scalars of `step` (keys like `val_loss`), logged as `val/<term>`."""
        if self.logger is not None and record:
            self.logger.log_metrics({"val/" + k.removeprefix("val_"): float(v) for k, v in record.items()},
                                    step=step)
        if "val_loss" in record:
            self._postfix["val"] = f"{record['val_loss']:.4g}"
            self.bar.set_postfix(self._postfix, refresh=False)

    def close(self) -> None:
        """Close the bar, and the logger if `make_logger` built it (a caller's own stays open)."""
        self.bar.close()
        if made_here(self.logger):
            close_logger(self.logger)

    def __enter__(self) -> TrainMonitor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
