"""Training loops: VQ-VAE (Eq. 1) and BC policies (Eq. 2), with resumable checkpoints.

Checkpoints are `torch.save` of plain data only (state dicts, config dicts, RNG states,
the loss history), so they load with `torch.load(weights_only=True)`. They are written
atomically (temporary file + `os.replace`), so a crash never leaves a torn file.

Resuming restores model, optimiser, step count and every RNG the loop draws from (batch
sampling, masks, the global torch RNG), so an interrupted run ends with the same weights
as an uninterrupted one with the same seed (on the same machine / thread count).

A non-finite loss stops training *before* the optimiser step, with a message naming the
step and the last good checkpoint, which is left untouched.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase

from semi_torchrl.loss import SEMIBCLoss
from semi_torchrl.policy import METHODS, make_policy
from semi_torchrl.sequences import FrameSource, frames_view
from semi_torchrl.transforms import RandomDropoutTransform, SemanticMaskTransform
from semi_torchrl.vqvae import VQVAE, VQVAEConfig

__all__ = [
    "VQTrainConfig",
    "PolicyTrainConfig",
    "train_vqvae",
    "train_policy",
    "load_vqvae",
    "load_policy",
    "make_mask_transform",
]

# Keys that may change between a run and its resumption.
_RESUMABLE = {"steps", "ckpt_every", "resume"}


@dataclass
class VQTrainConfig:
    steps: int = 10_000
    batch_size: int = 32
    lr: float = 2e-4
    seed: int = 0
    ckpt_every: int = 500
    resume: bool = True
    vqvae: dict = field(default_factory=dict)  # VQVAEConfig overrides


@dataclass
class PolicyTrainConfig:
    method: str = "semi"
    steps: int = 10_000
    batch_size: int = 32  # Table 1 (sequences per batch, before x num_masks)
    # Table 1 lists 1e-7; with Adam that barely moves the weights in a feasible number of
    # steps, so the default here is 1e-4 (set 1e-7 to reproduce the table literally).
    lr: float = 1e-4
    num_masks: int = 4  # Table 1
    mask_prob: float = 0.6  # Table 1
    num_codes: int = 128  # Table 1 Num_embeddings; must match the VQ-VAE
    seed: int = 0
    ckpt_every: int = 500
    resume: bool = True
    policy: dict = field(default_factory=dict)  # make_policy kwargs

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods: {', '.join(METHODS)}")


class SequenceSource(Protocol):
    def sample(self, batch_size: int) -> TensorDictBase: ...


def _as_cfg(cls, cfg):
    if isinstance(cfg, cls):
        return cfg
    if isinstance(cfg, dict):
        unknown = set(cfg) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
        return cls(**cfg)
    raise TypeError(f"cfg must be a {cls.__name__} or a dict, got {type(cfg).__name__}")


def _plain(x: Any) -> Any:
    """JSON round trip: tuples -> lists, so stored and current configs compare equal."""
    return json.loads(json.dumps(x))


def _atomic_save(obj: dict, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _load(path: Path, kind: str) -> dict:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("kind") != kind:
        got = ckpt.get("kind") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not a {kind} checkpoint (kind={got!r})")
    return ckpt


def _check_compatible(path: Path, stored: dict, current: dict) -> None:
    if stored.get("method") != current.get("method"):
        raise ValueError(
            f"checkpoint {path} was trained with method {stored.get('method')!r}, "
            f"but the config asks for {current.get('method')!r}"
        )
    diff = sorted(
        k for k in set(stored) | set(current)
        if k not in _RESUMABLE and _plain(stored.get(k)) != _plain(current.get(k))
    )
    if diff:
        raise ValueError(
            f"checkpoint {path} has a different config for {diff}: "
            + "; ".join(f"{k}: checkpoint {stored.get(k)!r} vs config {current.get(k)!r}" for k in diff)
        )


def _load_weights(module: torch.nn.Module, state: dict, path: Path) -> None:
    try:
        module.load_state_dict(state)
    except RuntimeError as err:
        raise ValueError(f"checkpoint {path} does not fit the model (wrong shapes?): {err}") from err


def _check_finite(loss: torch.Tensor, step: int, ckpt: Path) -> None:
    if not torch.isfinite(loss):
        last = f"{ckpt} is the last good checkpoint" if ckpt.exists() else "no checkpoint was written"
        raise FloatingPointError(f"non-finite loss {loss.item()} at step {step + 1}; stopping ({last})")


def _record(out: dict, keys) -> dict:
    return {k: float(out[k].detach()) for k in keys}


# ------------------------------------------------------------------------------- VQ-VAE
def train_vqvae(buffer: FrameSource, cfg: VQTrainConfig | dict, out_dir: str | Path) -> VQVAE:
    """Train a VQ-VAE on the `pixels` of a frame buffer; checkpoint at `out_dir/vqvae.pt`."""
    cfg = _as_cfg(VQTrainConfig, cfg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "vqvae.pt"
    pixels = frames_view(buffer).get("pixels", default=None)
    if pixels is None or pixels.shape[0] == 0:
        raise ValueError("the buffer must hold at least one frame with a 'pixels' entry")
    torch.manual_seed(cfg.seed)
    model = VQVAE(VQVAEConfig(**cfg.vqvae)).train()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    step, history = 0, []
    stored_cfg = asdict(cfg)
    if cfg.resume and ckpt_path.exists():
        ck = _load(ckpt_path, "vqvae")
        _check_compatible(ckpt_path, {**ck["config"], "method": "vqvae"}, {**stored_cfg, "method": "vqvae"})
        _load_weights(model, ck["model"], ckpt_path)
        opt.load_state_dict(ck["optim"])
        gen.set_state(ck["rng"]["sample"])
        torch.set_rng_state(ck["rng"]["torch"])
        step, history = ck["step"], ck["history"]

    def save() -> None:
        _atomic_save(
            {"kind": "vqvae", "config": stored_cfg, "model_cfg": asdict(model.cfg), "step": step,
             "model": model.state_dict(), "optim": opt.state_dict(), "history": history,
             "rng": {"sample": gen.get_state(), "torch": torch.get_rng_state()}},
            ckpt_path,
        )

    keys = ("loss", "recon_loss", "codebook_loss", "commitment_loss", "perplexity", "code_usage")
    while step < cfg.steps:
        idx = torch.randint(0, pixels.shape[0], (cfg.batch_size,), generator=gen)
        out = model(pixels[idx])
        _check_finite(out["loss"], step, ckpt_path)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        step += 1
        history.append({"step": step, **_record(out, keys)})
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save()
    return model.eval()


def load_vqvae(path: str | Path) -> VQVAE:
    path = Path(path)
    ck = _load(path, "vqvae")
    model = VQVAE(VQVAEConfig(**ck["model_cfg"]))
    _load_weights(model, ck["model"], path)
    return model.eval()


# ------------------------------------------------------------------------------- policy
def make_mask_transform(cfg: PolicyTrainConfig, generator: torch.Generator | None = None):
    """The per-method mask: SEMI/OREO semantic masks, dropout, or None (sw, cnn)."""
    if cfg.method in ("semi", "oreo"):
        return SemanticMaskTransform(cfg.num_codes, cfg.mask_prob, cfg.num_masks, generator=generator)
    if cfg.method == "dropout":
        return RandomDropoutTransform(cfg.mask_prob, cfg.num_masks, generator=generator)
    return None


def _prepare(batch: TensorDictBase, method: str) -> TensorDictBase:
    """Single-frame methods read `[B, 1, ...]` sequences (n_s=1) as plain frames."""
    if method not in ("oreo", "cnn"):
        return batch
    keys = ("pixels",) if method == "cnn" else ("latent", "codes")
    for k in keys:
        if k not in batch.keys():
            raise KeyError(f"method {method!r} needs {k!r} in the batch; got {sorted(batch.keys())}")
        v = batch.get(k)
        feat = 3 if k != "codes" else 2
        if v.ndim == batch.batch_dims + feat + 1:
            if v.shape[batch.batch_dims] != 1:
                raise ValueError(f"method {method!r} is single-frame: build the sampler with n_s=1")
            batch.set(k, v.squeeze(batch.batch_dims))
    return batch


def train_policy(
    seq_source: SequenceSource, cfg: PolicyTrainConfig | dict, out_dir: str | Path
) -> tuple[torch.nn.Module, list[dict]]:
    """BC training for `cfg.method`; checkpoint at `out_dir/policy_<method>.pt`.

    `seq_source.sample(batch_size)` must return a batch like `SequenceSampler`'s
    (latent/codes sequences for latent methods, `pixels` with n_s=1 for `cnn`, plus
    `speed` and `action`). If it has a `generator` attribute it is replaced by a seeded one
    so that resuming reproduces the batches.
    """
    cfg = _as_cfg(PolicyTrainConfig, cfg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / f"policy_{cfg.method}.pt"
    torch.manual_seed(cfg.seed)
    policy = make_policy(cfg.method, **cfg.policy)
    loss_mod = SEMIBCLoss(policy)
    opt = torch.optim.Adam(loss_mod.parameters(), lr=cfg.lr)
    mask_gen = torch.Generator().manual_seed(cfg.seed + 1)
    mask = make_mask_transform(cfg, mask_gen)
    sample_gen = torch.Generator().manual_seed(cfg.seed + 2)
    if hasattr(seq_source, "generator"):
        seq_source.generator = sample_gen
    step, history = 0, []
    stored_cfg = asdict(cfg)
    if cfg.resume and ckpt_path.exists():
        ck = _load(ckpt_path, "policy")
        _check_compatible(ckpt_path, ck["config"], stored_cfg)
        _load_weights(policy, ck["model"], ckpt_path)
        opt.load_state_dict(ck["optim"])
        mask_gen.set_state(ck["rng"]["mask"])
        sample_gen.set_state(ck["rng"]["sample"])
        torch.set_rng_state(ck["rng"]["torch"])
        step, history = ck["step"], ck["history"]

    def save() -> None:
        _atomic_save(
            {"kind": "policy", "config": stored_cfg, "step": step, "model": policy.state_dict(),
             "optim": opt.state_dict(), "history": history,
             "rng": {"mask": mask_gen.get_state(), "sample": sample_gen.get_state(),
                     "torch": torch.get_rng_state()}},
            ckpt_path,
        )

    keys = ("loss", "loss_throttle", "loss_brake", "loss_steer")
    while step < cfg.steps:
        batch = _prepare(seq_source.sample(cfg.batch_size), cfg.method)
        if mask is not None:
            batch = mask(batch)
        out = loss_mod(batch)
        _check_finite(out["loss"], step, ckpt_path)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        step += 1
        history.append({"step": step, **_record(out, keys)})
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            save()
    return policy, history


def load_policy(path: str | Path, expected_method: str | None = None) -> torch.nn.Module:
    """Rebuild a trained policy from its checkpoint (config + weights)."""
    path = Path(path)
    ck = _load(path, "policy")
    method = ck["config"]["method"]
    if expected_method is not None and method != expected_method:
        raise ValueError(f"checkpoint {path} holds a {method!r} policy, expected {expected_method!r}")
    policy = make_policy(method, **ck["config"]["policy"])
    _load_weights(policy, ck["model"], path)
    return policy
