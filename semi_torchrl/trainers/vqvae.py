"""VQ-VAE training (paper Eq. 1, Algorithm 1 first loop): random frames, Adam, resumable.

What both loops guarantee (checkpoints, resume, NaN stop, monitoring) is in the package
docstring of ``semi_torchrl.trainers``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from semi_torchrl.data.sequences import FrameSource, frames_view
from semi_torchrl.envs.bev import CLASS_NAMES
from semi_torchrl.modules.semantics import class_confusion, code_semantics, palette_classes
from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig
from semi_torchrl.trainers._device import (
    check_device,
    cpu_state,
    device_rng_state,
    set_device_rng_state,
    to_device,
)
from semi_torchrl.trainers._loop import _check_every, _due, _record
from semi_torchrl.trainers.checkpoint import (
    RESUMABLE,
    as_config,
    atomic_save,
    check_compatible,
    check_finite,
    load_checkpoint,
    load_weights,
)
from semi_torchrl.trainers.export import export_checkpoint, load_exported_vqvae
from semi_torchrl.trainers.monitor import TrainMonitor, make_logger, val_subset, val_summary
from semi_torchrl.utils.io import write_json_atomic

__all__ = ["VQTrainConfig", "train_vqvae", "load_vqvae"]


LR_SCHEDULES = ("constant", "cosine")


def scheduled_lr(lr: float, schedule: str, step: int, steps: int) -> float:
    """The learning rate of training step `step` (0-based) of `steps`."""
    if schedule == "cosine":
        return lr * 0.5 * (1.0 + math.cos(math.pi * step / max(steps, 1)))
    return lr


@dataclass
class VQTrainConfig:
    """VQ-VAE training settings; these defaults are the recipes' defaults (YAML presets
    only override them)."""

    steps: int = 3000  # vehicle recall 0.88 at 1500 steps, 0.97 at 3000 (target: >= 0.9)
    batch_size: int = 32
    lr: float = 1e-3
    lr_schedule: str = "constant"  # constant | cosine: lr * (1 + cos(pi * step / steps)) / 2
    seed: int = 0
    ckpt_every: int = 250
    resume: bool = True
    log_every: int = 50  # logger: windowed means every N steps
    val_every: int = 250  # validation every N steps (and at the last), when a val buffer is given
    val_size: int = 512  # held-out frames scored (a fixed subset)
    # frames drawn with weight 1 + oversample * (their vehicle/brake-light pixel share / the mean)
    oversample: float = 1.0
    probe_mask_prob: float = 0.6  # mask rate of the removal measurement (Table 1; the recipes train at 0.3)
    device: str = "cpu"  # cpu, cuda or cuda:N: where the model, batches and validation run
    vqvae: dict = field(default_factory=dict)  # VQVAEConfig overrides

    def __post_init__(self) -> None:
        check_device(self.device)
        if self.oversample < 0:
            raise ValueError(f"oversample must be >= 0, got {self.oversample}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if not 0.0 <= self.probe_mask_prob <= 1.0:
            raise ValueError(f"probe_mask_prob must be in [0, 1], got {self.probe_mask_prob}")


_VQ_KEYS = ("loss", "recon_loss", "codebook_loss", "commitment_loss", "perplexity", "code_usage")


@torch.no_grad()
def _vqvae_val(model: VQVAE, pixels: torch.Tensor, chunk: int = 256) -> dict[str, float]:
    """Held-out loss terms (frame-weighted means) and the code statistics of all val frames."""
    was = model.training
    model.eval()
    sums: dict[str, float] = {"loss": 0.0, "recon_loss": 0.0}
    counts = torch.zeros(model.cfg.num_codes, device=pixels.device)
    conf = torch.zeros(len(CLASS_NAMES), len(CLASS_NAMES), dtype=torch.long)  # pixels: input x decoded class
    with torch.no_grad():
        for start in range(0, pixels.shape[0], chunk):
            batch = pixels[start : start + chunk]
            out = model(batch)
            n = out["codes"].shape[0]
            for k in sums:
                sums[k] += float(out[k]) * n
            counts += torch.bincount(out["codes"].flatten(), minlength=model.cfg.num_codes).float()
            if batch.dtype == torch.uint8:  # palette images: score each semantic class
                conf += class_confusion(batch, out["recon"].clamp(0, 1)).cpu()
    model.train(was)
    probs = counts / counts.sum()
    rec = {f"val_{k}": v / pixels.shape[0] for k, v in sums.items()}
    rec["val_perplexity"] = float(torch.exp(-(probs * torch.log(probs + 1e-10)).sum()))
    rec["val_code_usage"] = float((probs > 0).float().mean())
    hit, real, decoded = conf.diag().tolist(), conf.sum(1).tolist(), conf.sum(0).tolist()
    rec.update({f"val_recall_{k}": hit[i] / real[i] for i, k in enumerate(CLASS_NAMES) if real[i] > 0})
    rec.update({f"val_precision_{k}": hit[i] / decoded[i] for i, k in enumerate(CLASS_NAMES)
                if real[i] > 0 and decoded[i] > 0})
    return rec


OBJECT_CLASSES = ("vehicle", "brake_light")  # what oversampling favours: small, rare, moving


@torch.no_grad()
def class_shares(pixels: torch.Tensor, chunk: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
    """(pixel share of each class over all frames ``[K]``, each frame's object-pixel share ``[N]``)."""
    counts = torch.zeros(len(CLASS_NAMES))
    obj = torch.zeros(pixels.shape[0])
    ids = torch.tensor([CLASS_NAMES.index(c) for c in OBJECT_CLASSES])
    for start in range(0, pixels.shape[0], chunk):
        c = palette_classes(pixels[start : start + chunk])
        counts += torch.bincount(c.flatten(), minlength=len(CLASS_NAMES)).float()
        obj[start : start + chunk] = torch.isin(c, ids).flatten(1).float().mean(1)
    return counts / counts.sum(), obj


def write_vqvae_metrics(out_dir: Path, history: list[dict[str, Any]],
                        extra: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """``metrics.json`` next to ``vqvae.pt``: the last validation's per-class recall and losses.

    ``{"step": …, "recall": {"vehicle": …, "ego": …, "route": …, …}, "val_recon_loss": …}``;
    None (nothing written) when the run had no validation.
    """
    last = next((h for h in reversed(history) if "val_recon_loss" in h), None)
    if last is None:
        return None
    metrics = {"step": last["step"], "val_recon_loss": last["val_recon_loss"],
               "val_perplexity": last.get("val_perplexity"),
               "recall": {k[len("val_recall_"):]: v for k, v in last.items() if k.startswith("val_recall_")},
               # share of the pixels decoded as a class that are of that class (false objects)
               "precision": {k[len("val_precision_"):]: v for k, v in last.items()
                             if k.startswith("val_precision_")},
               **(extra or {})}
    write_json_atomic(out_dir / "metrics.json", metrics)
    return metrics


def train_vqvae(
    buffer: FrameSource,
    cfg: VQTrainConfig | dict,
    out_dir: str | Path,
    *,
    val_buffer: FrameSource | None = None,
    logger: str | Any | None = "csv",
    progress: bool = True,
) -> VQVAE:
    """Train a VQ-VAE on the `pixels` of a frame buffer; checkpoint at `out_dir/vqvae.pt`.

    `val_buffer` (held-out frames) adds `val_recon_loss`, `val_perplexity`, ... to the
    history every `val_every` steps. `logger`: "csv", "tensorboard", "wandb", "mlflow",
    "none"/None or a TorchRL `Logger`. Steps and validation run on `cfg.device`; the frames stay where they
    are (batches are moved), and the returned model is on the CPU, as `load_vqvae` gives it.
    """
    cfg = as_config(VQTrainConfig, cfg)
    device = check_device(cfg.device)
    _check_every(cfg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "vqvae.pt"
    pixels = frames_view(buffer).get("pixels", default=None)
    if pixels is None or pixels.shape[0] == 0:
        raise ValueError("the buffer must hold at least one frame with a 'pixels' entry")
    val_pixels = None
    if val_buffer is not None:
        vp = frames_view(val_buffer).get("pixels", default=None)
        if vp is None or vp.shape[0] == 0:
            raise ValueError("val_buffer must hold at least one frame with a 'pixels' entry")
        val_pixels = vp[val_subset(vp.shape[0], cfg.val_size, cfg.seed + 3)].clone()
    val_on_device = to_device(val_pixels, device) if val_pixels is not None else None
    torch.manual_seed(cfg.seed)
    model = VQVAE(VQVAEConfig(**cfg.vqvae)).train()
    frame_w = None
    if pixels.dtype == torch.uint8:  # palette frames: class weights and object oversampling
        share, obj = class_shares(pixels)
        if model.palette:
            model.set_class_weights(share)  # (a resumed run loads the same from its state)
        if cfg.oversample > 0 and obj.sum() > 0:
            frame_w = 1.0 + cfg.oversample * obj / obj.mean()
    model.to(device)  # initialised on the CPU: the same initial weights on every device
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    step, history = 0, []
    stored_cfg = asdict(cfg)
    if cfg.resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path, "vqvae")
        stored = {"lr_schedule": "constant", **ck["config"]}  # checkpoints from before the key
        scheduled = cfg.lr_schedule != "constant"  # its rates depend on steps: steps must match
        check_compatible(ckpt_path, {**stored, "method": "vqvae"}, {**stored_cfg, "method": "vqvae"},
                         resumable=RESUMABLE - {"steps"} if scheduled else RESUMABLE,
                         why=f"lr_schedule={cfg.lr_schedule!r} sets each step's rate from steps; keep "
                             f"steps={stored['steps']}, or start a new out_dir" if scheduled else "")
        load_weights(model, ck["model"], ckpt_path)
        opt.load_state_dict(ck["optim"])
        gen.set_state(ck["rng"]["sample"])
        torch.set_rng_state(ck["rng"]["torch"])
        set_device_rng_state(ck["rng"], device)
        step, history = ck["step"], ck["history"]

    def save() -> None:
        ck = {"kind": "vqvae", "config": stored_cfg, "model_cfg": asdict(model.cfg), "step": step,
              "model": cpu_state(model.state_dict(), device),
              "optim": cpu_state(opt.state_dict(), device), "history": history,
              "val": val_summary(history),
              "rng": {"sample": gen.get_state(), "torch": torch.get_rng_state(),
                      **device_rng_state(device)}}
        atomic_save(ck, ckpt_path)
        export_checkpoint(ck, ckpt_path)  # pretrained/vqvae/: trainers/export.py

    log = make_logger(logger, out_dir / "logs", "vqvae")
    with TrainMonitor("vqvae", cfg.steps, step, progress=progress, logger=log,
                      log_every=cfg.log_every) as mon:
        while step < cfg.steps:
            idx = (torch.randint(0, pixels.shape[0], (cfg.batch_size,), generator=gen) if frame_w is None
                   else torch.multinomial(frame_w, cfg.batch_size, replacement=True, generator=gen))
            for group in opt.param_groups:
                group["lr"] = scheduled_lr(cfg.lr, cfg.lr_schedule, step, cfg.steps)
            out = model(to_device(pixels[idx], device))
            check_finite(out["loss"], step, ckpt_path)
            opt.zero_grad()
            out["loss"].backward()
            opt.step()
            step += 1
            history.append({"step": step, **_record(out, _VQ_KEYS)})
            mon.step(step, history[-1])
            if val_pixels is not None and _due(step, cfg.val_every, cfg.steps):
                history[-1].update(_vqvae_val(model, val_on_device))
                mon.validation(step, {k: v for k, v in history[-1].items() if k.startswith("val_")})
            if _due(step, cfg.ckpt_every, cfg.steps):
                save()
    model.cpu()  # the code-semantics probe below and every caller work on the CPU
    extra = {}
    if val_pixels is not None and val_pixels.dtype == torch.uint8:
        model.eval()
        extra["semantics"] = code_semantics(
            model.codes(val_pixels), val_pixels, model.cfg.num_codes, mask_prob=cfg.probe_mask_prob,
            generator=torch.Generator().manual_seed(cfg.seed + 5))
        extra["class_weights"] = dict(zip(CLASS_NAMES, model.class_weights.tolist(), strict=True))
    write_vqvae_metrics(out_dir, history, extra)
    return model.eval()


# What a checkpoint from before the palette cross-entropy was (its config lacks these fields):
# the MSE objective with the transposed-conv decoder; its dead-code rule is gone (training-only,
# not needed to load).
_LEGACY = {"recon_loss": "mse", "decoder": "conv"}
_NEW_BUFFERS = ("class_weights", "quantizer.batches", "quantizer.last_used")


def load_vqvae(path: str | Path) -> VQVAE:
    """The VQ-VAE of a ``vqvae.pt`` (checkpoints written before the palette cross-entropy load as
    they were). Reads its pickle-free export instead when there is one (``trainers/export.py``);
    ``path`` may also name the export itself."""
    path = Path(path)
    if (exported := load_exported_vqvae(path)) is not None:
        return exported
    ck = load_checkpoint(path, "vqvae")
    cfg, state = dict(ck["model_cfg"]), dict(ck["model"])
    legacy = "recon_loss" not in cfg
    if legacy:
        cfg = {**_LEGACY, **{k: v for k, v in cfg.items() if k != "dead_code_threshold"}}
    model = VQVAE(VQVAEConfig(**cfg))
    if legacy:  # buffers it never had keep their initial values
        state = {**{k: v for k, v in model.state_dict().items() if k in _NEW_BUFFERS}, **state}
    load_weights(model, state, path)
    return model.eval()
