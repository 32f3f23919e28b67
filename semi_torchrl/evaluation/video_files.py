"""Video files of a drive: GIF and MP4 encoders, and the logger TorchRL's `VideoRecorder` dumps to.

Why a `Logger` subclass: TorchRL's `VideoRecorder` transform is the frame collector (it sits
on the evaluation env and keeps every ``pixels`` frame it sees: the reset frame, then one
per step), and it hands its frames to ``logger.log_video``. TorchRL's own writers cannot
be that logger here: `CSVLogger`'s mp4 path needs torchcodec, wandb's and TensorBoard's
need moviepy, none of them a dependency. `VideoFileWriter.log_video` encodes with imageio
instead (GIF: its pillow plugin; MP4: the ffmpeg binary bundled by imageio-ffmpeg, the
``[video]`` extra), writes each file atomically, and passes the file on to the run's logger.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.record.loggers import Logger

from semi_torchrl.utils.io import atomic_write
from semi_torchrl.utils.loggers import log_video_file

__all__ = ["VIDEO_FORMATS", "VideoFileWriter", "check_video_formats", "encode_video", "upscale"]

VIDEO_FORMATS = ("gif", "mp4")


def check_video_formats(formats: str | Sequence[str]) -> tuple[str, ...]:
    """``formats`` as a tuple of known formats, and MP4's encoder present; else a one-line
    ValueError (an unknown format lists the valid ones; no imageio-ffmpeg names the extra)."""
    fmts = (formats,) if isinstance(formats, str) else tuple(str(f) for f in formats)
    if not fmts:
        raise ValueError(f"video formats must name at least one of {', '.join(VIDEO_FORMATS)}")
    bad = [f for f in fmts if f not in VIDEO_FORMATS]
    if bad:
        raise ValueError(f"unknown video format {bad[0]!r}; valid formats: {', '.join(VIDEO_FORMATS)}")
    if "mp4" in fmts and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise ValueError("mp4 videos need the imageio-ffmpeg package: pip install semi-torchrl[video]")
    return tuple(dict.fromkeys(fmts))


def upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    """``[T, 3, H, W]`` uint8 → ``[T, H·s, W·s, 3]`` (nearest: the BEV cells stay crisp)."""
    img = np.asarray(frames).transpose(0, 2, 3, 1)
    return np.repeat(np.repeat(img, scale, axis=1), scale, axis=2)


def encode_video(frames: np.ndarray, fmt: str, fps: int) -> bytes:
    """``[T, H, W, 3]`` uint8 frames as the bytes of a ``fmt`` file, one picture per frame.

    MP4: H.264 in yuv420p (what browsers and players read), which needs even sides, so an
    odd side gets one edge row/column (``macro_block_size=1``: imageio would otherwise
    *resize* the frames to a multiple of 16); one frame per picture at ``fps``.
    """
    import imageio.v3 as iio

    if fmt == "gif":
        return iio.imwrite("<bytes>", frames, extension=".gif", duration=1000 / fps, loop=0)
    check_video_formats(fmt)
    pad = ((0, 0), (0, frames.shape[1] % 2), (0, frames.shape[2] % 2), (0, 0))
    frames = np.pad(frames, pad, mode="edge") if any(p[1] for p in pad) else frames
    return iio.imwrite("<bytes>", frames, extension=".mp4", plugin="FFMPEG", fps=fps,
                       codec="libx264", pixelformat="yuv420p", macro_block_size=1, quality=8)


class VideoFileWriter(Logger):
    """The logger a `VideoRecorder` dumps to: ``log_video`` writes ``<stem>.<fmt>`` for each
    format (frames upscaled ×``scale``) and sends one file (the MP4 if any) to ``forward`` (the
    run's logger, `log_video_file`), under the video's name. ``files``: format → path;
    ``num_frames``: the frames of the last video."""

    def __init__(self, stem: str | Path, formats: Sequence[str] = VIDEO_FORMATS, *, fps: int = 5,
                 scale: int = 4, forward: Logger | None = None, step: int = 0) -> None:
        self.stem, self.formats = Path(stem), check_video_formats(formats)
        self.fps, self.scale, self.forward, self.step = int(fps), int(scale), forward, int(step)
        self.files: dict[str, Path] = {}
        self.num_frames = 0
        self.forwarded = False
        super().__init__(exp_name=self.stem.name, log_dir=str(self.stem.parent))

    def _create_experiment(self) -> None:
        return None

    def log_video(self, name: str, video: torch.Tensor, step: int | None = None, **kwargs: Any) -> None:
        """``video``: ``[1, T, C, H, W]`` (or ``[T, C, H, W]``) uint8, as `VideoRecorder.dump` gives."""
        frames = video[0] if video.ndim == 5 else video
        frames = torch.as_tensor(frames).to(torch.uint8).numpy()
        if frames.ndim != 4 or frames.shape[1] != 3:
            raise ValueError(f"video frames must be [T, 3, H, W], got {list(frames.shape)}")
        big = upscale(frames, self.scale)
        fps = int(kwargs.get("fps", self.fps))
        for fmt in self.formats:
            self.files[fmt] = atomic_write(self.stem.with_suffix(f".{fmt}"), encode_video(big, fmt, fps))
        self.num_frames = int(frames.shape[0])
        sent = self.files.get("mp4") or self.files["gif"]
        self.forwarded = log_video_file(self.forward, name, sent, torch.from_numpy(frames)[None],
                                        step=self.step if step is None else step, fps=fps)

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        if self.forward is not None:
            self.forward.log_scalar(name, value, step=step)

    def log_hparams(self, cfg: Any) -> None:
        return None

    def log_histogram(self, name: str, data: Sequence, **kwargs: Any) -> None:
        return None

    def __repr__(self) -> str:
        return f"VideoFileWriter(stem={str(self.stem)!r}, formats={self.formats})"
