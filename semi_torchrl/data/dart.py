"""The executed action of a collection: DART noise and recovery perturbations.

Behaviour cloning only sees the states the expert visits. A learned policy drifts from them
(covariate shift), so the data should also show the expert *recovering* from states a little
off its own course. Two ways, both leaving the recorded label the expert's clean command:

- **DART noise** (Laskey et al. 2017): the executed action is the expert's plus i.i.d.
  Gaussian noise of std ``noise``, clipped to the action box. Independent per frame, so it
  barely moves the speed: at 0.1 the speed drifts about ±0.3 m/s over 2 s.
- **Recovery perturbations** (``Perturbation``; synthetic perturbations in the spirit of
  ChauffeurNet, Bansal et al. 2018): now and then, for ``steps`` frames, the executed brake is
  released and ``throttle`` is added to the throttle (optionally ``steer`` pushed one way), and
  then the expert takes over again. With ``brake > 0`` half of them *hold the car back*
  instead (throttle released, brake at least ``brake``), so the data also show the expert
  pulling away from a speed below its own. Measured (benchmarks/results/crash_diagnosis.md):
  the main job's policies crash mostly by running into a slower leader at 8-12 m/s, where the
  expert beside them brakes fully. A state the expert never puts itself in, hence no label for
  it in the data; a perturbation puts it there with the expert's label (brake) attached.
  Pushes alone made the policy slow (in closed loop it stood still in 25 % of the frames, where
  the expert beside it wanted a throttle of 0.6, a state its data hardly hold; docs/DESIGN.md,
  "Label and data options"); hold-backs put those states, with their labels, into the data.

Both are functions of ``(seed, episode, step)`` only (hashes, no generator state), so a
dataset does not depend on the number of workers or on where a collection was interrupted.
This file decides what is executed, hence what is recorded: it is part of
:func:`~semi_torchrl.data.storage.code_fingerprint`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from semi_torchrl.envs.action import ACTION_HIGH, ACTION_LOW

__all__ = ["Perturbation", "make_collect_policy", "mix64"]

_M64 = (1 << 64) - 1
_NOISE_SALT = 0x5EED_DA27
_PERTURB_SALT = 0x0DD_C0FFEE


def mix64(x: int) -> int:
    """splitmix64 finaliser: a fixed, platform-independent integer hash."""
    x = (x + 0x9E3779B97F4A7C15) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    return x ^ (x >> 31)


def _hash(salt: int, seed: int, episode: int, step: int) -> int:
    return mix64(mix64(mix64(seed ^ salt) ^ episode) ^ step)


@dataclass(frozen=True)
class Perturbation:
    """Recovery perturbations of the executed action (the label stays the expert's).

    A perturbation starts at a frame with probability ``prob`` (0: off) and lasts ``steps``
    frames; meanwhile the brake is 0, the throttle is the expert's + ``throttle`` (clipped to
    1) and the steer is the expert's ± ``steer`` (the sign drawn per perturbation). With
    ``brake > 0`` each perturbation is, by a second hash bit, such a push or a hold-back: the
    throttle is 0 and the brake at least ``brake`` (the steer as for a push).
    """

    prob: float = 0.0
    steps: int = 10
    throttle: float = 0.5
    steer: float = 0.0
    brake: float = 0.0

    def __post_init__(self) -> None:
        for name, lo, hi in (("prob", 0.0, 1.0), ("throttle", 0.0, 1.0), ("steer", 0.0, 2.0), ("brake", 0.0, 1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f"perturb.{name} must be a number in [{lo}, {hi}], got {v!r}")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or not 1 <= self.steps <= 100:
            raise ValueError(f"perturb.steps must be an int in [1, 100], got {self.steps!r}")

    @classmethod
    def from_config(cls, node: Any) -> Perturbation:
        """From a mapping (``collect.perturb``), ``None`` (off) or a Perturbation; unknown keys
        are an error naming the allowed ones."""
        if node is None or isinstance(node, Perturbation):
            return node or cls()
        node = dict(node)
        allowed = set(cls.__dataclass_fields__)
        if unknown := set(node) - allowed:
            raise ValueError(f"perturb: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
        return cls(**node)

    @property
    def active(self) -> bool:
        return self.prob > 0

    def to_config(self) -> dict[str, Any] | None:
        """The dataset-config form: ``None`` when off, so datasets from before the option keep
        their config (and can be resumed); ``brake`` only when on, for the same reason."""
        if not self.active:
            return None
        d = asdict(self)
        return d if self.brake else {k: v for k, v in d.items() if k != "brake"}

    def _start(self, seed: int, episode: int, step: int) -> int | None:
        """The hash of the perturbation ``step`` lies in, or None."""
        if not self.active:
            return None
        for start in range(step, max(-1, step - self.steps), -1):
            h = _hash(_PERTURB_SALT, seed, episode, start)
            if (h >> 11) * 2.0**-53 < self.prob:
                return h
        return None

    def _kind(self, seed: int, episode: int, step: int) -> tuple[int, bool]:
        """(steer sign, hold-back?) of the perturbation ``step`` lies in; (0, False) outside one.
        Bit 0 of its hash is the sign, bit 1 a hold-back (only with ``brake > 0``)."""
        h = self._start(seed, episode, step)
        return (0, False) if h is None else (1 if h & 1 else -1, bool(self.brake) and bool(h & 2))

    def sign(self, seed: int, episode: int, step: int) -> int:
        """+1 / −1 when ``step`` of ``episode`` lies in a perturbation (its steer sign), else 0."""
        return self._kind(seed, episode, step)[0]

    def holds_back(self, seed: int, episode: int, step: int) -> bool:
        """Whether ``step`` lies in a hold-back (only with ``brake > 0``: half the perturbations)."""
        return self._kind(seed, episode, step)[1]

    def apply(self, action: Tensor, seed: int, episode: int, step: int) -> Tensor:
        """``action`` (throttle, brake, steer; unclipped) as perturbed at this frame."""
        sign, held = self._kind(seed, episode, step)
        if not sign:
            return action
        if held:
            return torch.stack([action[0] * 0, action[1].clamp(min=self.brake), action[2] + sign * self.steer])
        return action + torch.tensor([self.throttle, -1.0, sign * self.steer], dtype=action.dtype)


class _CollectAction(nn.Module):
    """Executed action = the expert's, perturbed, plus N(0, std²), clipped; the label stays clean."""

    def __init__(self, std: float, seed: int, perturb: Perturbation) -> None:
        super().__init__()
        self.std, self.seed, self.perturb = float(std), int(seed), perturb
        self.register_buffer("low", torch.as_tensor(ACTION_LOW), persistent=False)
        self.register_buffer("high", torch.as_tensor(ACTION_HIGH), persistent=False)

    def forward(self, expert_action: Tensor, episode: Tensor, step: Tensor) -> Tensor:
        lead = expert_action.shape[:-1]
        ep, st = episode.reshape(-1).tolist(), step.reshape(-1).tolist()
        act = expert_action.reshape(-1, 3).clone()
        p = self.perturb
        if p.active:
            for i, (e, s) in enumerate(zip(ep, st, strict=True)):
                act[i] = p.apply(act[i], self.seed, int(e), int(s))
        if self.std > 0:  # one generator per (episode, step): independent of the process
            noise = torch.stack([
                torch.randn(3, generator=torch.Generator().manual_seed(
                    _hash(_NOISE_SALT, self.seed, int(e), int(s)) >> 1))
                for e, s in zip(ep, st, strict=True)
            ])  # fmt: skip
            act = act + self.std * noise.to(act)
        return torch.maximum(torch.minimum(act.reshape(*lead, 3), self.high), self.low)


def make_collect_policy(noise: float = 0.0, seed: int = 0, perturb: Any = None) -> TensorDictModule:
    """The expert policy: ``expert_action`` → ``action``, plus DART noise when ``noise > 0`` and
    recovery perturbations when ``perturb`` (a ``Perturbation`` or its mapping) is active."""
    perturb = Perturbation.from_config(perturb)
    if noise == 0 and not perturb.active:
        from semi_torchrl.envs.expert import make_expert

        return make_expert()
    return TensorDictModule(_CollectAction(noise, seed, perturb),
                            in_keys=["expert_action", "episode", "step_count"], out_keys=["action"])
