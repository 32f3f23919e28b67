"""BC policy training (paper Eq. 2, Algorithm 1 second loop): masked sequences, Adam, resumable.

Each batch is a set of sequences (``SequenceSampler``), masked by the method's transform (the
method registry), scored by ``SEMIBCLoss``. What both loops guarantee (checkpoints, resume,
NaN stop, monitoring) is in the package docstring of ``semi_torchrl.trainers``.

Fine-tuning methods (``Method.finetune_encoder``, published OREO): the batch holds ``pixels``
and the *frozen* pretrained quantiser's cached ``codes``; a trainable copy of the pretrained
VQ-VAE computes ``latent`` with gradients, the mask uses the cached codes, and one optimiser
steps policy + encoder. The checkpoint then holds that fine-tuned VQ-VAE (``"vqvae"``), so
it alone is enough to evaluate (``load_policy_vqvae``).

Checkpoint layout (``policy_<method>.pt``): the *last* state at the top level (``model``,
``vqvae``, ``optim``, RNGs: what a resume restores) and ``"best"``: ``{"step", "val_loss",
"model", ("vqvae")}``, the weights of the lowest held-out validation loss so far (= the last
ones, ``val_loss`` None, without a val source). ``load_policy`` / ``load_policy_vqvae``
return the best weights by default: the evaluation uses the checkpoint chosen on held-out
validation loss, never on evaluation routes. With ``ema_decay > 0`` the top-level weights and
``best`` are those of the weights' moving average (``trainers/averaging.py``) and ``"train"``
holds the raw ones the optimiser steps (what a resume restores). Loading: ``trainers/loading.py``.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase

from semi_torchrl.envs.expert import EXPERT_STATE_DIM
from semi_torchrl.methods import Method, get_method, make_policy
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig
from semi_torchrl.objectives.bc import LOSS_FUNCTIONS, SEMIBCLoss
from semi_torchrl.trainers._device import (
    check_device,
    cpu_state,
    device_rng_state,
    set_device_rng_state,
    to_device,
)
from semi_torchrl.trainers._loop import _check_every, _due, _record
from semi_torchrl.trainers.averaging import WeightEMA, check_ema_decay
from semi_torchrl.trainers.checkpoint import (
    as_config,
    atomic_save,
    check_compatible,
    check_finite,
    load_checkpoint,
    load_weights,
    plain,
)
from semi_torchrl.trainers.export import export_checkpoint
from semi_torchrl.trainers.monitor import TrainMonitor, make_logger, val_subset, val_summary

__all__ = ["PolicyTrainConfig", "train_policy",
           "make_mask_transform"]

CPU = torch.device("cpu")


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
    # Table 1 has 0.6 (the paper preset and table2's presets pin it). 0.3 is the recipes'
    # default: the main job at 0.3 drives `central` at 82.1 / 74.8 % of the expert on two draws,
    # against 68.0 / 61.1 at 0.6 (Totals +14.5 / -3.7 driving score; benchmarks/results/evidence_mask_prob.md).
    mask_prob: float = 0.3
    # Kept latents x 1/(1 - p) under a mask (dropout's and OREO's code's convention)? Off: a
    # semantic mask drops whole regions coherently, so the masked inputs never show the test
    # input's scale; with it on, SEMI crawled (11.6 vs 23.9 km/h; docs/DESIGN.md, "Masking").
    mask_rescale: bool = False
    # Which frame's codes choose what a semantic mask hides: first_frame (paper §3.2: masks
    # "based on ... the sequence's first image") or per_frame (each frame's own codes).
    mask_reference: str = "first_frame"
    num_codes: int = VQVAEConfig.num_codes  # must match the VQ-VAE's (Table 1: 128)
    seed: int = 0
    ckpt_every: int = 500
    resume: bool = True
    log_every: int = 50  # logger: windowed means every N steps
    val_every: int = 250  # validation every N steps (and at the last), when a val source is given
    val_size: int = 1024  # held-out sequences scored (a fixed subset)
    weight_decay: float = 0.0  # > 0: AdamW with this decoupled weight decay; 0: plain Adam
    # > 0: the policy also predicts the expert's privileged state (`expert_state`, a dataset
    # key) from its compressed features, this weight on that MSE (objectives/bc.py); 0: off.
    aux_weight: float = 0.0
    loss_function: str = "mse"  # per-head error: mse (Eq. 2) | l1 (the median; CILRS) | smooth_l1
    ema_decay: float = 0.0  # > 0: validate and save an EMA of the weights (trainers/averaging.py)
    device: str = "cpu"  # cpu, cuda or cuda:N: where the policy (+ encoder), batches, loss run
    policy: dict = field(default_factory=dict)  # make_policy kwargs

    def __post_init__(self) -> None:
        get_method(self.method)  # a clear error naming the valid methods
        check_ema_decay(self.ema_decay)
        check_device(self.device)
        for name, allowed in (("loss_function", LOSS_FUNCTIONS), ("mask_reference", ("first_frame", "per_frame"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        for name in ("weight_decay", "aux_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.aux_weight > 0 and not get_method(self.method).needs_vqvae:
            raise ValueError(f"aux_weight > 0 needs a latent policy (SEMINet); {self.method!r} has none")


class SequenceSource(Protocol):
    def sample(self, batch_size: int) -> TensorDictBase: ...


class ValSource(Protocol):
    """What validation needs of a `SequenceSampler`: its end frames and a gather."""

    end_indices: torch.Tensor

    def gather(self, end_idx: torch.Tensor) -> TensorDictBase: ...


def make_mask_transform(cfg: PolicyTrainConfig, generator: torch.Generator | None = None):
    """The method's training mask (semantic, dropout, or None: see the method registry)."""
    return get_method(cfg.method).make_mask(cfg.num_codes, cfg.mask_prob, cfg.num_masks, generator,
                                            rescale=cfg.mask_rescale, reference=cfg.mask_reference)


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


def _encode(batch: TensorDictBase, encoder: VQVAE | None) -> TensorDictBase:
    """A fine-tuning method's ``latent``: the trainable encoder on the batch's pixels (with
    gradients when enabled); the cached ``codes`` stay as they are (the masks' source)."""
    if encoder is None:
        return batch
    pixels = batch.get("pixels").to(next(encoder.parameters()).device)
    batch.set("latent", encoder.encode(pixels))
    return batch.exclude("pixels")


def _trainable_encoder(m: Method, vqvae: VQVAE | None) -> VQVAE | None:
    """A CPU copy of the pretrained VQ-VAE for a fine-tuning method (the caller's is untouched;
    the loop moves the copy to its device)."""
    if not m.finetune_encoder:
        return None
    if not isinstance(vqvae, VQVAE):
        got = "none" if vqvae is None else type(vqvae).__name__
        raise ValueError(f"method {m.name!r} fine-tunes the VQ-VAE encoder with the policy: pass "
                         f"vqvae=<the pretrained VQVAE> to train_policy (got {got})")
    enc = VQVAE(VQVAEConfig(**asdict(vqvae.cfg)))
    enc.load_state_dict(vqvae.state_dict())
    return enc


def _optimizer(params: list[torch.nn.Parameter], cfg: PolicyTrainConfig) -> torch.optim.Optimizer:
    """Plain Adam at ``weight_decay=0`` (earlier results unchanged), AdamW otherwise."""
    if cfg.weight_decay > 0:
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.Adam(params, lr=cfg.lr)


def _snapshot(step: int, val_loss: float | None, policy: torch.nn.Module,
              encoder: VQVAE | None, *, copy: bool = True) -> dict:
    """A ``{"step", "val_loss", "model", ("vqvae")}`` weight record (the checkpoint's best or
    last) with CPU tensors; ``copy=False`` shares the live tensors when they are on the CPU
    (a tensor saved twice is stored once)."""
    def sd(m: torch.nn.Module) -> dict:
        state = m.state_dict()
        if copy:  # a CPU copy: a best snapshot never holds accelerator memory
            return {k: v.detach().to("cpu", copy=True) for k, v in state.items()}
        return cpu_state(state, next(m.parameters()).device)

    out = {"step": step, "val_loss": val_loss, "model": sd(policy)}
    if encoder is not None:
        out["vqvae"] = sd(encoder)
    return out


def _better(val_loss: float, best: dict | None) -> bool:
    """First strict minimum wins, as in ``val_summary``; a non-finite best is always beaten."""
    if best is None or best.get("val_loss") is None:
        return True
    old = best["val_loss"]
    return math.isfinite(val_loss) and (not math.isfinite(old) or val_loss < old)


def _with_defaults(stored: dict) -> dict:
    """Fields a checkpoint predates (e.g. ``weight_decay``) take their defaults: those are the
    settings it was trained with, so it still resumes."""
    return {**asdict(PolicyTrainConfig()), **stored}


@torch.no_grad()
def _policy_val(loss_mod: SEMIBCLoss, policy, val_source: ValSource, end_idx: torch.Tensor,
                method: str, chunk: int = 256, encoder: VQVAE | None = None,
                device: torch.device = CPU) -> dict[str, float]:
    """Eq. 2 on held-out sequences, *unmasked* (what the policy sees when it drives).

    Masked methods read `masked_latent`; here it is the plain latent, as at evaluation.
    A fine-tuning method's latent comes from its current fine-tuned ``encoder``. Batches are
    gathered on the CPU and scored on ``device``.
    """
    was = loss_mod.training
    loss_mod.eval()
    sums: dict[str, float] = defaultdict(float)
    for start in range(0, end_idx.numel(), chunk):
        batch = _prepare(val_source.gather(end_idx[start : start + chunk]), method)
        batch = _encode(to_device(batch, device), encoder)
        if policy.obs_key not in batch.keys() and "latent" in batch.keys():
            batch.set(policy.obs_key, batch.get("latent"))
        out = loss_mod(batch)
        if "loss_aux" in out.keys():  # the checkpoint is chosen on Eq. 2 alone, as for every method
            out["loss"] = out["loss"] - loss_mod.aux_weight * out["loss_aux"]
        n = batch.batch_size[0]
        for k in (k for k in out.keys() if k in _POLICY_KEYS or k == "loss_aux"):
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
    vqvae: VQVAE | None = None,
    logger: str | Any | None = "csv",
    progress: bool = True,
) -> tuple[torch.nn.Module, list[dict]]:
    """BC training for `cfg.method`; checkpoint at `out_dir/policy_<method>.pt`.

    `seq_source.sample(batch_size)` must return a batch like `SequenceSampler`'s with the
    method's `frame_keys` (latent/codes sequences for latent methods, `pixels` + cached
    `codes` for a fine-tuning method, `pixels` with n_s=1 for `cnn`), plus `speed` and
    `action`. If it has a `generator` attribute it is replaced by a seeded one so that
    resuming reproduces the batches. `val_source` (a `SequenceSampler` over held-out
    episodes) adds `val_loss`, `val_loss_<head>` to the history every `val_every` steps
    and picks the checkpoint's ``"best"`` weights. `vqvae`: the pretrained VQ-VAE, required
    by a fine-tuning method (a copy of it is trained; ignored otherwise). `logger`: "csv",
    "tensorboard", "wandb", "mlflow", "none"/None or a TorchRL `Logger`. Returns the *last*
    policy (on the CPU, as `load_policy` gives it, whatever `cfg.device` trained it) and the
    history; the fine-tuned VQ-VAE is `load_policy_vqvae(checkpoint, which="last")`.
    """
    cfg = as_config(PolicyTrainConfig, cfg)
    _check_every(cfg)
    device = check_device(cfg.device)
    encoder = _trainable_encoder(get_method(cfg.method), vqvae)
    if encoder is not None:
        encoder.to(device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / f"policy_{cfg.method}.pt"
    torch.manual_seed(cfg.seed)
    # Built on the CPU (the same initial weights on every device), moved before the loss
    # wraps its parameters, so the optimiser and the returned policy share them.
    if cfg.aux_weight > 0:  # the head's width is the state's (stored in the config: load_policy rebuilds it)
        cfg.policy = {**cfg.policy, "aux_dim": EXPERT_STATE_DIM}
    policy = make_policy(cfg.method, **cfg.policy).to(device)
    loss_mod = SEMIBCLoss(policy, aux_weight=cfg.aux_weight, loss_function=cfg.loss_function)
    keys = _POLICY_KEYS + (("loss_aux",) if cfg.aux_weight > 0 else ())
    params = [*loss_mod.parameters(), *(encoder.encoder.parameters() if encoder is not None else ())]
    opt = _optimizer(params, cfg)
    ema = WeightEMA(policy, encoder, cfg.ema_decay) if cfg.ema_decay else None
    mask_gen = torch.Generator().manual_seed(cfg.seed + 1)
    mask = make_mask_transform(cfg, mask_gen)
    sample_gen = torch.Generator().manual_seed(cfg.seed + 2)
    if hasattr(seq_source, "generator"):
        seq_source.generator = sample_gen
    val_idx = None
    if val_source is not None:
        ends = torch.as_tensor(val_source.end_indices)
        val_idx = ends[val_subset(ends.numel(), cfg.val_size, cfg.seed + 3)]
    step, history, best = 0, [], None
    stored_cfg = asdict(cfg)
    # the head output the net was built with, stored explicitly (a later default change must
    # not change how an old checkpoint loads)
    stored_cfg["policy"] = {**stored_cfg["policy"], "head_output": policy.module.tail.heads.output}
    if cfg.resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path, "policy")
        check_compatible(ckpt_path, _with_defaults(ck["config"]), stored_cfg)
        train = ck.get("train") or ck  # an EMA run keeps the raw weights it trains apart
        load_weights(policy, train["model"], ckpt_path)
        if encoder is not None:
            _resume_encoder(encoder, train, ckpt_path)
        if ema is not None:
            load_weights(ema.policy, ck["model"], ckpt_path)
            if ema.encoder is not None:
                _resume_encoder(ema.encoder, ck, ckpt_path)
            ema.set_n_averaged(ck["ema_n"])
        opt.load_state_dict(ck["optim"])
        mask_gen.set_state(ck["rng"]["mask"])
        sample_gen.set_state(ck["rng"]["sample"])
        torch.set_rng_state(ck["rng"]["torch"])
        set_device_rng_state(ck["rng"], device)
        step, history = ck["step"], ck["history"]
        if (ck.get("best") or {}).get("val_loss") is not None:
            best = ck["best"]

    def save() -> None:
        last = _snapshot(step, None, *_saved(), copy=False)
        ck = {"kind": "policy", "config": stored_cfg, "step": step, "model": last["model"],
              "optim": cpu_state(opt.state_dict(), device), "history": history,
              "val": val_summary(history), "best": best if best is not None else last,
              "rng": {"mask": mask_gen.get_state(), "sample": sample_gen.get_state(),
                      "torch": torch.get_rng_state(), **device_rng_state(device)}}
        if encoder is not None:
            ck["vqvae"] = {"model_cfg": asdict(encoder.cfg), "model": last["vqvae"]}
        if ema is not None:
            raw = _snapshot(step, None, policy, encoder, copy=False)
            ck["train"], ck["ema_n"] = {"model": raw["model"]}, ema.n_averaged()
            if encoder is not None:
                ck["train"]["vqvae"] = {"model_cfg": asdict(encoder.cfg), "model": raw["vqvae"]}
        atomic_save(ck, ckpt_path)
        export_checkpoint(ck, ckpt_path)  # pretrained/policy_<method>/: trainers/export.py

    def _saved() -> tuple[torch.nn.Module, VQVAE | None]:
        """The weights validated and saved: the EMA's, else the trained ones."""
        return (ema.policy, ema.encoder) if ema is not None else (policy, encoder)

    log = make_logger(logger, out_dir / "logs", f"policy_{cfg.method}")
    with TrainMonitor(f"policy {cfg.method}", cfg.steps, step, progress=progress, logger=log,
                      log_every=cfg.log_every) as mon:
        while step < cfg.steps:
            batch = _prepare(seq_source.sample(cfg.batch_size), cfg.method)
            batch = _encode(to_device(batch, device), encoder)
            if mask is not None:  # its generator stays on the CPU: the same masks on every device
                batch = mask(batch)
            out = loss_mod(batch)
            check_finite(out["loss"], step, ckpt_path)
            opt.zero_grad()
            out["loss"].backward()
            opt.step()
            if ema is not None:
                ema.update(policy, encoder)
            step += 1
            history.append({"step": step, **_record(out, keys)})
            mon.step(step, history[-1])
            if val_idx is not None and _due(step, cfg.val_every, cfg.steps):
                vp, ve = _saved()
                vloss = loss_mod if ema is None else SEMIBCLoss(vp, aux_weight=cfg.aux_weight,
                                                                loss_function=cfg.loss_function)
                rec = _policy_val(vloss, vp, val_source, val_idx, cfg.method, encoder=ve, device=device)
                history[-1].update(rec)
                mon.validation(step, rec)
                if _better(rec["val_loss"], best):
                    best = _snapshot(step, rec["val_loss"], vp, ve)
            if _due(step, cfg.ckpt_every, cfg.steps):
                save()
    return _saved()[0].cpu(), history


def _resume_encoder(encoder: VQVAE, ck: dict, path: Path) -> None:
    """Restore the fine-tuned VQ-VAE of a resumed run (its architecture must match)."""
    vq = ck.get("vqvae")
    if vq is None:
        raise ValueError(f"checkpoint {path} holds no fine-tuned VQ-VAE (trained before "
                         f"{ck['config']['method']!r} fine-tuned its encoder?): use a new out_dir")
    if plain(vq["model_cfg"]) != plain(asdict(encoder.cfg)):
        raise ValueError(f"checkpoint {path} fine-tuned a VQ-VAE with config {vq['model_cfg']}, "
                         f"but the given vqvae has {asdict(encoder.cfg)}")
    load_weights(encoder, vq["model"], path)
