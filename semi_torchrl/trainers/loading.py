"""Rebuild a trained BC policy (and its fine-tuned VQ-VAE) from its checkpoint.

Apart from ``trainers/bc.py`` (the loop that writes the checkpoint) so that evaluation and
the recipes load policies without the training loop. Layout: see ``trainers/bc.py``.
"""

from __future__ import annotations

from pathlib import Path

import torch

from semi_torchrl.methods import make_policy
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig
from semi_torchrl.trainers.checkpoint import load_checkpoint, load_weights

__all__ = ["WHICH", "load_policy", "load_policy_vqvae"]

WHICH = ("best", "last")


def _weights(path: Path, which: str) -> tuple[dict, dict]:
    """(checkpoint, the chosen ``{"model", ("vqvae")}``): best (when stored) or last."""
    if which not in WHICH:
        raise ValueError(f"which must be one of {WHICH}, got {which!r}")
    ck = load_checkpoint(path, "policy")
    if which == "best" and ck.get("best"):
        return ck, ck["best"]
    vq = ck.get("vqvae")
    return ck, {"model": ck["model"], **({"vqvae": vq["model"]} if vq else {})}


def load_policy(path: str | Path, expected_method: str | None = None, *,
                which: str = "best") -> torch.nn.Module:
    """Rebuild a trained policy from its checkpoint (config + weights).

    ``which="best"`` (default): the weights of the lowest held-out validation loss (the last
    ones for a run without validation or an older checkpoint); ``"last"``: the final step's.
    """
    path = Path(path)
    ck, chosen = _weights(path, which)
    method = ck["config"]["method"]
    if expected_method is not None and method != expected_method:
        raise ValueError(f"checkpoint {path} holds a {method!r} policy, expected {expected_method!r}")
    policy = make_policy(method, **ck["config"]["policy"])
    load_weights(policy, chosen["model"], path)
    return policy


def load_policy_vqvae(path: str | Path, *, which: str = "best") -> VQVAE | None:
    """The fine-tuned VQ-VAE a policy checkpoint holds (encoder trained with the policy,
    quantiser/decoder as pretrained), matching ``load_policy(path, which=which)``; None
    when its method does not fine-tune (evaluate it with the pretrained VQ-VAE)."""
    path = Path(path)
    ck, chosen = _weights(path, which)
    if ck.get("vqvae") is None:
        return None
    model = VQVAE(VQVAEConfig(**ck["vqvae"]["model_cfg"]))
    load_weights(model, chosen["vqvae"], path)
    return model.eval()
