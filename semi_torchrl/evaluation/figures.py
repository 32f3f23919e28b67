"""Figures: masked reconstructions (paper Fig. 3), first-layer saliency over the BEV, and the
performance profiles of Table 2's rows.

Uses matplotlib's object API (`Figure`, no pyplot), so it needs no display and does not
change the global backend of whoever imports it.  The profiles are drawn by
``rliable.plot_utils`` on an axis of such a `Figure`; that module imports pyplot and seaborn,
so it is imported only when a profile is drawn.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from matplotlib.figure import Figure
from tensordict import TensorDict
from torch import Tensor, nn

from semi_torchrl.envs.bev import CLASS_NAMES
from semi_torchrl.modules.policy import SEMINet
from semi_torchrl.modules.semantics import palette_classes
from semi_torchrl.modules.transforms import SemanticMaskTransform
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.utils.io import atomic_write_with

VEHICLE = CLASS_NAMES.index("vehicle")

__all__ = [
    "save_reconstructions",
    "masked_reconstructions",
    "save_masked_reconstructions",
    "first_layer_saliency",
    "gradient_saliency",
    "save_saliency_overlay",
    "save_performance_profiles",
]


@torch.no_grad()
def masked_reconstructions(
    vqvae: VQVAE,
    pixels: Tensor,
    *,
    num_masks: int = 4,
    mask_prob: float = 0.6,
    generator: torch.Generator | int | None = None,
    from_codes: bool = True,
) -> dict[str, Tensor]:
    """Decode a sequence after SEMI's first-frame masks.

    `pixels` `[n_s, 3, H, W]`. With `from_codes` the masked latent is the quantised z_q
    (decoding masked codes, as in Fig. 3), otherwise z_e. Masks are applied without
    rescaling, so kept cells decode as they are. Returns `original`, `recon` `[n_s, 3, H, W]`,
    `masked` `[M, n_s, 3, H, W]` and `keep` `[M, h, w]` (the spatial mask, True = kept).
    """
    if pixels.ndim != 4:
        raise ValueError(f"pixels must be one sequence [n_s, 3, H, W], got {tuple(pixels.shape)}")
    codes = vqvae.codes(pixels)  # [n_s, h, w]
    z = vqvae.quantizer.lookup(codes) if from_codes else vqvae.encode(pixels)
    # An extra all-ones channel comes out of the mask as the mask itself.
    z1 = torch.cat([z, torch.ones_like(z[:, :1])], dim=1)
    mask = SemanticMaskTransform(
        vqvae.cfg.num_codes, mask_prob, num_masks, rescale=False, generator=generator
    )
    out = mask(TensorDict({"latent": z1[None], "codes": codes[None]}, [1]))["masked_latent"][0]
    masked, keep = out[:, :, :-1], out[:, 0, -1] > 0
    x = pixels.float() / 255 if pixels.dtype == torch.uint8 else pixels.float()
    # Dropped cells are drawn black: what a zero latent decodes to is not part of the image.
    f = x.shape[-1] // keep.shape[-1]
    dec = vqvae.decode(masked) * keep.repeat_interleave(f, -2).repeat_interleave(f, -1)[:, None, None]
    veh = palette_classes(x[0]) == VEHICLE  # the first frame's other vehicles
    kept = (palette_classes(dec[:, 0]) == VEHICLE)[:, veh].float().mean(-1) if veh.any() else None
    return {
        "original": x,
        "recon": vqvae.decode(z),
        "masked": dec,
        "keep": keep,
        "vehicle_kept": kept,  # [M]: share of frame 0's vehicle pixels still drawn (None: none)
    }


def _show(ax, img: Tensor, title: str | None = None) -> None:
    ax.imshow(img.permute(1, 2, 0).clamp(0, 1).cpu().numpy())
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=8)


def save_masked_reconstructions(vqvae: VQVAE, pixels: Tensor, path: str | Path, **kwargs) -> Path:
    """PNG grid: original frames, plain reconstructions, one row per masked copy."""
    r = masked_reconstructions(vqvae, pixels, **kwargs)
    n_s, m = r["original"].shape[0], r["masked"].shape[0]
    fig = Figure(figsize=(1.6 * n_s, 1.6 * (m + 2)))
    axes = fig.subplots(m + 2, n_s, squeeze=False)
    for t in range(n_s):
        _show(axes[0, t], r["original"][t], f"frame {t}")
        _show(axes[1, t], r["recon"][t], "recon" if t == 0 else None)
        for j in range(m):
            kept = r["vehicle_kept"]
            title = f"mask {j}" + ("" if kept is None else f": vehicles {100 * kept[j]:.0f} % kept")
            _show(axes[2 + j, t], r["masked"][j, t], title if t == 0 else None)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def _semi_net(policy: nn.Module) -> SEMINet:
    net = getattr(policy, "module", policy)
    if not isinstance(net, SEMINet):
        raise ValueError(
            f"saliency needs a latent policy (SEMINet), got {type(net).__name__}; "
            "the cnn baseline has no latent grid"
        )
    return net


def first_layer_saliency(policy: nn.Module) -> Tensor:
    """Σ|W| of the compressor's first layer per latent cell: `[n_s, h, w]` (or `[h, w]`).

    Summed over hidden units and the D channels, normalised to max 1: how strongly each
    grid cell of each frame feeds the policy at all.
    """
    net = _semi_net(policy)
    if net.conv is not None:
        raise ValueError("first-layer saliency needs an MLP compressor; with a conv stem use "
                         "gradient_saliency (save_saliency_overlay(..., latent=...))")
    w = net.compressor[0].weight.detach().abs()  # [H1, prod(in_shape)]
    sal = w.sum(0).reshape(net.in_shape).sum(-3)  # drop D
    return sal / sal.max().clamp_min(1e-12)


def gradient_saliency(policy: nn.Module, latent: Tensor, speed: Tensor | None = None) -> Tensor:
    """|∂ actions / ∂ latent| per latent cell for one input: `[n_s, h, w]` (or `[h, w]`).

    Summed over the D channels and the three actions, normalised to max 1. Works for every
    compressor (the conv stem has no per-cell first layer to read weights from).
    """
    net = _semi_net(policy)
    x = latent.detach().float().clone().requires_grad_(True)
    sp = None if not net.tail.use_speed else (speed if speed is not None else torch.zeros(1)).float().view(1)
    out = net(x, sp)
    (out[0] if isinstance(out, tuple) else out).abs().sum().backward()  # the actions, not the aux head
    sal = x.grad.abs().sum(-3)
    return sal / sal.max().clamp_min(1e-12)


def save_saliency_overlay(
    policy: nn.Module, bev: Tensor, path: str | Path, *, alpha: float = 0.5,
    latent: Tensor | None = None, speed: Tensor | None = None,
) -> Path:
    """PNG: the saliency map of each frame, upsampled and overlaid on a BEV `[3, H, W]`.

    With `latent` (the policy's input for `bev`): gradient saliency; without: first-layer
    weights (MLP compressors only)."""
    sal = first_layer_saliency(policy) if latent is None else gradient_saliency(policy, latent, speed)
    sal = sal[None] if sal.ndim == 2 else sal  # [n_s, h, w]
    if bev.ndim != 3 or bev.shape[0] != 3:
        raise ValueError(f"bev must be [3, H, W], got {tuple(bev.shape)}")
    img = bev.float() / 255 if bev.dtype == torch.uint8 else bev.float()
    up = F.interpolate(sal[:, None], size=img.shape[-2:], mode="nearest")[:, 0]
    fig = Figure(figsize=(2.2 * up.shape[0], 2.4))
    axes = fig.subplots(1, up.shape[0], squeeze=False)
    for t in range(up.shape[0]):
        ax = axes[0, t]
        _show(ax, img, f"frame t-{up.shape[0] - 1 - t}")
        ax.imshow(up[t].numpy(), cmap="inferno", alpha=alpha, vmin=0, vmax=1)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


@torch.no_grad()
def save_reconstructions(vqvae: VQVAE, pixels: torch.Tensor, path: str | Path) -> Path:
    """PNG: inputs (top row) vs their VQ-VAE reconstructions from the codes (bottom row)."""
    recon = vqvae.eval().decode_codes(vqvae.codes(pixels))
    x = pixels.float() / 255 if pixels.dtype == torch.uint8 else pixels.float()
    n = x.shape[0]
    fig = Figure(figsize=(1.6 * n, 3.4))
    axes = fig.subplots(2, n, squeeze=False)
    for i in range(n):
        for row, img, title in ((0, x[i], "input"), (1, recon[i], "recon")):
            ax = axes[row, i]
            ax.imshow(img.permute(1, 2, 0).clamp(0, 1).numpy())
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(title, fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def _floats(xs: list[float | None]) -> np.ndarray:
    return np.asarray([np.nan if x is None else x for x in xs], dtype=np.float64)


def save_performance_profiles(profiles: Mapping[str, Mapping[str, Mapping[str, Any]]], path: str | Path,
                              *, title: str, metric: str = "driving_score") -> Path | None:
    """PNG, one panel per suite: every row's performance profile of ``metric`` (the share of
    tests with a score > τ) with its 95 % crossed-bootstrap band, drawn by
    ``rliable.plot_utils.plot_performance_profiles``.  ``profiles``: ``{suite: the
    "performance_profile" dict of paired.summary}``.  None (no file) when no suite has one."""
    panels = [(s, {m: e[metric] for m, e in p.items() if metric in e}) for s, p in profiles.items()]
    panels = [(s, rows) for s, rows in panels if rows]
    if not panels:
        return None
    from rliable import plot_utils  # pyplot and seaborn: only when a profile is drawn

    fig = Figure(figsize=(5.4 * len(panels), 4.4))
    axes = fig.subplots(1, len(panels), squeeze=False)
    for ax, (suite, rows) in zip(axes[0], panels, strict=True):
        taus = _floats(next(iter(rows.values()))["tau"])
        plot_utils.plot_performance_profiles(
            {m: _floats(r["value"]) for m, r in rows.items()}, taus,
            performance_profile_cis={m: (_floats(r["low"]), _floats(r["high"])) for m, r in rows.items()},
            ax=ax, xlabel=rf"{metric.replace('_', ' ')} ($\tau$)", ylabel=r"fraction of tests with score $> \tau$",
            labelsize="medium", ticklabelsize="small", legend=True, legendsize="small")
        ax.set_title(suite, fontsize=10)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return atomic_write_with(path, lambda f: fig.savefig(f, format="png", dpi=110))
