"""Looking at a dataset: counts and distributions (``summarize``), and a contact sheet of frames.

Read-only and built on :func:`~semi_torchrl.data.storage.load_dataset` and the no-copy
:func:`~semi_torchrl.data.sequences.frames_view`, so a 100k-frame dataset is summarised
column by column without loading ``pixels``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from semi_torchrl.data.sequences import frames_view
from semi_torchrl.data.storage import DatasetInfo, load_dataset
from semi_torchrl.data.undersampling import (
    BRAKE_THRESHOLD,
    STEER_THRESHOLD,
    achieved_ratio,
    rare_mask,
)
from semi_torchrl.utils.io import atomic_write_with

__all__ = ["contact_sheet", "format_summary", "summarize"]


def _frames(path: str | os.PathLike) -> tuple[TensorDictBase, DatasetInfo]:
    """The committed frames as a no-copy (memmap) view, and the dataset's info."""
    rb, info = load_dataset(path)
    return (frames_view(rb) if info.frames else TensorDict({}, [0])), info


def summarize(
    path: str | os.PathLike, *, brake_threshold: float = BRAKE_THRESHOLD, steer_threshold: float = STEER_THRESHOLD
) -> dict[str, Any]:
    """Counts and distributions of a dataset (reads every column but ``pixels``)."""
    data, info = _frames(path)
    out: dict[str, Any] = {
        "path": str(info.path), "frames": info.frames, "episodes": info.episodes, "complete": info.complete,
        "target_frames": info.config["frames"], "towns": list(info.towns), "seed": info.seed,
        "noise": info.config["noise"],
    }  # fmt: skip
    if not info.frames:
        return out
    action = data.get("action").clone()
    town = data.get("town").clone()
    last = data.get("done").reshape(-1).clone()
    coll = data.get("collision").reshape(-1).clone()
    out["frames_per_town"] = {t: int((town == i).sum()) for i, t in enumerate(info.towns)}
    out["collision_frames"] = int(coll.sum())
    out["collision_episodes"] = int((coll & last).sum())
    out["collision_rate"] = out["collision_episodes"] / info.episodes
    out["mean_episode_length"] = info.frames / info.episodes
    out["mean_speed"] = float(data.get("speed").float().mean())
    out["mean_abs_lateral_offset"] = float(data.get("route_lateral_offset").abs().mean())
    hists = {}
    for j, (name, lo) in enumerate((("throttle", 0.0), ("brake", 0.0), ("steer", -1.0))):
        bins = 10 if lo == 0 else 20
        edges = torch.linspace(lo, 1.0, bins + 1)
        hists[name] = {"edges": [round(float(e), 4) for e in edges],
                       "counts": torch.histc(action[:, j], bins, lo, 1.0).long().tolist()}  # fmt: skip
    out["action_histograms"] = hists
    rare = rare_mask(action, brake_threshold=brake_threshold, steer_threshold=steer_threshold)
    out["rare"] = {
        "brake_threshold": brake_threshold, "steer_threshold": steer_threshold,
        "rare_frames": int(rare.sum()), "rare_fraction": float(rare.float().mean()),
        "abundant_per_rare": achieved_ratio(action, brake_threshold=brake_threshold, steer_threshold=steer_threshold),
    }  # fmt: skip
    return out


def format_summary(s: dict[str, Any]) -> str:
    """A few human-readable lines of :func:`summarize`'s dict."""
    lines = [f"{s['path']}: {s['frames']} frames ({s['target_frames']} asked), {s['episodes']} episodes, "
             f"towns {s['towns']}, seed {s['seed']}, noise {s['noise']}" + ("" if s["complete"] else " [INCOMPLETE]")]  # fmt: skip
    if s["frames"]:
        r = s["rare"]
        lines += [
            f"  frames per town: {s['frames_per_town']}; mean episode {s['mean_episode_length']:.1f} frames",
            f"  expert collisions: {s['collision_episodes']}/{s['episodes']} episodes "
            f"({100 * s['collision_rate']:.1f} %), {s['collision_frames']} collision frames",
            f"  mean speed {s['mean_speed']:.2f} m/s, mean |lateral offset| {s['mean_abs_lateral_offset']:.2f} m",
            f"  rare frames (brake > {r['brake_threshold']} or |steer| > {r['steer_threshold']}): "
            f"{r['rare_frames']} ({100 * r['rare_fraction']:.1f} %), rare : abundant = 1 : {r['abundant_per_rare']:.2f}",
        ]
        for name, h in s["action_histograms"].items():
            lines.append(f"  {name:8s} [{h['edges'][0]:g}, {h['edges'][-1]:g}] counts {h['counts']}")
    return "\n".join(lines)


def contact_sheet(path: str | os.PathLike, png_path: str | os.PathLike, n: int = 16, seed: int = 0) -> Path:
    """A PNG grid of ``n`` random BEV frames, titled with episode, step and expert action."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data, info = _frames(path)
    if not info.frames:
        raise ValueError(f"{path} holds no frames yet: nothing to draw")
    n = min(int(n), info.frames)
    rows = torch.randperm(info.frames, generator=torch.Generator().manual_seed(seed))[:n].sort().values
    cols = math.ceil(math.sqrt(n))
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(2.0 * cols, 2.3 * math.ceil(n / cols)), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, r in zip(axes.flat, rows.tolist(), strict=False):
        f = data[r]
        ax.imshow(f.get("pixels").permute(1, 2, 0).numpy(), interpolation="nearest")
        t, b, s = f.get("action").tolist()
        ax.set_title(f"ep {int(f.get('episode'))} t {int(f.get('step'))}\nT{t:.2f} B{b:.2f} S{s:+.2f}", fontsize=7)
    fig.suptitle(f"{info.path.name}: {n} of {info.frames} frames", fontsize=9)
    fig.tight_layout()
    try:
        return atomic_write_with(png_path, lambda f: fig.savefig(f, format="png", dpi=100))
    finally:
        plt.close(fig)
