"""n_s-frame sequences from a one-row-per-frame buffer (paper §3.2: c_i = frames i-n_s+1..i).

Every frame i is the end of exactly one sequence, and the sequence's target is frame i's
action (§3.3: "a single control command captured at the time of c_i ended").

Episode starts: a sequence never crosses an episode boundary. For the first n_s-1 frames of
an episode the sequence is left-padded by repeating the episode's frame 0, e.g. with
n_s=4 the end frame at step 1 gives steps [0, 0, 0, 1]. This is what an evaluation-time
frame stack padded at reset gives (e.g. TorchRL `CatFrames(padding="same")`), so the policy
sees the same kind of input at train and test time, and every frame is a valid end frame
(the undersampler of the dataset module can keep any of them).

Layout assumption (checked): episodes are stored contiguously and in step order, i.e.
each row has step 0 or continues the previous row's episode with step + 1.

The latent fast path (encode every frame once with the frozen VQ-VAE, then gather cached
latents) is `semi_torchrl.trainers.latents`: it needs the VQ-VAE, a layer above this one.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import ReplayBuffer
from torchrl.data.replay_buffers.storages import Storage

__all__ = [
    "sequence_indices",
    "frames_view",
    "gather_sequences",
    "SequenceSampler",
]

FrameSource = TensorDictBase | ReplayBuffer | Storage


def _check_layout(episode: Tensor, step: Tensor) -> None:
    if episode.ndim != 1 or step.shape != episode.shape:
        raise ValueError(
            f"episode and step must be 1-D of equal length, got {tuple(episode.shape)} "
            f"and {tuple(step.shape)}"
        )
    for name, t in (("episode", episode), ("step", step)):
        if t.dtype.is_floating_point or t.dtype == torch.bool:
            raise ValueError(f"{name} must be an integer tensor, got {t.dtype}")
    if step.numel() == 0:
        return
    starts = step == 0
    cont = torch.zeros_like(starts)
    cont[1:] = (episode[1:] == episode[:-1]) & (step[1:] == step[:-1] + 1)
    bad = ~(starts | cont)
    if bad.any():
        i = int(bad.nonzero()[0])
        prev = f"(episode {int(episode[i - 1])}, step {int(step[i - 1])})" if i else "none"
        raise ValueError(
            f"frames must be stored episode by episode in step order (each row step 0 or "
            f"previous step + 1 of the same episode); row {i} has episode "
            f"{int(episode[i])}, step {int(step[i])} after {prev}"
        )


def sequence_indices(episode: Tensor, step: Tensor, n_s: int = 4) -> Tensor:
    """Row indices `[N, n_s]` of the sequence ending at each frame, oldest first.

    Row i is `i - min(n_s-1-k, step[i])` for k = 0..n_s-1: frames i-n_s+1..i of the
    same episode, with the episode's frame 0 repeated where they would precede it.
    """
    if isinstance(n_s, bool) or not isinstance(n_s, int) or n_s < 1:
        raise ValueError(f"n_s must be an int >= 1, got {n_s!r}")
    episode, step = torch.as_tensor(episode), torch.as_tensor(step)
    _check_layout(episode, step)
    back = torch.arange(n_s - 1, -1, -1, device=step.device)
    back = torch.minimum(back[None, :], step.long()[:, None])
    return torch.arange(step.shape[0], device=step.device)[:, None] - back


def frames_view(source: FrameSource) -> TensorDictBase:
    """The stored frames as one TensorDict of length len(source), without copying.

    For TorchRL tensor storages (TensorStorage / LazyTensorStorage / LazyMemmapStorage)
    this is a view of the storage's TensorDict (memmap-backed for memmap storages), so
    selecting keys and indexing rows only reads what is asked for. Public APIs only:
    ``storage[:]`` (``Storage.get``) returns the filled rows, a slice of the storage's
    TensorDict, i.e. a view.
    """
    if isinstance(source, TensorDictBase):
        return source
    storage = source.storage if isinstance(source, ReplayBuffer) else source
    if not isinstance(storage, Storage):
        raise TypeError(
            f"source must be a TensorDict, a ReplayBuffer or a Storage, got {type(source).__name__}"
        )
    data = storage[:]
    if not isinstance(data, TensorDictBase):  # e.g. a ListStorage: rows gathered (a copy)
        data = storage.get(torch.arange(len(storage)))
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"storage {type(storage).__name__} does not hold TensorDicts")
    return data


def _select(frames: TensorDictBase, keys: Sequence[str]) -> TensorDictBase:
    missing = [k for k in keys if k not in frames.keys()]
    if missing:
        raise KeyError(f"keys {missing} not in the frame buffer; present: {sorted(frames.keys())}")
    return frames.select(*keys)


def gather_sequences(
    frames: TensorDictBase,
    table: Tensor,
    end_idx: Tensor,
    *,
    seq_keys: Sequence[str] = ("latent", "codes"),
    last_keys: Sequence[str] = ("speed", "action"),
) -> TensorDict:
    """Batch `[B]` with `seq_keys` as `[B, n_s, ...]` and `last_keys` of the end frame.

    `table` is `sequence_indices(...)` for `frames`; `end_idx` `[B]` are end-frame rows.
    """
    end_idx = torch.as_tensor(end_idx).long().reshape(-1)
    n = table.shape[0]
    if end_idx.numel() and (int(end_idx.min()) < 0 or int(end_idx.max()) >= n):
        raise ValueError(
            f"end indices must lie in [0, {n}), got range [{int(end_idx.min())}, {int(end_idx.max())}]"
        )
    rows = table[end_idx]  # [B, n_s]
    b, n_s = rows.shape
    seq = _select(frames, seq_keys)[rows.flatten()].reshape(b, n_s)
    out = TensorDict({k: seq.get(k) for k in seq_keys}, batch_size=[b])
    if last_keys:
        out.update(_select(frames, last_keys)[end_idx].to_dict())
    return out


class SequenceSampler:
    """Draws batches of sequences whose end frames come from an allowed set.

    `end_indices` (default: every frame) is where the dataset's undersampler plugs in;
    optional `weights` (one per end index) make draws weighted. `sample` draws with
    replacement; `iter_epoch` visits every allowed end frame once in random order.
    """

    def __init__(
        self,
        source: FrameSource,
        n_s: int = 4,
        *,
        end_indices: Tensor | None = None,
        weights: Tensor | None = None,
        seq_keys: Sequence[str] = ("latent", "codes"),
        last_keys: Sequence[str] = ("speed", "action"),
        generator: torch.Generator | int | None = None,
    ) -> None:
        self.frames = frames_view(source)
        cols = _select(self.frames, ["episode", "step"])
        self.table = sequence_indices(cols.get("episode"), cols.get("step"), n_s)
        self.n_s, self.seq_keys, self.last_keys = n_s, tuple(seq_keys), tuple(last_keys)
        _select(self.frames, [*self.seq_keys, *self.last_keys])  # fail early on missing keys
        n = self.table.shape[0]
        if end_indices is None:
            end_indices = torch.arange(n)
        end_indices = torch.as_tensor(end_indices)
        if end_indices.dtype.is_floating_point or end_indices.ndim != 1 or end_indices.numel() == 0:
            raise ValueError("end_indices must be a non-empty 1-D integer tensor")
        if int(end_indices.min()) < 0 or int(end_indices.max()) >= n:
            raise ValueError(f"end_indices must lie in [0, {n})")
        self.end_indices = end_indices.long()
        if weights is not None:
            weights = torch.as_tensor(weights, dtype=torch.float64)
            if weights.shape != self.end_indices.shape or (weights < 0).any() or weights.sum() <= 0:
                raise ValueError(
                    "weights must be non-negative, not all zero, one per end index "
                    f"({self.end_indices.numel()}), got shape {tuple(weights.shape)}"
                )
        self.weights = weights
        if isinstance(generator, int):
            generator = torch.Generator().manual_seed(generator)
        self.generator = generator

    def __len__(self) -> int:
        return self.end_indices.numel()

    def gather(self, end_idx: Tensor) -> TensorDict:
        return gather_sequences(
            self.frames, self.table, end_idx, seq_keys=self.seq_keys, last_keys=self.last_keys
        )

    def sample(self, batch_size: int) -> TensorDict:
        g = self.generator
        if self.weights is None:
            pick = torch.randint(0, len(self), (batch_size,), generator=g)
        else:
            pick = torch.multinomial(self.weights, batch_size, replacement=True, generator=g)
        return self.gather(self.end_indices[pick])

    def iter_epoch(self, batch_size: int, drop_last: bool = False) -> Iterator[TensorDict]:
        perm = self.end_indices[torch.randperm(len(self), generator=self.generator)]
        for start in range(0, len(perm), batch_size):
            chunk = perm[start : start + batch_size]
            if drop_last and chunk.numel() < batch_size:
                return
            yield self.gather(chunk)
