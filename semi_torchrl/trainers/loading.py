"""Rebuild a trained BC policy (and its fine-tuned VQ-VAE) from its checkpoint or its export.

Apart from ``trainers/bc.py`` (the loop that writes the checkpoint) so that evaluation and
the recipes load policies without the training loop. Layout: see ``trainers/bc.py``.

``path`` is either the training checkpoint (``policy_<method>.pt``) or its pickle-free export
(``pretrained/policy_<method>/``, or its ``config.json`` / ``model.safetensors``: see
``trainers/export.py``). Given the checkpoint, the loaders verify it against its sidecar and then
read the export beside it when that is an export of this very file (no ``torch.load``, no
pickle), else the checkpoint as before (``torch.load(weights_only=True)``): runs from before
exports keep loading. An export holds the best weights only; ``which="last"`` reads the
checkpoint unless the two are the same step.
"""

from __future__ import annotations

from pathlib import Path

import torch

from semi_torchrl.methods import make_policy
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig
from semi_torchrl.trainers.checkpoint import CheckpointError, load_checkpoint, load_weights
from semi_torchrl.trainers.export import (
    MODEL,
    VQVAE_FILE,
    Export,
    as_export_dir,
    export_beside,
    read_export,
    serves_last,
    tuples,
)

__all__ = ["WHICH", "load_policy", "load_policy_vqvae"]

WHICH = ("best", "last")


def _weights(path: Path, which: str) -> tuple[dict, dict, Path]:
    """(what rebuilds the modules: ``{"method", "policy", "vqvae_cfg"}``, the chosen
    ``{"model", ("vqvae")}``: best (when stored) or last, the file a shape error names)."""
    if which not in WHICH:
        raise ValueError(f"which must be one of {WHICH}, got {which!r}")
    d = as_export_dir(path)
    if d is not None:
        exp = read_export(d, "policy")
        if which == "last" and not serves_last(exp):
            w = exp.config.get("weights") or {}
            raise CheckpointError(f"{d} holds the best weights only (step {w.get('step')} of "
                                  f"{w.get('last_step')}): for which='last' give its training "
                                  f"checkpoint {(exp.config.get('source') or {}).get('checkpoint')}")
        return _from_export(exp)
    exp = export_beside(path, "policy")
    if exp is not None and (which == "best" or serves_last(exp)):
        return _from_export(exp)
    ck = load_checkpoint(path, "policy")
    vq = ck.get("vqvae")
    spec = {"method": ck["config"]["method"], "policy": ck["config"]["policy"],
            "vqvae_cfg": vq["model_cfg"] if vq else None}
    if which == "best" and ck.get("best"):
        return spec, ck["best"], path
    return spec, {"model": ck["model"], **({"vqvae": vq["model"]} if vq else {})}, path


def _from_export(exp: Export) -> tuple[dict, dict, Path]:
    cfg = exp.config
    vq = cfg.get("vqvae")
    spec = {"method": cfg["method"], "policy": tuples(cfg["policy"]),
            "vqvae_cfg": tuples(vq["model_cfg"]) if vq else None}
    chosen = {"model": exp.tensors[MODEL], **({"vqvae": exp.tensors[VQVAE_FILE]} if vq else {})}
    return spec, chosen, exp.dir / MODEL


def load_policy(path: str | Path, expected_method: str | None = None, *,
                which: str = "best") -> torch.nn.Module:
    """Rebuild a trained policy from its checkpoint or export (config + weights).

    ``which="best"`` (default): the weights of the lowest held-out validation loss (the last
    ones for a run without validation or an older checkpoint); ``"last"``: the final step's.
    """
    path = Path(path)
    spec, chosen, source = _weights(path, which)
    method = spec["method"]
    if expected_method is not None and method != expected_method:
        raise ValueError(f"checkpoint {path} holds a {method!r} policy, expected {expected_method!r}")
    policy = make_policy(method, **spec["policy"])
    load_weights(policy, chosen["model"], source)
    return policy


def load_policy_vqvae(path: str | Path, *, which: str = "best") -> VQVAE | None:
    """The fine-tuned VQ-VAE a policy checkpoint holds (encoder trained with the policy,
    quantiser/decoder as pretrained), matching ``load_policy(path, which=which)``; None
    when its method does not fine-tune (evaluate it with the pretrained VQ-VAE)."""
    path = Path(path)
    spec, chosen, source = _weights(path, which)
    if spec["vqvae_cfg"] is None:
        return None
    model = VQVAE(VQVAEConfig(**spec["vqvae_cfg"]))
    load_weights(model, chosen["vqvae"], source.with_name(VQVAE_FILE) if source.name == MODEL else source)
    return model.eval()
