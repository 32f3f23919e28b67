"""Training labels with one arbitrary part made canonical: the brake of a car at a standstill.

A stopped car stays stopped with no pedal at all (the kinematic model does not roll and the
driving resistance is zero at 0 m/s), so at a standstill every brake value from 0 to 1 gives
the same next state. The expert's brake there is whatever its planner's acceleration happens
to be (IDM behind a stopped car, a yield at the line), and it is 45 to 60 % of the braking
frames in the training town (session 7, DART noise 0.1, 8 episodes: 250 of 485 frames with
brake > 0.05 are at a standstill). A net can predict those from the speed input alone, and it
did: open loop along the expert's drive, the main job's SEMI policy braked 0.14 at a
standstill (expert 0.12) and 0.00 whenever the car moved, even where the expert braked 0.47
to 0.88 for a leader, accelerating (+0.39 m/s²) where the expert decelerated (−3.76 m/s²).

``release_standstill_brake`` sets the brake label to 0 where the recorded speed is below
``STANDSTILL_SPEED`` and the throttle label is 0 (throttle and brake are never both on in the
expert's labels, so this is every standstill frame that brakes). The car's next state is the
same to within a couple of centimetres (0.1 m/s for 0.2 s), so nothing the policy is judged on
changes, and "slow ⇒ brake" stops being a shortcut: a braking label then always means
decelerating a moving car, which only the image can explain. The dataset on disk is never
changed; the relabelled action is a new tensor.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

__all__ = ["STANDSTILL_SPEED", "STANDSTILL_BRAKE", "release_standstill_brake", "with_labels"]

STANDSTILL_SPEED = 0.1  # m/s: below it a released brake moves the car < 2 cm in a 0.2 s step
STANDSTILL_BRAKE = ("keep", "release")  # keep: the expert's labels as recorded


def release_standstill_brake(action: Tensor, speed: Tensor, threshold: float = STANDSTILL_SPEED) -> Tensor:
    """A copy of ``action [N, 3]`` with brake 0 where ``speed [N] or [N, 1]`` < ``threshold``
    and the throttle label is 0."""
    action = torch.as_tensor(action)
    speed = torch.as_tensor(speed).reshape(-1)
    if action.ndim != 2 or action.shape[-1] != 3 or speed.numel() != action.shape[0]:
        raise ValueError(f"action must be [N, 3] and speed [N] or [N, 1], got {tuple(action.shape)} "
                         f"and {tuple(speed.shape)}")
    out = action.clone()
    out[(speed < threshold) & (action[:, 0] <= 0.0), 1] = 0.0
    return out


def with_labels(frames: TensorDictBase, standstill_brake: str = "keep") -> TensorDictBase:
    """``frames`` (any row-per-frame TensorDict with ``action`` and ``speed``) with its labels
    as the policy trains on them. ``"keep"`` returns ``frames`` itself; ``"release"`` returns a
    new TensorDict sharing every other tensor (a memmap stays a memmap, nothing is written)."""
    if standstill_brake not in STANDSTILL_BRAKE:
        raise ValueError(f"standstill_brake must be one of {STANDSTILL_BRAKE}, got {standstill_brake!r}")
    if standstill_brake == "keep":
        return frames
    cols = {k: frames.get(k) for k in frames.keys()}
    cols["action"] = release_standstill_brake(frames.get("action"), frames.get("speed"))
    return TensorDict(cols, batch_size=frames.batch_size)
