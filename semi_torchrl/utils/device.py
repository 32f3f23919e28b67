"""The ``device`` strings every stage accepts (training, the latent cache, evaluation).

Why in ``utils``: the trainers and the evaluation both take a ``device`` key, and evaluation
may not import the trainers (the layers import only those before them), so the one check they
share lives in the leaf layer.
"""

from __future__ import annotations

import re
from typing import Any

import torch

__all__ = ["check_device"]

_DEVICE = re.compile(r"cpu|cuda(:\d+)?")


def check_device(device: Any) -> torch.device:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"`` as a ``torch.device``; a ValueError naming the
    value when it is malformed or asks for a CUDA device this machine does not have (before
    any data is read, not at the first batch)."""
    if not isinstance(device, str) or not _DEVICE.fullmatch(device):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device={device!r}, but no CUDA device is present "
                             "(torch.cuda.is_available() is False); use device=cpu")
        n = torch.cuda.device_count()
        if dev.index is not None and dev.index >= n:
            raise ValueError(f"device={device!r}, but only {n} CUDA device(s) are present "
                             f"(cuda:0 .. cuda:{n - 1})")
    return dev
