"""Pickle-free model exports: ``config.json`` + ``model.safetensors`` beside each training checkpoint.

Why: a training checkpoint (``policy_<method>.pt``, ``vqvae.pt``) is a ``torch.save`` dict read
back with ``torch.load``: restricted to plain data (``weights_only``) but still the pickle format,
and it carries the optimiser and RNG states only a resume needs. The model others load follows
the Hugging Face / LeRobot convention instead (LeRobot's ``pretrained_model/``): a directory with
``config.json`` (what rebuilds the module) and ``model.safetensors`` (its tensors; the format holds
tensors and a JSON header only, so reading it runs no code). Resumable training state stays in the
pickled checkpoint on purpose: safetensors is for the model others load, not for resuming.

Layout, beside the checkpoint (``<out_dir>/pretrained/<checkpoint stem>/``)::

    policy_semi.pt                                training state (what a resume reads)
    pretrained/policy_semi/config.json            method, make_policy kwargs, seed, versions, hashes
    pretrained/policy_semi/model.safetensors      the policy's state dict: the best weights
    pretrained/policy_semi/vqvae.safetensors      a fine-tuning method's VQ-VAE (oreo) only
    pretrained/vqvae/config.json, model.safetensors   the VQ-VAE of vqvae.pt

``export_checkpoint`` writes it at every checkpoint save, right after the checkpoint, so it holds
what ``load_policy`` returns by default: a policy's best-validation weights (a VQ-VAE's last).
``config.json`` records the sha256 of each weight file and of the checkpoint it was exported from:
a loader given the checkpoint uses the export only when that record names the checkpoint as it is
now; otherwise (stale: a crash between the two writes; damaged) it warns and reads the checkpoint.

Atomicity: every byte is built in memory before a file is touched, so an encoding error changes
nothing; then each weight file is replaced atomically and ``config.json`` last, so a crash between
the files leaves a ``config.json`` whose hashes do not match them: found on load, never read as good.

Versions: ``format_version`` is this directory's layout; a newer one than this code reads is
refused, naming both (its keys may mean something else). ``code_version``/``git_commit`` (the
code that trained the weights) only warn when they differ (``checkpoint.check_version`` says why).
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from semi_torchrl.modules.vqvae import VQVAE, VQVAEConfig
from semi_torchrl.trainers.checkpoint import (
    CheckpointError,
    DamagedCheckpointError,
    check_version,
    checkpoint_sha256,
    git_commit,
    kind_error,
    load_checkpoint,
    load_weights,
    sidecar_path,
)
from semi_torchrl.utils import __version__
from semi_torchrl.utils.io import atomic_write

__all__ = ["CONFIG", "FORMAT", "FORMAT_VERSION", "MODEL", "VQVAE_FILE", "Export", "as_export_dir",
           "export_beside", "export_checkpoint", "export_dir", "export_pretrained",
           "load_exported_vqvae", "read_export", "serves_last", "tuples"]

FORMAT = "semi_torchrl.pretrained"
FORMAT_VERSION = 1  # bump only when a reader of the old layout would misread the new one
CONFIG, MODEL, VQVAE_FILE = "config.json", "model.safetensors", "vqvae.safetensors"
_FILES = (CONFIG, MODEL, VQVAE_FILE)
_REEXPORT = "restore it, or re-export it from its training checkpoint (trainers.export.export_pretrained)"


def export_dir(ckpt_path: str | Path) -> Path:
    """``runs/x/policy_semi.pt`` -> ``runs/x/pretrained/policy_semi``: where its export lives."""
    p = Path(ckpt_path)
    return p.parent / "pretrained" / p.stem


def as_export_dir(path: str | Path) -> Path | None:
    """The export directory ``path`` names (the directory, or one of its files); None for
    anything else (a training checkpoint, read as such)."""
    p = Path(path)
    if p.is_dir():
        return p
    return p.parent if p.name in _FILES else None


def tuples(x: Any) -> Any:
    """JSON lists back to tuples (what the checkpoint's configs hold), recursively."""
    if isinstance(x, list):
        return tuple(tuples(v) for v in x)
    if isinstance(x, dict):
        return {k: tuples(v) for k, v in x.items()}
    return x


def _tensor_bytes(state: dict, what: str) -> bytes:
    bad = sorted(k for k, v in state.items() if not isinstance(v, torch.Tensor))
    if bad:
        raise ValueError(f"{what}: safetensors holds tensors only, got non-tensor entries {bad}")
    # a fresh contiguous CPU copy of each: safetensors refuses tensors that share memory
    return st_save({k: v.detach().to("cpu", copy=True).contiguous() for k, v in state.items()},
                   metadata={"format": "pt"})


def _finite(x: Any) -> Any:
    return None if isinstance(x, float) and not math.isfinite(x) else x


def _policy_part(ck: dict) -> tuple[dict, dict[str, bytes]]:
    """A policy checkpoint's best weights (its last when it has no ``best``, as ``load_policy``)."""
    vq = ck.get("vqvae")
    chosen = ck.get("best") or {"step": ck.get("step"), "val_loss": None, "model": ck["model"],
                                **({"vqvae": vq["model"]} if vq else {})}
    train = ck["config"]
    files = {MODEL: _tensor_bytes(chosen["model"], "policy")}
    cfg = {"method": train["method"], "policy": train["policy"], "seed": train.get("seed"),
           "weights": {"which": "best", "step": chosen.get("step"), "last_step": ck.get("step"),
                       "val_loss": _finite(chosen.get("val_loss"))}}
    if vq:
        files[VQVAE_FILE] = _tensor_bytes(chosen["vqvae"], "fine-tuned vqvae")
        cfg["vqvae"] = {"model_cfg": vq["model_cfg"], "file": VQVAE_FILE}
    return cfg, files


def _vqvae_part(ck: dict) -> tuple[dict, dict[str, bytes]]:
    if "recon_loss" not in ck["model_cfg"]:  # rebuilt differently (trainers/vqvae.py, _LEGACY)
        raise CheckpointError("a VQ-VAE checkpoint from before the palette cross-entropy cannot be "
                              "exported: load it with load_vqvae (the .pt keeps working)")
    return ({"model_cfg": ck["model_cfg"], "seed": ck["config"].get("seed"),
             "weights": {"which": "last", "step": ck.get("step"), "last_step": ck.get("step")}},
            {MODEL: _tensor_bytes(ck["model"], "vqvae")})


def export_checkpoint(ck: dict, ckpt_path: str | Path, source_sha256: str | None = None) -> Path:
    """Write the export of checkpoint dict ``ck``, just saved at ``ckpt_path`` (whose sha256 is
    ``source_sha256``, hashed when not given); returns its directory. The trainers call it right
    after each ``atomic_save``; its ``code_version``/``git_commit`` are the running code's unless
    ``ck`` names them (``export_pretrained``). Earlier files are replaced only once all new bytes
    exist."""
    ckpt_path = Path(ckpt_path)
    kind = ck.get("kind")
    parts = {"policy": _policy_part, "vqvae": _vqvae_part}
    if kind not in parts:
        raise ValueError(f"cannot export a checkpoint of kind {kind!r}: allowed are {sorted(parts)}")
    part, files = parts[kind](ck)
    cfg = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind, **part,
           "train_config": ck["config"], "code_version": ck.get("code_version", __version__),
           "git_commit": ck.get("git_commit", git_commit()), "exported_by": __version__,
           "torch_version": torch.__version__,
           "source": {"checkpoint": ckpt_path.name,
                      "sha256": source_sha256 or checkpoint_sha256(ckpt_path, str(kind))},
           "files": {n: {"size": len(b), "sha256": hashlib.sha256(b).hexdigest()} for n, b in files.items()}}
    d = export_dir(ckpt_path)
    try:
        text = json.dumps(cfg, indent=1, allow_nan=False) + "\n"
    except (TypeError, ValueError) as err:
        raise ValueError(f"{d / CONFIG}: the config cannot be written as strict JSON ({err})") from None
    for name, data in files.items():
        atomic_write(d / name, data)
    atomic_write(d / CONFIG, text)  # last: it names the weight files' hashes
    return d


def export_pretrained(path: str | Path) -> Path:
    """Write (or rewrite) the export of an existing training checkpoint, e.g. one trained
    before exports existed; returns its directory."""
    path = Path(path)
    side = sidecar_path(path)
    kind = json.loads(side.read_text(encoding="utf-8")).get("kind") if side.is_file() else None
    kind = kind or ("vqvae" if path.stem.startswith("vqvae") else "policy")
    ck = {"code_version": None, "git_commit": None, **load_checkpoint(path, kind)}  # None: unknown
    return export_checkpoint(ck, path, checkpoint_sha256(path, kind))


@dataclass
class Export:
    """An export as read: its directory, its ``config.json`` and the tensors of each weight file."""

    dir: Path
    config: dict
    tensors: dict[str, dict[str, torch.Tensor]]


def _read_config(d: Path, kind: str) -> dict:
    path = d / CONFIG
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist (expected the {CONFIG} of a {kind} export)")
    try:
        cfg = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(cfg, dict):
            raise ValueError("not a JSON object")
    except ValueError as err:
        raise DamagedCheckpointError(f"{path} is unreadable ({str(err).splitlines()[0][:120]}): {_REEXPORT}") from None
    if cfg.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a semi_torchrl export (format={cfg.get('format')!r}, "
                              f"expected {FORMAT!r})")
    fv = cfg.get("format_version")
    if isinstance(fv, bool) or not isinstance(fv, int) or not 1 <= fv <= FORMAT_VERSION:
        raise CheckpointError(f"{path} has format_version {fv!r} (written by semi_torchrl "
                              f"{cfg.get('exported_by')}), this semi_torchrl {__version__} reads "
                              f"format_version {FORMAT_VERSION}: load it with that version, or "
                              "re-export it from its training checkpoint")
    if cfg.get("kind") != kind:
        raise kind_error(d, cfg.get("kind"), kind)
    return cfg


def _read_tensors(d: Path, cfg: dict, name: str) -> dict[str, torch.Tensor]:
    """One weight file, checked against the size and sha256 ``config.json`` recorded, then
    parsed from those very bytes (no second read a change could slip into)."""
    path = d / name
    rec = (cfg.get("files") or {}).get(name)
    if not isinstance(rec, dict) or not {"size", "sha256"} <= set(rec):
        raise DamagedCheckpointError(f"{d / CONFIG} records no size/sha256 of {name}: {_REEXPORT}")
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist (listed in {CONFIG} beside it): {_REEXPORT}")
    data = path.read_bytes()
    if len(data) != rec["size"] or hashlib.sha256(data).hexdigest() != rec["sha256"]:
        size = f"size {len(data)} B, {rec['size']} B in {CONFIG}" if len(data) != rec["size"] else f"size as in {CONFIG}"
        raise DamagedCheckpointError(f"{path} is damaged ({size}; sha256 differs): {_REEXPORT}")
    try:
        return st_load(data)
    except Exception as err:  # noqa: BLE001 - the parser's errors vary by input
        raise DamagedCheckpointError(f"{path} matches {CONFIG} but safetensors cannot read it "
                                     f"({type(err).__name__}: {str(err).splitlines()[0][:120]})") from None


def read_export(path: str | Path, kind: str, *, config: dict | None = None) -> Export:
    """The export at ``path`` (its directory or one of its files) of ``kind``, verified; warns
    when another code version trained it. Never unpickles anything."""
    p = Path(path)
    d = as_export_dir(p) or p
    cfg = config if config is not None else _read_config(d, kind)
    check_version(d, cfg.get("code_version"), cfg.get("git_commit"))
    names = [MODEL] + ([VQVAE_FILE] if cfg.get("vqvae") else [])
    return Export(d, cfg, {n: _read_tensors(d, cfg, n) for n in names})


def export_beside(ckpt_path: str | Path, kind: str) -> Export | None:
    """The export of the training checkpoint ``ckpt_path`` when it is one of that file as it is
    now, else None (none there; stale or damaged: a warning) and the caller reads the checkpoint.

    With an export there, the checkpoint is verified against its sidecar first (hashing only, no
    unpickling), so a missing or damaged checkpoint raises the same one line whichever form is
    then read."""
    ckpt_path = Path(ckpt_path)
    d = export_dir(ckpt_path)
    if not (d / CONFIG).is_file():  # the caller's load_checkpoint verifies the checkpoint
        return None
    sha = checkpoint_sha256(ckpt_path, kind)
    try:
        cfg = _read_config(d, kind)
        if (cfg.get("source") or {}).get("sha256") != sha:
            warnings.warn(f"{d} is the export of another state of {ckpt_path.name} (stale: interrupted "
                          f"between the two writes?): loading {ckpt_path} instead", stacklevel=3)
            return None
        return read_export(d, kind, config=cfg)
    except CheckpointError as err:  # the checkpoint itself is good: read it instead
        warnings.warn(f"{err}; loading {ckpt_path} instead", stacklevel=3)
        return None


def serves_last(exp: Export) -> bool:
    """Whether the export's weights are also the last step's (no validation picked older ones)."""
    w = exp.config.get("weights") or {}
    return w.get("step") is not None and w.get("step") == w.get("last_step")


def load_exported_vqvae(path: str | Path) -> VQVAE | None:
    """``load_vqvae``'s pickle-free path: the VQ-VAE of the export ``path`` names, or of the
    export beside the checkpoint ``path``; None when the caller must read the checkpoint."""
    d = as_export_dir(path)
    exp = read_export(d, "vqvae") if d is not None else export_beside(path, "vqvae")
    if exp is None:
        return None
    model = VQVAE(VQVAEConfig(**tuples(exp.config["model_cfg"])))
    load_weights(model, exp.tensors[MODEL], exp.dir / MODEL)
    return model.eval()
