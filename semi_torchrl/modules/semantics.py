"""How much of each semantic class survives a reconstruction (issue #10's first measurement).

The BEV is a palette image (``envs/bev.py``: background, road, route, marking, vehicle, ego,
brake light), so a reconstruction can be scored class by class: every decoded pixel takes the
class of its nearest palette colour, and a class's *recall* is the share of its input pixels
that come back as that class. A plain MSE hides a class that covers 0.2 % of the pixels (other
vehicles): recall per class shows it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from semi_torchrl.envs.bev import CLASS_NAMES, PALETTE

_PALETTE = torch.as_tensor(PALETTE, dtype=torch.float32) / 255.0  # [K, 3]


def palette_classes(pixels: Tensor) -> Tensor:
    """Class index of each pixel (nearest palette colour): ``[..., 3, H, W]`` → int64 ``[..., H, W]``.

    ``pixels``: uint8 in [0, 255] or float in [0, 1] (a decoder's output).
    """
    x = pixels.float() / 255.0 if pixels.dtype == torch.uint8 else pixels.float()
    d = ((x.movedim(-3, -1)[..., None, :] - _PALETTE) ** 2).sum(-1)  # [..., H, W, K]
    return d.argmin(-1)


def class_recall(target: Tensor, recon: Tensor) -> dict[str, float]:
    """Recall per class present in ``target`` (``{"vehicle": 0.0, "road": 0.95, ...}``)."""
    t, r = palette_classes(target), palette_classes(recon)
    out = {}
    for k, name in enumerate(CLASS_NAMES):
        mask = t == k
        n = int(mask.sum())
        if n:
            out[name] = float((r[mask] == k).sum()) / n
    return out
