"""What several stages read from the config and from earlier stages' results, in one place so
``pipeline/stages.py`` and ``pipeline/rounds.py`` agree: where collection and evaluation run,
where a VQ-VAE's encoded dataset lives, the env options of a driven route, and which VQ-VAE a
policy drives with."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from semi_torchrl.distributed import RayOptions, check_backend
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.trainers import load_policy_vqvae, load_vqvae
from semi_torchrl.utils.config import ConfigError, to_plain

__all__ = ["backend_of", "latents_dir", "env_options", "eval_vqvae"]


def backend_of(cfg: DictConfig) -> tuple[str, RayOptions]:
    """``backend`` and the ``ray`` section (where collection and evaluation run); the
    results do not depend on them, so they are in no stage's config."""
    try:
        return check_backend(str(cfg.get("backend", "local"))), RayOptions.of(cfg.get("ray"))
    except (ValueError, ImportError) as err:
        raise ConfigError(f"backend: {err}") from None


def latents_dir(res: dict[str, Any]) -> Path:
    """Beside the VQ-VAE: runs that share a VQ-VAE share its encoded dataset."""
    return Path(res["vqvae"]["checkpoint"]).parent / "latents"


def env_options(cfg: DictConfig, bev_size: int) -> dict[str, Any]:
    """The env options of every route a policy drives: the dataset's BEV size + ``eval.env_options``."""
    return {"bev_size": bev_size, **to_plain(cfg.eval.env_options)}


def eval_vqvae(res: dict[str, Any], policy: dict[str, Any] | None = None,
               pretrained: VQVAE | None = None) -> VQVAE | None:
    """The VQ-VAE ``policy`` (a policy stage result, default the BC one; checkpoint None: none)
    drives with: the fine-tuned one its checkpoint holds (a fine-tuning method), else the
    pretrained ``vqvae`` stage's (``pretrained`` if already loaded; None for pixel methods)."""
    ckpt = (policy or res["policy"])["checkpoint"]
    if ckpt is not None and (fine_tuned := load_policy_vqvae(ckpt)) is not None:
        return fine_tuned
    vqvae_path = res.get("vqvae", {}).get("checkpoint")
    return pretrained if pretrained is not None else (load_vqvae(vqvae_path) if vqvae_path else None)
