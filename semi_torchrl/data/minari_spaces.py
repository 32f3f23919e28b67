"""The Minari spaces of the project's frames, and the check that a Minari dataset's are those.

Why apart from ``minari_io``: the spaces are the contract between the two formats (what the
policy reads: the BEV ``pixels`` channels first and ``speed``; the optional route errors and
expert state; the env's ``[throttle, brake, steer]`` action), stated once for the export and
checked on import, with the mismatch named key by key. Bounds as the env declares them
(``DrivingEnv.observation_space``), in float32 so the spaces compare equal after a round trip.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from semi_torchrl.envs.action import ACTION_HIGH, ACTION_LOW
from semi_torchrl.envs.driving_env import MAX_SPEED
from semi_torchrl.envs.expert import EXPERT_STATE_DIM

__all__ = ["OBSERVATION_KEYS", "action_space", "check_spaces", "observation_space"]

# Observation keys: the BEV and speed are required (what the policy reads), the rest optional.
OBSERVATION_KEYS = ("pixels", "speed", "route_heading_error", "route_lateral_offset", "expert_state")
_REQUIRED = ("pixels", "speed")
_FLOAT_BOUNDS = {"speed": (0.0, MAX_SPEED, 1), "route_heading_error": (-np.pi, np.pi, 1),
                 "route_lateral_offset": (-np.inf, np.inf, 1), "expert_state": (-np.inf, np.inf, EXPERT_STATE_DIM)}


def observation_space(bev_size: int, *, expert_state: bool = True) -> spaces.Dict:
    """The Minari observation space of the project's frames (``bev_size``-px BEV)."""
    obs: dict[str, spaces.Space] = {"pixels": spaces.Box(0, 255, (3, bev_size, bev_size), np.uint8)}
    for key, (low, high, dim) in _FLOAT_BOUNDS.items():
        if key != "expert_state" or expert_state:
            obs[key] = spaces.Box(np.float32(low), np.float32(high), (dim,), np.float32)
    return spaces.Dict(obs)


def action_space() -> spaces.Box:
    """The env's action space, ``[throttle, brake, steer]`` (``envs/action.py``)."""
    return spaces.Box(ACTION_LOW, ACTION_HIGH, (3,), np.float32)


def _describe(space: Any) -> str:
    """A space in a few words, for errors (a Box's bounds would fill lines)."""
    if isinstance(space, spaces.Box):
        return f"Box(shape={tuple(space.shape)}, dtype={space.dtype})"
    return type(space).__name__ if isinstance(space, spaces.Space) else repr(space)


def check_spaces(obs_space: Any, act_space: Any) -> list[str]:
    """The observation keys of a Minari dataset the project can read; a one-line ValueError
    naming the first mismatch (which key, expected against got) otherwise.

    Required: ``pixels`` (uint8 ``[3, H, W]``, square, 0..255) and ``speed`` (one float), and
    the env's action space; the optional keys of :data:`OBSERVATION_KEYS` must have their shape
    when present. Other keys are not the project's: they are left out (the caller warns).
    """
    if not isinstance(obs_space, spaces.Dict):
        raise ValueError(f"observation space: expected a Dict with keys {list(_REQUIRED)}, got {_describe(obs_space)}")
    for key in _REQUIRED:
        if key not in obs_space.spaces:
            raise ValueError(f"observation space: no {key!r} key (expected {list(_REQUIRED)} at least), "
                             f"got keys {sorted(obs_space.spaces)}")
    px = obs_space["pixels"]
    ok = (isinstance(px, spaces.Box) and px.dtype == np.uint8 and len(px.shape) == 3 and px.shape[0] == 3
          and px.shape[1] == px.shape[2] and np.all(px.low == 0) and np.all(px.high == 255))
    if not ok:
        raise ValueError(f"observation 'pixels': expected Box(0, 255, shape=(3, H, H), dtype=uint8) (the BEV, "
                         f"channels first), got {_describe(px)}")
    keys = [k for k in OBSERVATION_KEYS if k in obs_space.spaces]
    for key in keys[1:]:
        sp, dim = obs_space[key], _FLOAT_BOUNDS[key][2]
        if not (isinstance(sp, spaces.Box) and sp.shape == (dim,) and np.issubdtype(sp.dtype, np.floating)):
            raise ValueError(f"observation {key!r}: expected Box(shape=({dim},), dtype=float32), got {_describe(sp)}")
    want = action_space()
    ok = (isinstance(act_space, spaces.Box) and act_space.shape == want.shape
          and np.issubdtype(act_space.dtype, np.floating)
          and np.allclose(act_space.low, want.low) and np.allclose(act_space.high, want.high))
    if not ok:
        got = _describe(act_space) + (f" low {act_space.low.tolist()} high {act_space.high.tolist()}"
                                      if isinstance(act_space, spaces.Box) else "")
        raise ValueError(f"action space: expected Box(low {want.low.tolist()}, high {want.high.tolist()}, shape=(3,), "
                         f"dtype=float32) ([throttle, brake, steer]), got {got}")
    return keys
