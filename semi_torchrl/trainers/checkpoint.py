"""Checkpoint plumbing of the training loops: atomic `weights_only` files, clear mismatch errors.

Kept apart from `semi_torchrl.trainers.training` so the loops read as optimisation only. A checkpoint
is a dict of plain data (state dicts, config dicts, RNG states, the history) with a
`"kind"` tag, so loading it with `torch.load(weights_only=True)` is safe and a VQ-VAE file
passed where a policy is expected fails with a message instead of a shape error.

Beside each checkpoint ``atomic_save`` writes ``<name>.json`` (its kind, size and sha256), and
``load_checkpoint`` (every loader and every resume goes through it) checks the file against it
first. Why: ``torch.load`` reads a truncated file as a zip error and a flipped byte inside a
tensor as a good checkpoint; a stage that is about to be reused must be able to tell (checkpoints
are a few MB, so the full hash costs milliseconds). A checkpoint without a sidecar (written
before sidecars existed, or copied without it) loads with a warning: nothing tells it from a good
one, and refusing it would strand every older run.

These files are the *training* state: besides the weights they hold the optimiser and every RNG a
resume restores, read back with ``torch.load`` (restricted to plain data, but still the pickle
format). The model others load is the pickle-free export ``trainers/export.py`` writes beside
each of them (``config.json`` + ``model.safetensors``), which the loaders prefer.
"""

from __future__ import annotations

import functools
import json
import re
import subprocess
import warnings
from dataclasses import fields
from pathlib import Path
from typing import Any

__all__ = ["RESUMABLE", "SIDECAR_FORMAT", "CheckpointError", "DamagedCheckpointError", "as_config", "atomic_save", "load_checkpoint",
           "verify_checkpoint", "checkpoint_sha256", "sidecar_path", "check_compatible", "load_weights", "check_finite", "kind_error",
           "check_version", "git_commit"]

import torch

from semi_torchrl.utils import __version__
from semi_torchrl.utils.config import ConfigError, DamagedFileError, config_diff
from semi_torchrl.utils.io import atomic_write_with, size_and_sha256, write_json_atomic

SIDECAR_FORMAT = 1

# Keys that may change between a run and its resumption: they do not change the weights
# (``device`` only within floating-point rounding: a run may go on on another device).
RESUMABLE = {"steps", "ckpt_every", "resume", "log_every", "val_every", "val_size", "device"}


def as_config(cls, cfg):
    if isinstance(cfg, cls):
        return cfg
    if isinstance(cfg, dict):
        unknown = set(cfg) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
        return cls(**cfg)
    raise TypeError(f"cfg must be a {cls.__name__} or a dict, got {type(cfg).__name__}")


def plain(x: Any) -> Any:
    """JSON round trip: tuples -> lists, so stored and current configs compare equal."""
    return json.loads(json.dumps(x))


# What to pass instead when a checkpoint of another kind is given (the kind -> its file name).
_GIVE = {"policy": "policy_<method>.pt", "vqvae": "vqvae.pt"}


class CheckpointError(ConfigError):
    """A checkpoint file that is missing or of another kind: one line a user can act on (a
    ``ConfigError``, so every recipe prints it without a traceback, exit 2, and a ``ValueError``
    as before for callers that catch that)."""


class DamagedCheckpointError(CheckpointError, DamagedFileError):
    """A checkpoint that differs from its sidecar or that torch cannot read: a recipe exits with
    it as damage (4), as with a damaged dataset."""


def sidecar_path(path: str | Path) -> Path:
    """``policy_semi.pt`` -> ``policy_semi.pt.json``: the record of what was saved."""
    path = Path(path)
    return path.with_name(path.name + ".json")


def _size(n: int) -> str:
    for unit, scale in (("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def _read_sidecar(path: Path) -> dict | None:
    side = sidecar_path(path)
    if not side.is_file():
        return None
    try:
        rec = json.loads(side.read_text(encoding="utf-8"))
        if not isinstance(rec, dict) or not {"kind", "size", "sha256"} <= set(rec):
            raise ValueError("missing kind/size/sha256")
    except ValueError as err:  # written atomically, so only a hand edit or disk damage gets here
        raise DamagedCheckpointError(f"{side} is unreadable ({err}): restore it, or delete it to load "
                              f"{path.name} unverified") from None
    return rec


@functools.cache
def git_commit() -> str | None:
    """The commit of the checkout this package runs from; None outside one (an installed wheel,
    no git, a repository git refuses): never fails, asked once per process. Only the package's own
    checkout counts: a venv inside some other repository must not record that one's commit."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                           text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    out = r.stdout.strip()
    return out if r.returncode == 0 and re.fullmatch(r"[0-9a-f]{40,64}", out) else None


def atomic_save(obj: dict, path: Path) -> None:
    """``torch.save`` that never leaves a torn checkpoint, then its sidecar ``<name>.json``
    (``kind``, ``size``, ``sha256``) so a load can tell a damaged file from a good one.

    The file also records the code that wrote it (``code_version``, ``git_commit``; the
    caller's own values win), so a load by another version can say so (``check_version``).

    A resume reads either the previous file or the new one (temporary file, fsync,
    ``os.replace``, directory fsync). The sidecar is written twice: before the rename it
    accepts both the new file and the one still in place (``previous``), after it only the new
    one, so a crash at any point leaves a sidecar that accepts whichever file is there.
    """
    path = Path(path)
    obj = {"code_version": __version__, "git_commit": git_commit(), **obj}
    records: list[dict] = []

    def record(tmp: Path) -> None:
        size, sha = size_and_sha256(tmp)
        rec = {"format": SIDECAR_FORMAT, "kind": obj.get("kind"), "size": size, "sha256": sha}
        prev = None
        if path.is_file():  # the file still in place: as it is now, not as its old record says
            old_size, old_sha = size_and_sha256(path)
            prev = {"size": old_size, "sha256": old_sha}
        write_json_atomic(sidecar_path(path), rec | ({"previous": prev} if prev else {}))
        records.append(rec)

    atomic_write_with(path, lambda f: torch.save(obj, f), before_replace=record)
    write_json_atomic(sidecar_path(path), records[0])


def verify_checkpoint(path: str | Path, kind: str) -> bool:
    """Check ``path`` against its sidecar (kind, size, sha256); True when verified, False when it
    has no sidecar (a checkpoint from before sidecars: a one-line warning, the caller loads it
    anyway). Raises ``CheckpointError`` for a missing file, another kind or a damaged file.
    Reads only: a failed check changes no file."""
    return _verify(Path(path), kind) is not None


def checkpoint_sha256(path: str | Path, kind: str) -> str:
    """``verify_checkpoint``, then the file's sha256 (hashed once either way): what an export
    records as its source, so a loader can tell an export of this very file from a stale one."""
    path = Path(path)
    sha = _verify(path, kind)
    return sha if sha is not None else size_and_sha256(path)[1]


def _verify(path: Path, kind: str) -> str | None:
    """The verified file's sha256, None when it has no sidecar (warned); raises as above."""
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist (expected a {kind} checkpoint)")
    rec = _read_sidecar(path)
    if rec is None:
        warnings.warn(f"{path} has no {sidecar_path(path).name} (written before checkpoints had "
                      "sidecars?): cannot verify it, loading it anyway", stacklevel=4)
        return None
    if rec["kind"] != kind:
        raise kind_error(path, rec["kind"], kind)
    size, sha = size_and_sha256(path)
    accepted = [rec, *([rec["previous"]] if rec.get("previous") else [])]
    if not any(a["size"] == size and a["sha256"] == sha for a in accepted):
        at_save = f"{_size(rec['size'])} at save" if size != rec["size"] else "as at save"
        raise damaged(path, f"size {_size(size)}, {at_save}; sha256 differs")
    return sha


def damaged(path: Path, why: str) -> DamagedCheckpointError:
    """The one wording of a damaged checkpoint, whichever loader finds it."""
    return DamagedCheckpointError(f"{path} is damaged ({why}): restore it or re-run its stage (delete {path.parent})")


def kind_error(path: Path, got: Any, kind: str) -> CheckpointError:
    """The one wording of a file of another kind (a checkpoint or an export), naming both kinds."""
    give = f": give {_GIVE[kind]}" if kind in _GIVE else ""
    if isinstance(got, str) and got:
        return CheckpointError(f"{path} is a {got} checkpoint, not a {kind} checkpoint{give}")
    return CheckpointError(f"{path} is not a {kind} checkpoint (kind={got!r}){give}")


def load_checkpoint(path: Path, kind: str) -> dict:
    """The checkpoint dict at ``path``, verified (``verify_checkpoint``) and of ``kind``."""
    path = Path(path)
    verified = verify_checkpoint(path, kind)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torn or not a torch file (unpickling/zip errors vary by input)
        first = str(err).splitlines()[0][:160] if str(err) else ""
        why = f"torch.load: {type(err).__name__}: {first}"
        if verified:  # the bytes are the ones saved, so not damage: this torch cannot read them
            raise CheckpointError(f"{path} matches its sidecar but {why} (written by another torch "
                                  "version?)") from None
        raise DamagedCheckpointError(f"{path} is damaged or not a {kind} checkpoint ({why}): restore it "
                                     f"or re-run its stage (delete {path.parent})") from None
    if not isinstance(ckpt, dict) or ckpt.get("kind") != kind:
        raise kind_error(path, ckpt.get("kind") if isinstance(ckpt, dict) else type(ckpt).__name__, kind)
    check_version(path, ckpt.get("code_version"), ckpt.get("git_commit"))
    return ckpt


def check_version(path: Path, version: Any, commit: Any = None) -> None:
    """Warn when ``path`` was written by another ``semi_torchrl`` version (None: unknown, a file
    from before versions were recorded: silent), naming both versions.

    A warning, not a refusal: the module is rebuilt from the config stored with the weights and
    ``load_state_dict`` refuses any shape that changed, so an older file loads as it was trained;
    refusing would strand every run at each release. What may differ is behaviour outside the
    weights (a default, the evaluation), which the warning points at. Only a different *format*
    (an export's ``format_version``) is refused: its keys could mean something else.
    """
    if version is None or version == __version__:
        return
    at = f" (commit {str(commit)[:12]})" if commit else ""
    warnings.warn(f"{path} was written by semi_torchrl {version}{at}, this is semi_torchrl {__version__}: "
                  "loading it; its weights and architecture are as saved, defaults and behaviour outside "
                  "them may differ", stacklevel=3)


def check_compatible(path: Path, stored: dict, current: dict, *,
                     resumable: frozenset[str] | set[str] = RESUMABLE, why: str = "") -> None:
    """Refuse a resume whose config differs from the checkpoint's outside ``resumable`` (the
    keys a resumed run may change: length, logging, device). A trainer whose weights depend on
    one of those keys (a cosine schedule on ``steps``) passes a smaller set and says ``why``."""
    if stored.get("method") != current.get("method"):
        raise ValueError(
            f"checkpoint {path} was trained with method {stored.get('method')!r}, "
            f"but the config asks for {current.get('method')!r}"
        )
    diff = config_diff(plain(stored), plain(current), ignore=resumable)
    if diff:
        raise ValueError(
            f"checkpoint {path} has a different config for {[k for k, _, _ in diff]}: "
            + "; ".join(f"{k}: checkpoint {a!r} vs config {b!r}" for k, a, b in diff)
            + (f" ({why})" if why else "")
        )


def load_weights(module: torch.nn.Module, state: dict, path: Path) -> None:
    try:
        module.load_state_dict(state)
    except RuntimeError as err:
        raise ValueError(f"checkpoint {path} does not fit the model (wrong shapes?): {err}") from err


def check_finite(loss: torch.Tensor, step: int, ckpt: Path) -> None:
    if not torch.isfinite(loss):
        last = f"{ckpt} is the last good checkpoint" if ckpt.exists() else "no checkpoint was written"
        raise FloatingPointError(f"non-finite loss {loss.item()} at step {step + 1}; stopping ({last})")
