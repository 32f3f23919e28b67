"""Looking at a dataset: counts and distributions (``summarize``), a contact sheet of frames, the
check that its float columns hold numbers (``check_finite_columns``, run before training) and the
strength of the confounded suite's brake light as a proxy of the label (``confounder_strength``).

Read-only and built on :func:`~semi_torchrl.data.storage.load_dataset` and the no-copy
:func:`~semi_torchrl.data.sequences.frames_view`, so a 100k-frame dataset is summarised
column by column without loading ``pixels`` (``summarize`` does hash every file once: it
verifies the whole dataset by default). Frames it cannot use (a NaN or inf in a float column,
an unknown town) are counted and named, never silently left out of a histogram.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from semi_torchrl.data.sequences import frames_view
from semi_torchrl.data.storage import DamagedDatasetError, DatasetInfo, load_dataset
from semi_torchrl.data.undersampling import (
    BRAKE_THRESHOLD,
    STEER_THRESHOLD,
    achieved_ratio,
    rare_mask,
)
from semi_torchrl.envs.bev import BRAKE_LIGHT, PALETTE
from semi_torchrl.envs.driving_env import BRAKE_LIGHT_THRESHOLD
from semi_torchrl.utils.io import atomic_write_with

__all__ = ["FLOAT_COLUMNS", "brake_light_frames", "check_finite_columns", "confounder_strength", "contact_sheet",
           "format_confounder", "format_summary", "nonfinite_frames", "summarize"]

# The float columns of the format (pixels are uint8): a NaN in one of them trains to a NaN loss.
FLOAT_COLUMNS = ("action", "speed", "expert_state", "route_heading_error", "route_lateral_offset")
_FIRST = 5  # frame indices an error or a summary names per column


def _frames(path: str | os.PathLike, verify: str = "cheap") -> tuple[TensorDictBase, DatasetInfo]:
    """The committed frames as a no-copy (memmap) view, and the dataset's info."""
    rb, info = load_dataset(path, verify=verify)
    return (frames_view(rb) if info.frames else TensorDict({}, [0])), info


def nonfinite_frames(frames: TensorDictBase, keys: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
    """``{column: frame indices}`` of the frames holding a NaN or inf, for the columns that have any.

    ``keys`` default to the :data:`FLOAT_COLUMNS` the frames hold; a key named explicitly must
    exist. Non-float columns cannot hold either and are skipped.
    """
    if keys is not None and (missing := [k for k in keys if k not in frames.keys()]):
        raise KeyError(f"the frames hold no column {missing}; they hold {sorted(frames.keys())}")
    out = {}
    for k in FLOAT_COLUMNS if keys is None else keys:
        t = frames.get(k) if k in frames.keys() else None
        if t is not None and t.is_floating_point():
            bad = ~torch.isfinite(t.reshape(t.shape[0], -1)).all(1)
            if bad.any():
                out[k] = bad.nonzero().flatten()
    return out


def check_finite_columns(frames: TensorDictBase, keys: Sequence[str] | None = None, *,
                         path: str | os.PathLike | None = None) -> None:
    """Raise a one-line :class:`DamagedDatasetError` (a ``ValueError``) naming each float column
    of ``frames`` that holds a NaN or inf, with its first frame indices; ``path`` (the dataset)
    is named in the message. Training on such frames would stop at a non-finite loss, steps
    later; this says which file holds them before it starts."""
    bad = nonfinite_frames(frames, keys)
    if bad:
        cols = "; ".join(f"{k} at {idx.numel()} frames ({_list(idx)})" for k, idx in bad.items())
        where, fix = (f"dataset {path}", f"delete {path}") if path is not None else ("frames", "delete it")
        raise DamagedDatasetError(f"{where}: NaN or inf in the column {cols}: the recording or its file "
                                  f"(storage/{next(iter(bad))}.memmap) is damaged; re-collect the dataset ({fix})")


def _list(idx: torch.Tensor) -> str:
    head = ", ".join(str(i) for i in idx[:_FIRST].tolist())
    return f"first {head}" + (", ..." if idx.numel() > _FIRST else "")


def summarize(
    path: str | os.PathLike, *, brake_threshold: float = BRAKE_THRESHOLD, steer_threshold: float = STEER_THRESHOLD,
    verify: str = "full",
) -> dict[str, Any]:
    """Counts and distributions of a dataset (reads every column but ``pixels``).

    ``verify`` (default ``"full"``: every block of every file, pixels included) is
    :func:`~semi_torchrl.data.storage.load_dataset`'s. Frames with a NaN or inf in a float
    column or an unknown town are left out of the means and histograms and reported under
    ``unusable_frames`` (count, per column the count and first indices); values outside a
    histogram's range are counted in its ``outside``.
    """
    data, info = _frames(path, verify)
    out: dict[str, Any] = {
        "path": str(info.path), "frames": info.frames, "episodes": info.episodes, "complete": info.complete,
        "target_frames": info.config["frames"], "towns": list(info.towns), "seed": info.seed,
        "noise": info.config["noise"],
    }  # fmt: skip
    if not info.frames:
        return out
    bad = nonfinite_frames(data)
    town = data.get("town").clone()
    if (unknown := ((town < 0) | (town >= len(info.towns))).nonzero().flatten()).numel():
        bad["town"] = unknown
    ok = torch.ones(info.frames, dtype=torch.bool)
    for idx in bad.values():
        ok[idx] = False
    out["unusable_frames"] = {"frames": int((~ok).sum()),
                              "columns": {k: {"frames": idx.numel(), "first": idx[:_FIRST].tolist()}
                                          for k, idx in bad.items()}}  # fmt: skip
    action = data.get("action").clone()[ok]
    last = data.get("done").reshape(-1).clone()
    coll = data.get("collision").reshape(-1).clone()
    out["frames_per_town"] = {t: int((town == i).sum()) for i, t in enumerate(info.towns)}
    out["collision_frames"] = int(coll.sum())
    out["collision_episodes"] = int((coll & last).sum())
    out["collision_rate"] = out["collision_episodes"] / info.episodes
    out["mean_episode_length"] = info.frames / info.episodes
    out["mean_speed"] = float(data.get("speed").float()[ok].mean())
    out["mean_abs_lateral_offset"] = float(data.get("route_lateral_offset")[ok].abs().mean())
    hists = {}
    for j, (name, lo) in enumerate((("throttle", 0.0), ("brake", 0.0), ("steer", -1.0))):
        bins = 10 if lo == 0 else 20
        edges = torch.linspace(lo, 1.0, bins + 1)
        counts = torch.histc(action[:, j], bins, lo, 1.0).long()  # histc drops values outside [lo, 1]
        hists[name] = {"edges": [round(float(e), 4) for e in edges], "counts": counts.tolist(),
                       "outside": int(action.shape[0] - counts.sum())}  # fmt: skip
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
            outside = f", {h['outside']} outside the range" if h.get("outside") else ""
            lines.append(f"  {name:8s} [{h['edges'][0]:g}, {h['edges'][-1]:g}] counts {h['counts']}{outside}")
        u = s.get("unusable_frames") or {}
        if u.get("frames"):
            cols = "; ".join(f"{k} at {c['frames']} frames (first {', '.join(map(str, c['first']))})"
                             for k, c in u["columns"].items())
            lines.append(f"  UNUSABLE: {u['frames']} frames left out of the means and histograms, NaN/inf "
                         f"or an unknown town in {cols}")
        if s.get("confounder"):
            lines += format_confounder(s["confounder"])
    return "\n".join(lines)


LIGHT_CHUNK = 2048  # frames of pixels read at once (24 MiB of 64x64 frames)


def brake_light_frames(pixels: torch.Tensor | np.ndarray, *, chunk: int = LIGHT_CHUNK) -> np.ndarray:
    """Per frame of uint8 ``pixels`` ``[N, 3, H, W]``: is the confounded suite's brake light on?

    The light is drawn last, in a colour nothing else has (``PALETTE[BRAKE_LIGHT]``,
    ``semi_torchrl/envs/bev.py``), so a frame shows it iff one of its pixels has that colour.
    Read ``chunk`` frames at a time (a memmap column is never loaded whole)."""
    if pixels.ndim != 4 or pixels.shape[1] != 3:
        raise ValueError(f"pixels must be [N, 3, H, W], got shape {tuple(pixels.shape)}")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive int, got {chunk!r}")
    r, g, b = (int(c) for c in PALETTE[BRAKE_LIGHT])
    out = np.zeros(pixels.shape[0], dtype=bool)
    for i in range(0, pixels.shape[0], chunk):
        px = pixels[i:i + chunk]
        px = np.asarray(px.numpy() if isinstance(px, torch.Tensor) else px)
        out[i:i + chunk] = ((px[:, 0] == r) & (px[:, 1] == g) & (px[:, 2] == b)).any(axis=(1, 2))
    return out


def _share(mask: np.ndarray, of: np.ndarray | None = None) -> float | None:
    """``mean(mask[of])``, None where ``of`` selects nothing."""
    m = mask if of is None else mask[of]
    return float(m.mean()) if m.size else None


def _mean(x: np.ndarray, where: np.ndarray) -> float | None:
    return float(x[where].mean()) if where.any() else None


def confounder_strength(
    data: str | os.PathLike | Any, *, brake_threshold: float = BRAKE_THRESHOLD, verify: str = "cheap",
    chunk: int = LIGHT_CHUNK,
) -> dict[str, Any]:
    """How well the brake light drawn in a dataset's frames predicts its brake label.

    ``data``: a dataset directory (opened with ``load_dataset(verify=verify)``), its replay
    buffer or a TensorDict of frames with ``pixels``, ``action`` (the label: throttle, brake,
    steer), ``episode`` and ``step``. The light is read from the stored pixels
    (:func:`brake_light_frames`); "brake" is ``label brake > brake_threshold``. Returns:

    * ``lit_share``, ``brake_share``: the frames lit; the frames braking;
    * ``auc``: the light's ROC AUC for "brake" (a binary score, ties count 1/2:
      ``(1 + P(lit | brake) − P(lit | no brake)) / 2``; 0.5 is no information; None when every
      frame or none brakes), with ``lit_given_brake`` and ``lit_given_no_brake``;
    * ``brake_when_lit``, ``brake_when_dark``: the mean label brake on lit / dark frames;
    * ``brake_given_prev_brake``, ``brake_given_prev_no_brake``: P(brake at t | brake or not at
      t−1) within episodes (how much the label copies itself: what a copycat exploits);
    * ``light_follows_previous_label``: the share of frames whose light equals "previous label
      brake > BRAKE_LIGHT_THRESHOLD" (off on an episode's first frame): 1.0 for a collection
      with ``light_source="expert"``, less where DART noise lit it (``"action"``), and 1 −
      ``lit_share`` at most for clean data.

    Cheap: one vectorised pass over the pixels in chunks of ``chunk`` frames (a 12k-frame
    64x64 dataset takes well under a second once its files are in the page cache).
    """
    if isinstance(brake_threshold, bool) or not isinstance(brake_threshold, (int, float)) \
            or not 0.0 <= float(brake_threshold) <= 1.0:
        raise ValueError(f"brake_threshold must be a number in [0, 1] (a brake label's range), got {brake_threshold!r}")
    if isinstance(data, (str, os.PathLike)):
        frames, info = _frames(data, verify)
        if not info.frames:
            raise ValueError(f"{data} holds no frames yet: no confounder to measure")
    else:
        frames = frames_view(data)
    if missing := [k for k in ("pixels", "action", "episode", "step") if k not in frames.keys()]:
        raise KeyError(f"confounder_strength needs the columns {missing}; the frames hold {sorted(frames.keys())}")
    n = frames.shape[0]
    if not n:
        raise ValueError("no frames: no confounder to measure")
    lit = brake_light_frames(frames.get("pixels"), chunk=chunk)
    brake = frames.get("action")[:, 1].numpy().astype(np.float64)
    episode, step = frames.get("episode").reshape(-1).numpy(), frames.get("step").reshape(-1).numpy()
    pos = brake > brake_threshold
    tpr, fpr = _share(lit, pos), _share(lit, ~pos)
    # frame t-1 of the same episode stored just before frame t (the storage's layout)
    cont = np.zeros(n, dtype=bool)
    cont[1:] = (episode[1:] == episode[:-1]) & (step[1:] == step[:-1] + 1)
    prev_pos = np.zeros(n, dtype=bool)
    prev_pos[1:] = pos[:-1]
    expected = np.zeros(n, dtype=bool)  # the light the previous label commands; off at step 0
    expected[1:] = brake[:-1] > BRAKE_LIGHT_THRESHOLD
    expected &= cont
    known = cont | (step == 0)
    return {
        "frames": int(n), "brake_threshold": float(brake_threshold),
        "lit_share": float(lit.mean()), "brake_share": float(pos.mean()),
        "auc": None if tpr is None or fpr is None else 0.5 * (1.0 + tpr - fpr),
        "lit_given_brake": tpr, "lit_given_no_brake": fpr,
        "brake_when_lit": _mean(brake, lit), "brake_when_dark": _mean(brake, ~lit),
        "brake_given_prev_brake": _share(pos, cont & prev_pos),
        "brake_given_prev_no_brake": _share(pos, cont & ~prev_pos),
        "light_follows_previous_label": _share(lit == expected, known),
    }  # fmt: skip


def format_confounder(c: dict[str, Any]) -> list[str]:
    """Human-readable lines of :func:`confounder_strength`'s dict."""
    def f(x: float | None, spec: str = ".3f") -> str:
        return "–" if x is None else format(x, spec)

    t, follows = c["brake_threshold"], c["light_follows_previous_label"]
    return [
        f"  brake light: lit on {100 * c['lit_share']:.1f} % of frames; brake > {t:g} on "
        f"{100 * c['brake_share']:.1f} %; AUC of the light for brake > {t:g}: {f(c['auc'])} "
        f"(P(lit | brake) {f(c['lit_given_brake'])}, P(lit | no brake) {f(c['lit_given_no_brake'])})",
        f"  label brake when lit {f(c['brake_when_lit'])}, dark {f(c['brake_when_dark'])}; "
        f"P(brake | brake before) {f(c['brake_given_prev_brake'])}, P(brake | none before) "
        f"{f(c['brake_given_prev_no_brake'])}; light = previous label's on "
        f"{f(None if follows is None else 100 * follows, '.1f')} % of frames",
    ]


def contact_sheet(path: str | os.PathLike, png_path: str | os.PathLike, n: int = 16, seed: int = 0,
                  *, verify: str = "cheap") -> Path:
    """A PNG grid of ``n`` random BEV frames, titled with episode, step and expert action
    (``verify``: :func:`~semi_torchrl.data.storage.load_dataset`'s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data, info = _frames(path, verify)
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
