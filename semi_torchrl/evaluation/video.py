"""Videos of closed-loop drives (GIF and/or MP4): the policy's own BEV, one route, for the report.

Kept apart from ``rollout`` (the metrics path) because it is a diagnostic: it renders,
upscales and encodes frames, and a failure here never costs a result. The frames are
collected by TorchRL's `VideoRecorder` on the evaluation env and written by
``video_files.VideoFileWriter`` (why that writer: see its module), which also hands the
video to the run's logger (wandb, mlflow, ...) when one is given.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record import VideoRecorder
from torchrl.record.loggers import Logger

from semi_torchrl.envs.driving_env import DEFAULT_POLICY_FREQUENCY
from semi_torchrl.envs.towns import get_town
from semi_torchrl.evaluation.rollout import (
    DEFAULT_N_S,
    _eval_mode,
    _is_sequence,
    _resolve_n_s,
    make_eval_env,
    prepare_policy,
)
from semi_torchrl.evaluation.video_files import VIDEO_FORMATS, VideoFileWriter, check_video_formats
from semi_torchrl.modules.vqvae import VQVAE

__all__ = ["VIDEO_FORMATS", "record_video", "record_videos"]


def record_video(policy: Any, town: str, seed: int, path: str | os.PathLike, **kwargs: Any) -> Path:
    """One video of route ``seed`` at ``path`` (its suffix, .gif or .mp4, is the format);
    `record_videos` with that one format and the same keyword arguments."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in VIDEO_FORMATS:
        raise ValueError(f"video path must end in .gif or .mp4, got {path.name}")
    if "formats" in kwargs:
        raise TypeError("record_video takes its format from the path's suffix; formats= is record_videos'")
    return record_videos(policy, town, seed, path.with_suffix(""), formats=(fmt,), **kwargs)[fmt].rename(path)


def record_videos(
    policy: Any,
    town: str,
    seed: int,
    stem: str | os.PathLike,
    *,
    method: str,
    formats: str | Sequence[str] = VIDEO_FORMATS,
    logger: Logger | None = None,
    tag: str | None = None,
    step: int = 0,
    vqvae: VQVAE | None = None,
    max_steps: int | None = None,
    fps: int | None = None,
    scale: int = 4,
    n_s: int | None = None,
    env_options: dict | None = None,
) -> dict[str, Path]:
    """Roll the policy out on route ``seed`` and save its BEV frames as ``<stem>.<fmt>`` for
    each of ``formats`` (format → path); with a ``logger``, the video (the MP4 if written)
    also goes to it as ``tag`` (default ``video/<method>_<town>``).

    The frames are the route's own, in order: the reset frame and the frame after each
    action, as `VideoRecorder` sees them (``skip=1``: every frame), upscaled ×``scale``, played
    at ``fps`` (None: the env's control rate, ``policy_frequency``, so the video runs in real
    time at 5 Hz and at 10 Hz alike).
    Formats are checked before the drive (an MP4 without imageio-ffmpeg is a one-line
    ValueError naming the ``[video]`` extra). Policy errors propagate (a video is a
    diagnostic, not a metric).
    """
    fmts = check_video_formats(formats)
    stem = Path(stem)
    cap = max_steps if max_steps is not None else get_town(town).max_steps
    k_ns = _resolve_n_s(policy, method, n_s) if _is_sequence(method) else DEFAULT_N_S
    if fps is None:
        fps = int((env_options or {}).get("policy_frequency", DEFAULT_POLICY_FREQUENCY))
    writer = VideoFileWriter(stem, fmts, fps=fps, scale=scale, forward=logger, step=step)
    recorder = VideoRecorder(writer, tag or f"video/{method}_{town}", in_keys=["pixels"], skip=1,
                             make_grid=False)
    env = make_eval_env(town, seed, method=method, vqvae=vqvae, n_s=k_ns, max_steps=cap,
                        **(env_options or {}))
    try:
        actor = prepare_policy(policy, method, env)
        env.append_transform(recorder)
        with _eval_mode(policy), torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            env.rollout(cap, actor, break_when_any_done=True)
    finally:
        env.close()
    recorder.dump(step=step)
    return dict(writer.files)
