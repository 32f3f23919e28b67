"""Training labels with one arbitrary part made canonical: the brake of a car at a standstill.

A stopped car stays stopped with no pedal at all (the kinematic model does not roll and the
driving resistance is zero at 0 m/s), so at a standstill every brake value from 0 to 1 gives
the same next state. The expert's brake there is whatever its planner's acceleration happens
to be (IDM behind a stopped car, a yield at the line), and it is 45 to 60 % of the braking
frames in the training town (DART noise 0.1, 8 episodes: 250 of 485 frames with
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

``smooth_pedals`` (option ``data.pedal_horizon``, off at 1) replaces the throttle and brake
labels of frame t by their mean over frames t … t+k−1 of the same episode (fewer at its end);
the steer label is kept. Why: the expert's hard brakes while moving last about two frames
(benchmarks/results/brake_diagnosis.md), a spike whose exact frame no net predicts from the image,
so MSE learns a brake near 0 everywhere (held-out R² ≈ 0.2; docs/DESIGN.md, "Label and data
options"). The mean of the next second is what the scene ahead shows (a curve, a junction, a
closing car) and starts earlier, so a policy that learns it brakes sooner and more gently. It is
not the paper's label (the paper regresses each frame's action), hence an option; the steer stays
per frame because an early steer cuts the junction turns the policies already crash in. Measured
(docs/DESIGN.md, "Label and data options"): k = 5 drove faster and collided more, on the same
speed–collision line as every variant before it, so it stays off.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

__all__ = ["STANDSTILL_SPEED", "STANDSTILL_BRAKE", "check_label_options", "release_standstill_brake",
           "smooth_pedals", "with_labels"]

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


def _check_pedal_horizon(pedal_horizon: int) -> None:
    if isinstance(pedal_horizon, bool) or not isinstance(pedal_horizon, int) or pedal_horizon < 1:
        raise ValueError(f"pedal_horizon must be an int >= 1 (1: the recorded labels), got {pedal_horizon!r}")


def smooth_pedals(action: Tensor, episode: Tensor, step: Tensor, horizon: int) -> Tensor:
    """A copy of ``action [N, 3]`` whose throttle and brake at each frame are their mean over
    that frame and the next ``horizon − 1`` frames of its episode (``episode``, ``step`` ``[N]``
    place the rows; any row order). ``horizon`` 1 returns an unchanged copy."""
    _check_pedal_horizon(horizon)
    action = torch.as_tensor(action)
    episode, step = torch.as_tensor(episode).reshape(-1), torch.as_tensor(step).reshape(-1)
    n = action.shape[0]
    if action.ndim != 2 or action.shape[-1] != 3 or episode.numel() != n or step.numel() != n:
        raise ValueError(f"action must be [N, 3] with episode and step [N], got {tuple(action.shape)}, "
                         f"{tuple(episode.shape)} and {tuple(step.shape)}")
    out = action.clone()
    if horizon == 1 or n == 0:
        return out
    order = torch.from_numpy(np.lexsort((step.numpy(), episode.numpy())))
    ep = episode[order]
    pedals = action[order, :2].double()
    cs = torch.cat([torch.zeros(1, 2, dtype=torch.float64), pedals.cumsum(0)])
    idx = torch.arange(n)
    # the first row after each row's episode: its episode's end
    new_ep = torch.cat([ep[1:] != ep[:-1], torch.tensor([True])])
    ends = torch.nonzero(new_ep).reshape(-1) + 1
    ep_end = ends[torch.searchsorted(ends, idx, right=True)]
    stop = torch.minimum(idx + horizon, ep_end)
    mean = (cs[stop] - cs[idx]) / (stop - idx).unsqueeze(-1).double()
    out[order, :2] = mean.to(out.dtype)
    return out


def check_label_options(standstill_brake: str = "keep", pedal_horizon: int = 1) -> None:
    """A ValueError naming a bad label option and what is allowed (the main job checks these
    before any stage runs)."""
    if standstill_brake not in STANDSTILL_BRAKE:
        raise ValueError(f"standstill_brake must be one of {STANDSTILL_BRAKE}, got {standstill_brake!r}")
    _check_pedal_horizon(pedal_horizon)


def with_labels(frames: TensorDictBase, standstill_brake: str = "keep",
                pedal_horizon: int = 1) -> TensorDictBase:
    """``frames`` (any row-per-frame TensorDict with ``action`` and ``speed``; ``episode`` and
    ``step`` too when ``pedal_horizon`` > 1) with its labels as the policy trains on them: the
    standstill brake first, then the pedal smoothing. The defaults return ``frames`` itself;
    otherwise a new TensorDict sharing every other tensor (a memmap stays a memmap, nothing is
    written)."""
    check_label_options(standstill_brake, pedal_horizon)
    if standstill_brake == "keep" and pedal_horizon == 1:
        return frames
    cols = {k: frames.get(k) for k in frames.keys()}
    if standstill_brake == "release":
        cols["action"] = release_standstill_brake(cols["action"], frames.get("speed"))
    if pedal_horizon > 1:
        cols["action"] = smooth_pedals(cols["action"], frames.get("episode"), frames.get("step"),
                                       pedal_horizon)
    return TensorDict(cols, batch_size=frames.batch_size)
