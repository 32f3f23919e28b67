"""BC policy training (paper Eq. 2, Algorithm 1 second loop): masked sequences, Adam, resumable.

Each batch is a set of sequences (``SequenceSampler``), masked by the method's transform (the
method registry), scored by ``SEMIBCLoss``. What both loops guarantee (checkpoints, resume,
NaN stop, monitoring) is in the package docstring of ``semi_torchrl.trainers``.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase

from semi_torchrl.methods import get_method, make_policy
from semi_torchrl.objectives.bc import SEMIBCLoss
from semi_torchrl.trainers._loop import _check_every, _due, _record
from semi_torchrl.trainers.checkpoint import (
    as_config,
    atomic_save,
    check_compatible,
    check_finite,
    load_checkpoint,
    load_weights,
)
from semi_torchrl.trainers.monitor import TrainMonitor, make_logger, val_subset, val_summary

__all__ = ["PolicyTrainConfig", "train_policy", "load_policy", "make_mask_transform"]


@dataclass
class PolicyTrainConfig:
    """BC training settings; these defaults are the recipes' defaults (YAML presets only
    override them)."""

    method: str = "semi"
    steps: int = 2500  # val loss plateaus after ~1k steps on 16-20k frames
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
    log_every: int = 50  # logger: windowed means every N steps
    val_every: int = 250  # validation every N steps (and at the last), when a val source is given
    val_size: int = 1024  # held-out sequences scored (a fixed subset)
    policy: dict = field(default_factory=dict)  # make_policy kwargs

    def __post_init__(self) -> None:
        get_method(self.method)  # a clear error naming the valid methods


class SequenceSource(Protocol):
    def sample(self, batch_size: int) -> TensorDictBase: ...


class ValSource(Protocol):
    """What validation needs of a `SequenceSampler`: its end frames and a gather."""

    end_indices: torch.Tensor

    def gather(self, end_idx: torch.Tensor) -> TensorDictBase: ...


def make_mask_transform(cfg: PolicyTrainConfig, generator: torch.Generator | None = None):
    """The method's training mask (semantic, dropout, or None: see the method registry)."""
    return get_method(cfg.method).make_mask(cfg.num_codes, cfg.mask_prob, cfg.num_masks, generator)


def _prepare(batch: TensorDictBase, method: str) -> TensorDictBase:
    """Single-frame methods read `[B, 1, ...]` sequences (n_s=1) as plain frames."""
    m = get_method(method)
    if m.sequence:
        return batch
    for k in m.frame_keys:
        if k not in batch.keys():
            raise KeyError(f"method {method!r} needs {k!r} in the batch; got {sorted(batch.keys())}")
        v = batch.get(k)
        feat = 3 if k != "codes" else 2
        if v.ndim == batch.batch_dims + feat + 1:
            if v.shape[batch.batch_dims] != 1:
                raise ValueError(f"method {method!r} is single-frame: build the sampler with n_s=1")
            batch.set(k, v.squeeze(batch.batch_dims))
    return batch


@torch.no_grad()
def _policy_val(loss_mod: SEMIBCLoss, policy, val_source: ValSource, end_idx: torch.Tensor,
                method: str, chunk: int = 256) -> dict[str, float]:
    """Eq. 2 on held-out sequences, *unmasked* (what the policy sees when it drives).

    Masked methods read `masked_latent`; here it is the plain latent, as at evaluation.
    """
    was = loss_mod.training
    loss_mod.eval()
    sums: dict[str, float] = defaultdict(float)
    for start in range(0, end_idx.numel(), chunk):
        batch = _prepare(val_source.gather(end_idx[start : start + chunk]), method)
        if policy.obs_key not in batch.keys() and "latent" in batch.keys():
            batch.set(policy.obs_key, batch.get("latent"))
        out = loss_mod(batch)
        n = batch.batch_size[0]
        for k in _POLICY_KEYS:
            sums[k] += float(out[k]) * n
    loss_mod.train(was)
    return {f"val_{k}": v / end_idx.numel() for k, v in sums.items()}


_POLICY_KEYS = ("loss", "loss_throttle", "loss_brake", "loss_steer")


def train_policy(
    seq_source: SequenceSource,
    cfg: PolicyTrainConfig | dict,
    out_dir: str | Path,
    *,
    val_source: ValSource | None = None,
    logger: str | Any | None = "csv",
    progress: bool = True,
) -> tuple[torch.nn.Module, list[dict]]:
    """BC training for `cfg.method`; checkpoint at `out_dir/policy_<method>.pt`.

    `seq_source.sample(batch_size)` must return a batch like `SequenceSampler`'s
    (latent/codes sequences for latent methods, `pixels` with n_s=1 for `cnn`, plus
    `speed` and `action`). If it has a `generator` attribute it is replaced by a seeded one
    so that resuming reproduces the batches. `val_source` (a `SequenceSampler` over
    held-out episodes) adds `val_loss`, `val_loss_<head>` to the history every `val_every`
    steps (`train_monitor.val_summary(history)` gives best/last). `logger`: "csv",
    "tensorboard", "none"/None or a TorchRL `Logger`.
    """
    cfg = as_config(PolicyTrainConfig, cfg)
    _check_every(cfg)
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
    val_idx = None
    if val_source is not None:
        ends = torch.as_tensor(val_source.end_indices)
        val_idx = ends[val_subset(ends.numel(), cfg.val_size, cfg.seed + 3)]
    step, history = 0, []
    stored_cfg = asdict(cfg)
    if cfg.resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path, "policy")
        check_compatible(ckpt_path, ck["config"], stored_cfg)
        load_weights(policy, ck["model"], ckpt_path)
        opt.load_state_dict(ck["optim"])
        mask_gen.set_state(ck["rng"]["mask"])
        sample_gen.set_state(ck["rng"]["sample"])
        torch.set_rng_state(ck["rng"]["torch"])
        step, history = ck["step"], ck["history"]

    def save() -> None:
        atomic_save(
            {"kind": "policy", "config": stored_cfg, "step": step, "model": policy.state_dict(),
             "optim": opt.state_dict(), "history": history, "val": val_summary(history),
             "rng": {"mask": mask_gen.get_state(), "sample": sample_gen.get_state(),
                     "torch": torch.get_rng_state()}},
            ckpt_path,
        )

    log = make_logger(logger, out_dir / "logs", f"policy_{cfg.method}")
    with TrainMonitor(f"policy {cfg.method}", cfg.steps, step, progress=progress, logger=log,
                      log_every=cfg.log_every) as mon:
        while step < cfg.steps:
            batch = _prepare(seq_source.sample(cfg.batch_size), cfg.method)
            if mask is not None:
                batch = mask(batch)
            out = loss_mod(batch)
            check_finite(out["loss"], step, ckpt_path)
            opt.zero_grad()
            out["loss"].backward()
            opt.step()
            step += 1
            history.append({"step": step, **_record(out, _POLICY_KEYS)})
            mon.step(step, history[-1])
            if val_idx is not None and _due(step, cfg.val_every, cfg.steps):
                rec = _policy_val(loss_mod, policy, val_source, val_idx, cfg.method)
                history[-1].update(rec)
                mon.validation(step, rec)
            if _due(step, cfg.ckpt_every, cfg.steps):
                save()
    return policy, history


def load_policy(path: str | Path, expected_method: str | None = None) -> torch.nn.Module:
    """Rebuild a trained policy from its checkpoint (config + weights)."""
    path = Path(path)
    ck = load_checkpoint(path, "policy")
    method = ck["config"]["method"]
    if expected_method is not None and method != expected_method:
        raise ValueError(f"checkpoint {path} holds a {method!r} policy, expected {expected_method!r}")
    policy = make_policy(method, **ck["config"]["policy"])
    load_weights(policy, ck["model"], path)
    return policy
