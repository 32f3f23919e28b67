"""Building blocks of the recipes: dataset → VQ-VAE → cached latents → BC policy (+ figures).

Why here and not in the recipes: ``recipes/train_vqvae.py``, ``recipes/train_policy.py`` and
the main job ``recipes/semi_bc.py`` do the same steps with different presets, so the steps
live in the library once and the recipes only parse a config and call them.

The episode split and the undersampled end frames are ``semi_torchrl.data.splits``; the
latent cache is ``semi_torchrl.trainers.latents``; the figures ``semi_torchrl.evaluation.figures``.
Errors a user can fix (a bad path, a missing checkpoint, a bad value) are ``ConfigError``.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from semi_torchrl import data as ds
from semi_torchrl.data.labels import with_labels
from semi_torchrl.data.sequences import SequenceSampler, frames_view
from semi_torchrl.data.splits import Split, end_frames, ratio_summary, split_episodes
from semi_torchrl.evaluation.figures import (
    save_masked_reconstructions,
    save_reconstructions,
    save_saliency_overlay,
)
from semi_torchrl.methods import METHODS, get_method
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig
from semi_torchrl.trainers import (
    PolicyTrainConfig,
    VQTrainConfig,
    load_policy,
    load_vqvae,
    train_policy,
    train_vqvae,
)
from semi_torchrl.trainers.checkpoint import CheckpointError, load_checkpoint
from semi_torchrl.trainers.latents import encode_cached
from semi_torchrl.trainers.monitor import val_summary
from semi_torchrl.trainers.vqvae import class_shares
from semi_torchrl.utils.config import ConfigError, require_file, to_dataclass, to_plain

__all__ = [
    "require",
    "open_dataset",
    "make_sampler",
    "check_method",
    "check_vqvae_path",
    "vqvae_train_config",
    "policy_train_config",
    "run_train_vqvae",
    "run_train_policy",
    "join_codes",
]

def require(cfg: Any, *keys: str) -> None:
    """ConfigError for a mandatory (``???``) or empty key, e.g. ``dataset_dir``."""
    from omegaconf import OmegaConf

    for key in keys:
        if OmegaConf.is_missing(cfg, key) or cfg.get(key) in (None, ""):
            raise ConfigError(f"{key} is required: add {key}=... to the command line")


def check_method(method: str) -> str:
    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    return method


def check_vqvae_path(method: str, path: str | Path | None, where: str = "") -> None:
    """The one wording, in every recipe, of a latent method without its VQ-VAE checkpoint and
    of a VQ-VAE path that is no file (``where``: the checkpoint it is for, as a prefix)."""
    if path is None:
        if get_method(check_method(method)).needs_vqvae:
            raise ConfigError(f"{where}method {method!r} reads VQ-VAE latents: pass vqvae=<vqvae.pt>")
        return
    require_file("vqvae", path)


def open_dataset(path: str | os.PathLike) -> tuple[Any, Any, TensorDictBase]:
    """``(buffer, info, frames)`` of a dataset directory; a bad path is a ConfigError."""
    try:
        rb, info = ds.load_dataset(path)
        if info.frames:  # a NaN label would only show steps later, as a non-finite loss
            ds.check_finite_columns(frames_view(rb), path=path)
    except ValueError as err:  # a damaged dataset keeps its kind (exit code 4), the rest is config
        raise (type(err) if isinstance(err, ConfigError) else ConfigError)(f"dataset_dir: {err}") from None
    if info.frames == 0:
        raise ConfigError(f"dataset_dir: {path} holds no frames yet")
    return rb, info, frames_view(rb)


def make_sampler(frames: TensorDictBase, method: str, n_s: int, ends: torch.Tensor,
                 *, aux: bool = False) -> SequenceSampler:
    """The BC batch source of ``method``: its frame keys, n_s frames (1 for single-frame); with
    ``aux`` the end frame's ``expert_state`` too (the auxiliary target)."""
    m = get_method(method)
    last = ("speed", "action", "expert_state") if aux else ("speed", "action")
    return SequenceSampler(frames, m.n_s(n_s), end_indices=ends, seq_keys=m.frame_keys, last_keys=last)


# ------------------------------------------------------------------------------ configs
def vqvae_train_config(node: Any, seed: int) -> VQTrainConfig:
    """``VQTrainConfig`` from a ``vqvae`` section ``{model: VQVAEConfig, train: ...}``."""
    node = to_plain(node)
    model = asdict(to_dataclass(VQVAEConfig, node.get("model"), "vqvae.model"))
    return to_dataclass(VQTrainConfig, {**(node.get("train") or {}), "seed": seed, "vqvae": model},
                        "vqvae.train")


def policy_train_config(
    node: Any, *, method: str, n_s: int, seed: int, vqvae: VQVAE | None, image_size: tuple[int, int]
) -> PolicyTrainConfig:
    """``PolicyTrainConfig`` from a ``policy`` section; input shapes come from the data."""
    m = get_method(check_method(method))
    node = to_plain(node)
    if isinstance(n_s, bool) or not isinstance(n_s, int) or n_s < 1:
        raise ConfigError(f"n_s must be an int >= 1, got {n_s!r}")
    net = dict(node.get(m.net_section) or {})  # the method's own net section (Method.net_section)
    if not m.needs_vqvae:
        net["image_size"] = list(image_size)
        # unused by a pixel policy; a fixed 128 keeps the stage identity (the config its stage
        # marker records) of pixel-policy runs made when the VQ-VAE default was 128 codes
        num_codes = vqvae.cfg.num_codes if vqvae is not None else 128
    else:
        if vqvae is None:
            raise ConfigError(f"method {method!r} reads VQ-VAE latents: give a VQ-VAE checkpoint")
        net["latent_shape"] = list(vqvae.latent_shape(image_size))
        if m.sequence:
            net["n_s"] = n_s
        num_codes = vqvae.cfg.num_codes
    train = {**(node.get("train") or {}), "method": method, "seed": seed, "num_codes": num_codes,
             "policy": net}
    return to_dataclass(PolicyTrainConfig, train, "policy.train")


def _figure_rows(split: Split, k: int) -> torch.Tensor:
    """``k`` evenly spaced rows of the held-out episodes (training rows if none held out)."""
    lo, hi = (split.boundary, split.n) if split.val_episodes else (0, split.n)
    return torch.linspace(lo, hi - 1, k).round().long().unique()


# ------------------------------------------------------------------------------ VQ-VAE
def run_train_vqvae(
    dataset_dir: str | Path, out_dir: str | Path, cfg: VQTrainConfig, *, val_fraction: float,
    logger: str = "csv", progress: bool = True,
) -> dict[str, Any]:
    """Train (or resume) the VQ-VAE on the training episodes; write the reconstruction PNG."""
    out_dir = Path(out_dir)
    _, info, frames = open_dataset(dataset_dir)
    split = split_episodes(frames, val_fraction)
    val = frames[split.boundary :] if split.val_episodes else None
    model = train_vqvae(frames[: split.boundary], cfg, out_dir, val_buffer=val, logger=logger,
                        progress=progress)
    ckpt = load_checkpoint(out_dir / "vqvae.pt", "vqvae")
    rows = _figure_rows(split, 8)
    png = save_reconstructions(model, frames.get("pixels")[rows].clone(), out_dir / "reconstructions.png")
    last = ckpt["history"][-1] if ckpt["history"] else {}
    metrics = out_dir / "metrics.json"
    return {"checkpoint": str(out_dir / "vqvae.pt"), "steps": ckpt["step"], "split": split.to_dict(),
            "val": ckpt.get("val"), "reconstructions": str(png),
            "metrics": json.loads(metrics.read_text()) if metrics.is_file() else None,
            "last": {k: last[k] for k in ("recon_loss", "perplexity", "code_usage") if k in last}}


# ------------------------------------------------------------------------------ policy
def run_train_policy(
    dataset_dir: str | Path,
    out_dir: str | Path,
    node: Any,
    *,
    method: str,
    n_s: int,
    seed: int,
    vqvae_path: str | Path | None,
    val_fraction: float,
    undersample: dict | None,
    latents_dir: str | Path | None = None,
    logger: str = "csv",
    progress: bool = True,
    standstill_brake: str = "keep",
    pedal_horizon: int = 1,
    latents_reuse: tuple[str | Path, int] | None = None,
) -> dict[str, Any]:
    """Train (or resume) one BC policy; write its figures. Returns a JSON-able summary;
    ``chosen`` is the step and val loss of the weights evaluation loads (the checkpoint's
    ``best``: lowest held-out val loss, or the last step without held-out episodes)."""
    m = get_method(check_method(method))
    out_dir = Path(out_dir)
    _, info, frames = open_dataset(dataset_dir)
    try:
        # before undersampling: its rare class too
        frames = with_labels(frames, standstill_brake, pedal_horizon)
    except ValueError as err:
        raise ConfigError(f"data: {err}") from None
    vqvae = None
    if m.needs_vqvae or vqvae_path is not None:
        check_vqvae_path(method, vqvae_path)
        try:
            vqvae = load_vqvae(vqvae_path)
        except CheckpointError:
            raise  # already one line naming the file: the same wording as every other loader
        except ValueError as err:
            raise ConfigError(f"vqvae: {err}") from None
    image_size = tuple(frames.get("pixels").shape[-2:])
    cfg = policy_train_config(node, method=method, n_s=n_s, seed=seed, vqvae=vqvae, image_size=image_size)
    if not m.needs_vqvae:
        source = frames
    else:
        source = encode_cached(dataset_dir, vqvae_path, latents_dir or out_dir / "latents",
                               device=cfg.device, reuse=latents_reuse)
        source = with_labels(source, standstill_brake, pedal_horizon)
        if m.finetune_encoder:  # pixels for the trainable encoder, frozen codes for the mask
            source = join_codes(frames, source)
    aux = cfg.aux_weight > 0
    if aux:
        source = _join_expert_state(frames, source)
    split = split_episodes(frames, val_fraction)
    ends = end_frames(frames, split, undersample)
    train_src = make_sampler(source, method, n_s, ends, aux=aux)
    val_src = make_sampler(source, method, n_s, split.val_rows, aux=aux) if split.val_episodes else None
    policy, history = train_policy(train_src, cfg, out_dir, val_source=val_src, vqvae=vqvae,
                                   logger=logger, progress=progress)
    ckpt = out_dir / f"policy_{method}.pt"
    best = load_checkpoint(ckpt, "policy")["best"]
    result = {"checkpoint": str(ckpt), "method": method, "steps": len(history), "split": split.to_dict(),
              "end_frames": int(ends.numel()), "val": val_summary(history),
              "undersample": ratio_summary(frames, split, ends, undersample),
              "chosen": {"step": best["step"], "val_loss": best["val_loss"]},
              "standstill_brake": standstill_brake, "pedal_horizon": pedal_horizon,
              "last_train_loss": history[-1]["loss"] if history else None, "figures": {}}
    if vqvae is not None and m.needs_vqvae:
        result["figures"] = _policy_figures(load_policy(ckpt, method), vqvae, frames, split, cfg, out_dir)
    return result


def _check_aligned(frames: TensorDictBase, latents: TensorDictBase) -> None:
    if latents.shape[:1] != frames.shape[:1] or any(
            not torch.equal(latents.get(k), frames.get(k)) for k in ("episode", "step")):
        raise ConfigError(f"the latent cache ({latents.shape[0]} rows) is not row-aligned with the "
                          f"dataset ({frames.shape[0]} frames): delete the cache and re-run")


def _join_expert_state(frames: TensorDictBase, source: TensorDictBase) -> TensorDict:
    """``source`` with the dataset's ``expert_state`` column, row for row (memmap views)."""
    if "expert_state" not in frames.keys():
        raise ConfigError("policy.train.aux_weight > 0 needs the expert's state in the dataset "
                          "(`expert_state`, which older collections lack): re-collect it")
    _check_aligned(frames, source)
    cols = {k: source.get(k) for k in source.keys()}
    return TensorDict({**cols, "expert_state": frames.get("expert_state")}, batch_size=frames.shape[:1])


def join_codes(frames: TensorDictBase, latents: TensorDictBase) -> TensorDict:
    """The dataset's frames with the frozen VQ-VAE's cached ``codes``, row for row: the batch
    source of a fine-tuning method (its encoder reads ``pixels``, its mask the pretrained codes).

    One TensorDict of the two sources' tensors (memmap views, nothing copied); the cache must
    hold the same episodes and steps in the same order (it does when built from this dataset).
    """
    keys = ("pixels", "speed", "action", "episode", "step")
    _check_aligned(frames, latents)
    cols = {k: frames.get(k) for k in keys}
    return TensorDict({**cols, "codes": latents.get("codes")}, batch_size=frames.shape[:1])


def _busiest_row(frames: TensorDictBase, split: Split, n_s: int, k: int = 64) -> torch.Tensor:
    """Of ``k`` evenly spaced held-out rows, the one whose sequence's first frame shows the most
    other-vehicle pixels (the middle row when none shows any)."""
    rows = _figure_rows(split, k)
    first = (rows - (n_s - 1)).clamp_min(0)  # within an episode's padding it is the row itself
    _, obj = class_shares(frames.get("pixels")[first].clone())
    return rows[int(obj.argmax())].view(1) if obj.max() > 0 else rows[rows.numel() // 2].view(1)


def _policy_figures(policy, vqvae: VQVAE, frames: TensorDictBase, split: Split,
                    cfg: PolicyTrainConfig, out_dir: Path) -> dict[str, str]:
    """Masked reconstructions of one held-out sequence and the saliency overlay on its frame
    (with the pretrained VQ-VAE, also for a fine-tuning method: its masks' source)."""
    n_s = get_method(cfg.method).n_s(int(cfg.policy.get("n_s", 4)))
    raw = SequenceSampler(frames, max(n_s, 4), seq_keys=("pixels",), last_keys=())
    end = _busiest_row(frames, split, max(n_s, 4))  # Fig. 3 should show masks hiding vehicles
    pixels = raw.gather(end).get("pixels")[0].clone()
    masked = save_masked_reconstructions(vqvae, pixels, out_dir / "masked_reconstructions.png",
                                         num_masks=cfg.num_masks, mask_prob=cfg.mask_prob,
                                         generator=cfg.seed)
    seq = raw.gather(end)
    with torch.no_grad():
        latent = vqvae.encode(seq.get("pixels")[0, -n_s:])  # the policy's input at that frame
    latent = latent if get_method(cfg.method).sequence else latent[-1]
    speed = frames.get("speed")[end][0]
    saliency = save_saliency_overlay(policy, pixels[-1], out_dir / "saliency.png", latent=latent,
                                     speed=speed)
    return {"masked_reconstructions": str(masked), "saliency": str(saliency)}
