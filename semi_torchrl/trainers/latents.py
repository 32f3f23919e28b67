"""The dataset encoded once by the frozen VQ-VAE: the latent fast path of BC training.

Why: a BC step on sequences would otherwise re-encode n_s images per sample every step.
`encode_frames_once` runs the encoder over every frame once and writes `latent`/`codes`
(+ speed, action, episode, step) row for row into a new buffer, so `SequenceSampler` works on
it unchanged (cached latents are 2.2x faster than re-encoding: benchmarks/results/bench_train.md).
`encode_cached` keeps that buffer in `<out>/latents` and reuses it while the VQ-VAE
checkpoint and the dataset are unchanged (`cache.json` holds their fingerprints); encoding
writes into a temporary folder renamed at the end, so an interrupted encode is redone,
never half-reused.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from semi_torchrl.data.sequences import FrameSource, _select, frames_view
from semi_torchrl.data.storage import load_dataset
from semi_torchrl.modules.transforms import VQEncode
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.trainers._device import check_device, to_device
from semi_torchrl.trainers.vqvae import load_vqvae
from semi_torchrl.utils.io import ensure_free_space, fsync_dir, fsync_tree, write_json_atomic

__all__ = ["encode_frames_once", "encode_cached", "cache_holds"]


@torch.no_grad()
def encode_frames_once(
    source: FrameSource,
    vqvae: VQVAE,
    *,
    path: str | None = None,
    batch_size: int = 512,
    keys: Sequence[str] = ("speed", "action", "episode", "step"),
    device: torch.device | str | None = None,
    reuse: tuple[TensorDictBase, int] | None = None,
) -> TensorDictReplayBuffer:
    """Encode every frame's `pixels` once with the frozen `vqvae` into a new buffer.

    The new buffer holds `latent` float32 `[D, h, w]`, `codes` int64 `[h, w]` and `keys`,
    row for row in the same order (so `SequenceSampler` works on it unchanged). With
    `path` it is a `LazyMemmapStorage` there (latents of 100k frames are ~1.6 GB at
    D=16, 16×16), otherwise an in-memory `LazyTensorStorage`. `device` (default: the
    VQ-VAE's) is where the encoder runs; a VQ-VAE elsewhere is copied there (the caller's
    model is not moved), and the rows come back to the CPU storage. ``reuse=(latents, start)``:
    rows ``start:`` are the frames ``latents`` (an earlier buffer of this function) encodes, in
    order (a DAgger round's copied episodes): their ``latent``/``codes`` are copied, not encoded.
    """
    frames = frames_view(source)
    n = frames.shape[0]
    if n == 0:
        raise ValueError("the frame buffer is empty")
    cols = _select(frames, ["pixels", *keys])
    storage = (
        LazyMemmapStorage(n, scratch_dir=path, existsok=True) if path else LazyTensorStorage(n)
    )
    out = TensorDictReplayBuffer(storage=storage)
    here = next(vqvae.parameters()).device
    device = torch.device(device) if device is not None else here
    enc = VQEncode(vqvae if device == here else copy.deepcopy(vqvae).to(device))
    base, first = reuse if reuse is not None else (None, n)
    if base is not None and (base.shape[0] != n - first
                             or not torch.equal(base.get("step"), frames.get("step")[first:])):
        raise ValueError(f"reuse: {base.shape[0]} cached rows do not line up with rows {first}: of "
                         f"this {n}-frame source")
    for start in range(0, first, batch_size):
        # to_tensordict(): a plain in-memory copy, never writing into the source storage.
        chunk = to_device(cols[start : min(start + batch_size, first)].to_tensordict(), device)
        chunk = enc(chunk).exclude("pixels")
        _room(path, chunk)
        out.extend(chunk.cpu())
    for start in range(first, n, batch_size):
        stop = min(start + batch_size, n)
        chunk = cols[start:stop].exclude("pixels").to_tensordict()
        chunk.update(base[start - first : stop - first].select("latent", "codes").to_tensordict())
        _room(path, chunk)
        out.extend(chunk)
    return out


def _room(path: str | None, chunk: TensorDictBase) -> None:
    """A memmap buffer's next rows must fit on its disk (a full one SIGBUSes the write)."""
    if path:
        ensure_free_space(path, chunk.bytes(), what=f"{chunk.shape[0]} encoded frames in {path!r}")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _rel(dataset_dir: str | Path, cache_dir: Path) -> str:
    return os.path.relpath(Path(dataset_dir).resolve(), cache_dir.resolve())


def _same(stored: dict, key: dict) -> bool:
    """The cache holds ``key``'s latents: same frames and VQ-VAE, and the same dataset by its
    absolute path or by its path relative to the cache (a run directory copied with its
    dataset: the copy's cache is the copy's; caches from before ``dataset_rel`` by the first)."""
    where = ("dataset", "dataset_rel")
    return ({k: v for k, v in stored.items() if k not in where} == {k: v for k, v in key.items() if k not in where}
            and any(k in stored and stored[k] == key[k] for k in where))


def cache_holds(cache_dir: str | Path, dataset_dir: str | Path) -> bool:
    """Whether the latent cache in ``cache_dir`` encodes the dataset at ``dataset_dir``."""
    meta = Path(cache_dir) / "cache.json"
    if not meta.is_file():
        return False
    stored = json.loads(meta.read_text())
    return (stored.get("dataset") == str(Path(dataset_dir).resolve())
            or stored.get("dataset_rel") == _rel(dataset_dir, Path(cache_dir)))


def encode_cached(dataset_dir: str | Path, vqvae_path: str | Path, cache_dir: str | Path,
                  *, device: str = "cpu", reuse: tuple[str | Path, int] | None = None) -> TensorDictBase:
    """Latents of every dataset frame (memmap), encoded once per (dataset, VQ-VAE).

    ``device`` (``cpu``, ``cuda``, ``cuda:N``) runs the encoder; it is not part of the cache
    key: latents encoded on either device are the same VQ-VAE's (equal within rounding).
    ``reuse=(other_cache_dir, start)``: rows ``start:`` of this dataset are, in order, the frames
    another cache of the same VQ-VAE encodes; they are copied from it (a DAgger round)."""
    dev = check_device(device)
    cache_dir = Path(cache_dir)
    rb, info = load_dataset(dataset_dir)
    frames = frames_view(rb)
    key = {"dataset": str(Path(dataset_dir).resolve()), "frames": info.frames,
           "vqvae_sha256": _sha256(Path(vqvae_path)), "dataset_rel": _rel(dataset_dir, cache_dir)}
    meta = cache_dir / "cache.json"
    if meta.exists() and _same(json.loads(meta.read_text()), key):
        return TensorDict.load_memmap(cache_dir / "storage")
    tmp = cache_dir.with_name(cache_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    vqvae = load_vqvae(vqvae_path)
    base = None
    if reuse is not None:
        other = Path(reuse[0])
        if json.loads((other / "cache.json").read_text()).get("vqvae_sha256") != key["vqvae_sha256"]:
            raise ValueError(f"reuse: {other} holds another VQ-VAE's latents")
        base = (TensorDict.load_memmap(other / "storage"), int(reuse[1]))
    encode_frames_once(frames, vqvae, path=str(tmp / "storage"), device=dev, reuse=base)
    # Latents on disk before the key that declares them valid; then swap the whole folder
    # (a directory rename: the one atomic step that replaces storage and key together).
    fsync_tree(tmp / "storage")
    write_json_atomic(tmp / "cache.json", key)
    shutil.rmtree(cache_dir, ignore_errors=True)
    os.replace(tmp, cache_dir)
    fsync_dir(cache_dir.parent)
    return TensorDict.load_memmap(cache_dir / "storage")
