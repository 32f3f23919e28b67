"""Where a training loop runs: the ``device`` key of ``VQTrainConfig`` / ``PolicyTrainConfig``.

Why one module: both loops and the latent cache accept the same strings with the same error,
and move data the same way. The CPU is the bit-for-bit reference (the golden smoke run), so
every helper here is a no-op on the CPU: a CPU run executes exactly the operations it did
before the device key existed.

What stays on the CPU whatever the device: the replay buffer / memmap storage (batches are
gathered there and moved with ``non_blocking``), every RNG that draws batches or masks (CPU
``torch.Generator``s, so a CUDA run sees the same batches and masks as a CPU run with the
same seed), and the checkpoints (CPU tensors, so a CUDA-trained file loads anywhere).
"""

from __future__ import annotations

import copy
from typing import Any, TypeVar

import torch

from semi_torchrl.utils.device import check_device

__all__ = ["check_device", "to_device", "cpu_state", "device_rng_state", "set_device_rng_state"]

T = TypeVar("T")


def to_device(x: T, device: torch.device) -> T:
    """A CPU batch (tensor or TensorDict) on ``device``; the very same object on the CPU.

    ``non_blocking``: the copy is queued on the current stream, so kernels that read it are
    ordered after it and the host can go on building the next batch."""
    if device.type == "cpu":
        return x
    return x.to(device, non_blocking=True)


def _cpu(obj: Any) -> Any:
    if torch.is_tensor(obj):
        return obj.cpu()
    if isinstance(obj, dict):  # shallow copy first: a state dict's ``_metadata`` survives
        out = copy.copy(obj)
        for k, v in obj.items():
            out[k] = _cpu(v)
        return out
    if isinstance(obj, (list, tuple)):
        return type(obj)(_cpu(v) for v in obj)
    return obj


def cpu_state(obj: T, device: torch.device) -> T:
    """A state dict (nested dicts/lists of tensors) with CPU tensors, for a checkpoint that
    loads on any machine; unchanged (the same object) when training on the CPU."""
    return obj if device.type == "cpu" else _cpu(obj)


def device_rng_state(device: torch.device) -> dict[str, torch.Tensor]:
    """The accelerator's RNG state for a checkpoint (``{}`` on the CPU, whose state the loops
    store already): CUDA kernels that draw (dead-code re-seeding) use it, so a resumed CUDA
    run continues the same stream."""
    if device.type == "cuda":
        return {"cuda": torch.cuda.get_rng_state(device)}
    return {}


def set_device_rng_state(rng: dict, device: torch.device) -> None:
    """Restore what ``device_rng_state`` stored, when it was stored for this device type."""
    if device.type == "cuda" and "cuda" in rng:
        torch.cuda.set_rng_state(rng["cuda"], device)
