"""Evaluation's networks on an accelerator, the simulator and every record on the CPU.

``evaluate_policy(device="cuda")`` (``recipes/evaluate.py device=cuda``, the main job's
``eval.device``) runs the two networks of a drive, the VQ-VAE encoder inside ``VQEncode`` and
the policy, on that device. Everything else stays where the simulator is: the env's
tensordicts, ``CatFrames``' history, the recorded frames and the metrics.

Why only the networks cross: highway-env steps and draws on the CPU, and the records are read
back as numpy arrays, so moving whole tensordicts would copy every key to the device and back
each step. Per step only the policy's inputs go out and its action comes back; the encoder
gets its pixels moved by ``VQEncode.encode`` and its outputs are cast back to the CPU when they
are set into the env's (CPU) tensordict.

Where the copies are made: in the process that drives (a worker, a Ray task, or this one), from
the CPU models each of them receives, so a pool's processes never inherit CUDA state. On the CPU
every helper here returns its argument unchanged: a CPU evaluation runs exactly the operations
it ran before the key existed, and its results stay bit for bit the committed ones.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from tensordict import TensorDictBase

__all__ = ["OnDevice", "models_on", "on_device"]


def models_on(device: torch.device, *models: Any) -> tuple[Any, ...]:
    """``models`` (policies, VQ-VAEs, ``None``) as copies on ``device``; the same objects on the
    CPU. Copies, because in-process evaluation holds the caller's own modules."""
    if device.type == "cpu":
        return models
    return tuple(None if m is None else copy.deepcopy(m).to(device) for m in models)


class OnDevice:
    """Call ``actor`` on ``device`` with the keys it reads, and write the keys it sets back
    into the caller's tensordict on the CPU.

    ``in_keys`` / ``out_keys`` are the policy's (a ``TensorDictModule``); the ``"_step"`` mask
    of a batched drive goes along, so a ``RowwiseActor`` inside still skips the finished rows.
    """

    def __init__(self, actor: Any, device: torch.device, *, in_keys: Any, out_keys: Any) -> None:
        self.actor, self.device = actor, device
        self.in_keys, self.out_keys = list(in_keys), list(out_keys)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        keys = [k for k in (*self.in_keys, "_step") if k in td.keys(include_nested=True)]
        out = self.actor(td.select(*keys).to(self.device))
        td.update(out.select(*self.out_keys).to("cpu"))
        return td


def on_device(actor: Any, policy: Any, device: torch.device) -> Any:
    """``actor`` (``policy`` prepared for the env, perhaps wrapped row by row) run on ``device``;
    ``actor`` itself on the CPU or for a row with no network (``policy`` None: a baseline)."""
    if device.type == "cpu" or policy is None:
        return actor
    return OnDevice(actor, device, in_keys=policy.in_keys, out_keys=policy.out_keys)
