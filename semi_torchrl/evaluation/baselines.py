"""The reference rows that are not trained: the expert (upper bound), zero and stop (floors).

Why rows like any other (same routes, same metrics, same report columns): a metric that a
trivial policy wins is a defect, and it shows only when ``zero`` (always ``[0, 0, 0]``) and
``stop`` (always full brake: never crashes, never arrives) sit beside the learned rows.
The expert's distances are every route's completion denominator (``reference``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import TransformedEnv

from semi_torchrl.envs.expert import make_expert

__all__ = ["Baseline", "BASELINES", "constant_policy", "zero_policy", "stop_policy"]


class _Constant(nn.Module):
    def __init__(self, action: Sequence[float]):
        super().__init__()
        self.register_buffer("action", torch.as_tensor(action, dtype=torch.float32).reshape(3))

    def forward(self, speed: torch.Tensor) -> torch.Tensor:
        return self.action.to(speed.device).expand(*speed.shape[:-1], 3).clone()


def constant_policy(action: Sequence[float]) -> TensorDictModule:
    """Always the same ``[throttle, brake, steer]``, whatever it sees."""
    return TensorDictModule(_Constant(action), in_keys=["speed"], out_keys=["action"])


def zero_policy() -> TensorDictModule:
    """Always ``[throttle, brake, steer] = [0, 0, 0]`` (the ego coasts straight on)."""
    return constant_policy((0.0, 0.0, 0.0))


def stop_policy() -> TensorDictModule:
    """Always full brake ``[0, 1, 0]``: the ego stops and stays put."""
    return constant_policy((0.0, 1.0, 0.0))


@dataclass(frozen=True)
class Baseline:
    """A reference row that is not trained: its policy is built from the env."""

    name: str
    description: str
    make: Callable[[TransformedEnv], TensorDictModule]
    env_options: Mapping[str, Any] = field(default_factory=dict)
    reference: bool = False  # its distance_m is every route's completion denominator


BASELINES: Mapping[str, Baseline] = MappingProxyType({
    "expert": Baseline("expert", "the privileged scripted expert (upper bound)", make_expert,
                       {"expert": True}, reference=True),
    "zero": Baseline("zero", "always [0, 0, 0]: the floor a policy must clearly beat",
                     lambda env: zero_policy()),
    "stop": Baseline("stop", "always full brake [0, 1, 0]: never crashes, never arrives",
                     lambda env: stop_policy()),
})
