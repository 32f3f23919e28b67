"""GIFs of closed-loop drives: the policy's own BEV, one route, for the report.

Kept apart from ``rollout`` (the metrics path) because it is a diagnostic: it renders,
upscales and encodes frames, and a failure here never costs a result.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from semi_torchrl.envs.towns import get_town
from semi_torchrl.evaluation.rollout import (
    DEFAULT_N_S,
    _eval_mode,
    _is_sequence,
    _resolve_n_s,
    make_eval_env,
    prepare_policy,
)
from semi_torchrl.modules.vqvae import VQVAE

__all__ = ["record_video"]


def _upscale(frame: np.ndarray, scale: int) -> np.ndarray:
    """``[3, H, W]`` uint8 → ``[H·s, W·s, 3]`` (nearest: the BEV cells stay crisp)."""
    img = np.asarray(frame).transpose(1, 2, 0)
    return np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)


def record_video(
    policy: Any,
    town: str,
    seed: int,
    path: str | os.PathLike,
    *,
    method: str,
    vqvae: VQVAE | None = None,
    max_steps: int | None = None,
    fps: int = 5,
    scale: int = 4,
    n_s: int | None = None,
    env_options: dict | None = None,
) -> Path:
    """Roll the policy out on route ``seed`` and save its BEV frames as a GIF.

    GIF via imageio's pillow plugin (no ffmpeg here; ``.mp4`` needs imageio-ffmpeg). The
    frames are the observation before each action plus the last one, upscaled ×``scale``.
    Policy errors propagate (a video is a diagnostic, not a metric).
    """
    import imageio.v3 as iio

    path = Path(path)
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"video path must end in .gif or .mp4, got {path.name}")
    cap = max_steps if max_steps is not None else get_town(town).max_steps
    k_ns = _resolve_n_s(policy, method, n_s) if _is_sequence(method) else DEFAULT_N_S
    env = make_eval_env(town, seed, method=method, vqvae=vqvae, n_s=k_ns, max_steps=cap,
                        **(env_options or {}))
    try:
        actor = prepare_policy(policy, method, env)
        with _eval_mode(policy), torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.rollout(cap, actor, break_when_any_done=True)
    finally:
        env.close()
    pix = torch.cat([td["pixels"], td["next", "pixels"][-1:]]).numpy()
    frames = np.stack([_upscale(f, scale) for f in pix])
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, frames, duration=1000 / fps, loop=0)
    else:
        iio.imwrite(path, frames, fps=fps)
    return path
