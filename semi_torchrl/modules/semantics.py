"""How much of each semantic class survives a reconstruction (whether the VQ-VAE keeps the
vehicles a policy must brake for).

The BEV is a palette image (``envs/bev.py``: background, road, route, marking, vehicle, ego,
brake light), so a reconstruction can be scored class by class: every decoded pixel takes the
class of its nearest palette colour, and a class's *recall* is the share of its input pixels
that come back as that class. A plain MSE hides a class that covers 0.2 % of the pixels (other
vehicles): recall per class shows it.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from semi_torchrl.envs.bev import CLASS_NAMES, PALETTE

_PALETTE = torch.as_tensor(PALETTE, dtype=torch.float32) / 255.0  # [K, 3]


def palette_classes(pixels: Tensor) -> Tensor:
    """Class index of each pixel (nearest palette colour): ``[..., 3, H, W]`` → int64 ``[..., H, W]``.

    ``pixels``: uint8 in [0, 255] or float in [0, 1] (a decoder's output).
    """
    x = pixels.float() / 255.0 if pixels.dtype == torch.uint8 else pixels.float()
    d = ((x.movedim(-3, -1)[..., None, :] - _PALETTE.to(x.device)) ** 2).sum(-1)  # [..., H, W, K]
    return d.argmin(-1)


def palette_image(classes: Tensor) -> Tensor:
    """Palette colours of class indices: int ``[..., H, W]`` → float ``[..., 3, H, W]`` in [0, 1]
    (the inverse of :func:`palette_classes`)."""
    return _PALETTE.to(classes.device)[classes].movedim(-1, -3)


def class_recall(target: Tensor, recon: Tensor) -> dict[str, float]:
    """Recall per class present in ``target`` (``{"vehicle": 0.0, "road": 0.95, ...}``)."""
    conf = class_confusion(target, recon)
    return {name: int(conf[k, k]) / int(conf[k].sum()) for k, name in enumerate(CLASS_NAMES) if conf[k].sum()}


def class_confusion(target: Tensor, recon: Tensor) -> Tensor:
    """Pixel counts ``[K, K]``: row = input class, column = the class it comes back as (the
    row's diagonal share is :func:`class_recall`; the off-diagonal says what took its place)."""
    t, r = palette_classes(target).flatten(), palette_classes(recon).flatten()
    k = len(CLASS_NAMES)
    return torch.bincount(t * k + r, minlength=k * k).view(k, k)


def boundary_recall(target: Tensor, recon: Tensor, cls: str) -> dict[str, Any]:
    """Where ``cls`` pixels are lost: recall on its *boundary* pixels (a 4-neighbour of another
    class) against its inner ones, and, of the missed boundary pixels, the share next to each
    other class. Why: a cell decoder draws every ``f×f`` cell from one code, so a cell shared by
    a thin class (the route, 2-3 px) and a rarer, higher-weighted one (markings, vehicles) is
    where the thin class loses its pixels; a global recall cannot tell that from a class that
    fades everywhere. ``target``/``recon``: ``[N, 3, H, W]``."""
    t, r = palette_classes(target), palette_classes(recon)
    k = CLASS_NAMES.index(cls)
    pad = torch.nn.functional.pad(t[:, None].float(), (1, 1, 1, 1), mode="replicate")[:, 0]
    nb = torch.stack([pad[:, 1:-1, :-2], pad[:, 1:-1, 2:], pad[:, :-2, 1:-1], pad[:, 2:, 1:-1]]).long()
    is_cls, hit = t == k, r == k
    bound = is_cls & (nb != k).any(0)
    inner = is_cls & ~bound
    missed = bound & ~hit

    def share(a: Tensor, b: Tensor) -> float:
        return float(a.sum()) / int(b.sum()) if b.any() else float("nan")

    return {"pixels": int(is_cls.sum()), "boundary_share": share(bound, is_cls),
            "recall_boundary": share(bound & hit, bound), "recall_inner": share(inner & hit, inner),
            "missed_on_boundary": share(missed, is_cls & ~hit),
            "missed_boundary_next_to": {n: share((nb == j).any(0) & missed, missed)
                                        for j, n in enumerate(CLASS_NAMES) if j != k}}


def _cell_share(mask: Tensor, f: int) -> Tensor:
    """Share of each f×f cell's pixels where ``mask`` holds: ``[N, H, W]`` → ``[N, H/f, W/f]``."""
    return torch.nn.functional.avg_pool2d(mask.float()[:, None], f)[:, 0]


def _components(mask: Tensor, iters: int = 64) -> Tensor:
    """4-connected components of a boolean ``[N, H, W]`` mask: a label per pixel (0 = none).

    Label propagation by repeated 3×3 max-pooling (cross-shaped via two 1-D pools), enough for
    the small blobs that vehicles are in a BEV; no scipy dependency for one measurement.
    """
    n, h, w = mask.shape
    lab = torch.where(mask, torch.arange(1, n * h * w + 1, dtype=torch.float32).view(n, h, w), 0.0)
    for _ in range(iters):
        x = lab[:, None]
        grown = torch.maximum(torch.nn.functional.max_pool2d(x, (3, 1), 1, (1, 0)),
                              torch.nn.functional.max_pool2d(x, (1, 3), 1, (0, 1)))[:, 0]
        new = torch.where(mask, grown, 0.0)
        if torch.equal(new, lab):
            break
        lab = new
    return lab.long()


def code_semantics(
    codes: Tensor, pixels: Tensor, num_codes: int, *, cls: str = "vehicle", mask_prob: float = 0.6,
    draws: int = 64, cell_share: float = 0.0, generator: torch.Generator | None = None,
) -> dict[str, float]:
    """How well the codebook singles out one class (whether a mask can hide it).

    ``codes`` ``[N, h, w]`` of frames ``pixels`` ``[N, 3, H, W]``. A cell *holds* ``cls`` when more
    than ``cell_share`` of its pixels are of that class (default: any pixel).

    * ``specificity``: the share of ``cls`` cells whose code is used mostly (> 50 %) on ``cls``
      cells: 1.0 means each such cell carries a code of its own class, so dropping that code
      drops the object and nothing else.
    * ``removal_semantic``: over the ``cls`` objects (4-connected blobs) of the frames, how often a
      semantic mask (each code dropped with ``mask_prob``, as ``SemanticMaskTransform``) hides at
      least half of the object's pixels; ≈ ``mask_prob`` is the goal.
    * ``removal_semantic_all``: how often a semantic mask hides *every* pixel of the object, i.e.
      drops every code covering it (what hiding a confounder needs: a light half hidden still
      shows).
    * ``removal_dropout``: the same for cell dropout at the same rate, for comparison: one
      Bernoulli(``mask_prob``) draw per latent cell of each frame, the draw
      ``RandomDropoutTransform`` (the ``dropout`` method) makes per cell and mask (there shared
      over the channels and a sequence's frames, which a single frame does not see).
    """
    k = CLASS_NAMES.index(cls)
    target = palette_classes(pixels) == k  # [N, H, W]
    n, h, w = codes.shape
    f = target.shape[-1] // w
    holds = _cell_share(target, f) > cell_share  # [N, h, w]
    out: dict[str, float] = {"cells": float(holds.sum()), "cell_share": cell_share}
    used = torch.bincount(codes.flatten(), minlength=num_codes).float()
    on_cls = torch.bincount(codes[holds], minlength=num_codes).float()
    specific = on_cls / used.clamp_min(1) > 0.5
    out["specificity"] = float(specific[codes[holds]].float().mean()) if holds.any() else float("nan")
    out["codes_specific"] = int(specific.sum())
    lab = _components(target)
    ids, inv = lab[target].unique(return_inverse=True)  # one entry per object
    out["objects"] = int(ids.numel())
    if not ids.numel():
        return {**out, **dict.fromkeys(("removal_semantic", "removal_semantic_all", "removal_dropout"), float("nan"))}
    frame = torch.arange(n)[:, None, None].expand(n, *target.shape[1:])[target]
    cell = (torch.arange(h * w).view(h, w).repeat_interleave(f, 0).repeat_interleave(f, 1))
    cell = cell.expand(n, -1, -1)[target]  # latent cell of every object pixel
    code = codes.view(n, -1)[frame, cell]
    size = torch.bincount(inv, minlength=ids.numel()).float()
    for name in ("semantic", "dropout"):
        hidden, whole = torch.zeros(ids.numel()), torch.zeros(ids.numel())
        for _ in range(draws):
            if name == "semantic":
                drop = torch.rand(n, num_codes, generator=generator) < mask_prob
                gone = drop[frame, code]
            else:
                gone = (torch.rand(n, h * w, generator=generator) < mask_prob)[frame, cell]
            share = torch.bincount(inv, weights=gone.float(), minlength=ids.numel()) / size
            hidden += (share >= 0.5).float()
            whole += (share >= 1.0).float()
        out[f"removal_{name}"] = float((hidden / draws).mean())
        if name == "semantic":
            out["removal_semantic_all"] = float((whole / draws).mean())
    out["mask_prob"] = mask_prob
    return out
