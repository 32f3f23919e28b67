"""The on-disk format of expert demonstrations (paper §4.2): reading, and writing episodes.

Layout of a dataset directory (see DESIGN.md "Dataset")::

    out_dir/
      dataset.json   metadata, the single source of truth (format, config, committed counts)
      storage/       a TensorDict memmap (one memmap file per key, one row per frame), the
                     layout TorchRL's LazyMemmapStorage writes

Nothing lost, nothing mixed: a writer (:class:`DatasetWriter`, used by
:func:`semi_torchrl.data.collect` and :func:`semi_torchrl.data.teleop.record_teleop`) appends
*complete* episodes only; after each episode the memmap files are fsync'd and only then
``dataset.json`` is replaced atomically with the new committed counts. Rows beyond the
committed count are garbage from an interrupted write; reopening zeroes them and readers
never see them. Resuming is rerunning the same command: the config must match the stored
one exactly, and the recording code too (:func:`code_fingerprint`).

Damage never passes silently: each commit records (``integrity``) each column's committed
bytes and the hashes of its 1 MiB blocks (re-hashing only the blocks the episode touched); a
reader checks them (:func:`verify_dataset`) and names the file that differs. Reading never
writes: the committed rows are mapped read-only and copy-on-write (``torch.from_file(shared=
False)``) as the ``MemoryMappedTensor``s of a TorchRL ``TensorStorage``. ``TensorDict.load_memmap``
maps shared and *extends* a short file with zeros (a cut file read as black frames), so only the
writer uses it, after the same checks; TorchRL's own reopening (``storage.loads``) needs its
checkpoint files, which are not written atomically and would duplicate our counts.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler

from semi_torchrl.utils import hashing
from semi_torchrl.utils.config import DamagedFileError, config_diff
from semi_torchrl.utils.io import ensure_free_space, fsync_tree, write_json_atomic

__all__ = ["BLOCK_BYTES", "FORMAT", "FORMAT_VERSION", "FRAME_KEYS", "METADATA_FILE", "OPTIONAL_FRAME_KEYS",
           "STORAGE_DIR", "VERIFY_MODES", "DamagedDatasetError", "DatasetInfo", "DatasetWriter",
           "code_fingerprint", "load_dataset", "read_metadata", "verify_dataset"]

FORMAT = "semi-torchrl-demonstrations"
FORMAT_VERSION = 1
METADATA_FILE = "dataset.json"
STORAGE_DIR = "storage"
FRAME_KEYS = (
    "pixels", "speed", "action", "episode", "step", "done", "terminated", "truncated",
    "collision", "route_heading_error", "route_lateral_offset", "town",
)  # fmt: skip
# Recorded when there is an expert to record them from (collection; not manual driving):
# ``expert_state`` float32 [9], the expert's privileged state (``envs.expert.EXPERT_STATE``).
OPTIONAL_FRAME_KEYS = ("expert_state",)
# Hashed block size: 1 MiB keeps a commit's re-hash to the few blocks an episode touches and
# dataset.json small (~470 hashes for 40k 64x64 frames). Recorded per dataset, so it may change.
BLOCK_BYTES = 1 << 20
VERIFY_MODES = ("cheap", "full", "none")
_UNVERIFIABLE_WARNED: set[str] = set()  # datasets without hashes, warned about once per process

# The sources that decide what a frame holds (paths relative to the package): the env, BEV,
# expert and towns, and the collection code (episode schedule, DART noise, frame rows).
_RECORDING_SOURCES = ("envs/driving_env.py", "envs/route.py", "envs/action.py", "envs/bev.py", "envs/expert.py",
                      "envs/towns.py", "data/collection.py", "data/dart.py")


def code_fingerprint() -> str:
    """Hash of the sources that decide what is recorded (env, BEV, expert, towns, collection).

    Resuming with changed code would mix two experts in one dataset; the hash catches that.
    """
    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parents[1]
    for name in _RECORDING_SOURCES:
        h.update((pkg / name).read_bytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class DatasetInfo:
    """What ``dataset.json`` says about a dataset directory."""

    path: Path
    frames: int
    episodes: int
    towns: tuple[str, ...]
    seed: int
    complete: bool
    config: dict[str, Any]
    metadata: dict[str, Any] = field(repr=False)

    @classmethod
    def from_metadata(cls, path: str | os.PathLike, meta: dict[str, Any]) -> DatasetInfo:
        """The info of the dataset in ``path`` whose ``dataset.json`` holds ``meta``."""
        return cls(
            path=Path(path), frames=meta["frames"], episodes=meta["episodes"], towns=tuple(meta["towns"]),
            seed=meta["seed"], complete=meta["complete"], config=meta["config"], metadata=meta,
        )  # fmt: skip


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """``dataset.json`` of a dataset directory, checked; a clear error for anything else."""
    path = Path(path)
    meta_file = path / METADATA_FILE
    if not meta_file.is_file():
        what = "does not exist" if not path.exists() else "has no " + METADATA_FILE
        raise ValueError(
            f"{path} is not a semi-torchrl dataset: it {what}, so it is not a dataset directory "
            f"written by semi_torchrl.dataset.collect (expected {METADATA_FILE} and {STORAGE_DIR}/)"
        )
    try:
        meta = json.loads(meta_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not a semi-torchrl dataset: {meta_file} is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a semi-torchrl dataset: {meta_file} lacks format {FORMAT!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path} was written with dataset format version {meta.get('format_version')!r} "
            f"(package {meta.get('package_version')}); this code reads version {FORMAT_VERSION}. "
            "Recollect it or use the matching semi-torchrl version."
        )
    return meta


class DamagedDatasetError(DamagedFileError):
    """A dataset's files differ from what its commits recorded (truncated, missing, changed), or
    hold what no frame may (a NaN label). A ``ValueError``; a recipe exits with it as damage (4)."""


def _damaged(path: Path, what: str) -> DamagedDatasetError:
    return DamagedDatasetError(f"dataset {path}: {what}: restore the file or re-run the stage that wrote "
                               f"it, e.g. collect (delete {path})")


def _columns(path: Path, meta: dict[str, Any]) -> dict[str, tuple[torch.dtype, torch.Size]]:
    """``{key: (dtype, shape)}`` of the storage's columns, read from ``storage/meta.json``."""
    layout_file = path / STORAGE_DIR / "meta.json"
    if not layout_file.is_file():
        raise ValueError(f"{path}: metadata says {meta['frames']} frames but {path / STORAGE_DIR} holds no storage")
    recorded = (meta.get("integrity") or {}).get("storage_meta")
    if recorded is not None and hashing.file_digest(layout_file) != recorded:
        raise _damaged(path, f"{STORAGE_DIR}/meta.json is damaged (it differs from its hash at commit)")
    try:
        layout = json.loads(layout_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise _damaged(path, f"{STORAGE_DIR}/meta.json is not valid JSON") from None
    cols = {}
    for key, entry in layout.items() if isinstance(layout, dict) else ():
        if not isinstance(entry, dict):
            continue  # the TensorDict's own shape and device
        dtype = getattr(torch, str(entry.get("dtype")).removeprefix("torch."), None)
        shape = entry.get("shape")
        if not isinstance(dtype, torch.dtype) or not isinstance(shape, list) or entry.get("is_nested") or not shape:
            raise _damaged(path, f"{STORAGE_DIR}/meta.json entry {key!r} is not a column of frames")
        if shape[0] != meta["capacity"]:
            raise ValueError(f"{path / STORAGE_DIR}: storage has {shape[0]} rows, expected {meta['capacity']} "
                             f"(≥ {meta['frames']} committed)")
        cols[key] = (dtype, torch.Size(shape))
    if not cols:  # frames committed and no column: reading on would give an empty buffer
        raise _damaged(path, f"{STORAGE_DIR}/meta.json lists no column")
    return cols


def verify_dataset(path: str | os.PathLike, verify: str = "full", *, meta: dict[str, Any] | None = None
                   ) -> dict[str, tuple[torch.dtype, torch.Size]]:
    """Check a dataset's column files against what its commits recorded; returns the columns.

    Every mode checks that each column file holds the committed rows; ``"cheap"`` also the
    hashes of 16 blocks of each (the first, the last, 14 spread between), ``"full"`` of every
    block, ``"none"`` none. A difference is a :class:`DamagedDatasetError` naming the file.
    Reads only. A dataset written before hashes were recorded is checked for sizes only, with
    a warning once per process.
    """
    if verify not in VERIFY_MODES:
        raise ValueError(f"verify must be one of {', '.join(map(repr, VERIFY_MODES))}, got {verify!r}")
    path = Path(path)
    meta = read_metadata(path) if meta is None else meta
    frames, integrity = meta["frames"], meta.get("integrity")
    if frames == 0:
        return {}
    if integrity is not None and not (isinstance(integrity, dict) and isinstance(integrity.get("columns"), dict)):
        raise _damaged(path, f"{METADATA_FILE} holds a malformed integrity entry")
    if integrity is not None and integrity.get("algorithm") != hashing.ALGORITHM:
        raise ValueError(f"dataset {path}: its hashes are {integrity.get('algorithm')!r}, this code checks "
                         f"{hashing.ALGORITHM!r}; use the semi-torchrl version that wrote it")
    cols = _columns(path, meta)
    if integrity is None and str(path.resolve()) not in _UNVERIFIABLE_WARNED:
        _UNVERIFIABLE_WARNED.add(str(path.resolve()))
        warnings.warn(f"dataset {path} was written before content hashes were recorded: it cannot be "
                      "verified (only its file sizes are checked); re-collect it to get them", stacklevel=3)
    if integrity is not None:
        hashed, held = sorted(integrity["columns"]), sorted(f"{k}.memmap" for k in cols)
        if hashed != held:
            raise _damaged(path, f"{STORAGE_DIR}/meta.json lists the columns {held}, but the commits hashed {hashed}")
    for key, (dtype, shape) in cols.items():
        name, need = f"{STORAGE_DIR}/{key}.memmap", frames * shape[1:].numel() * dtype.itemsize
        record = integrity["columns"][f"{key}.memmap"] if integrity is not None else None
        problem = hashing.check_file(path / name, need, record, int((integrity or {}).get("block_bytes", BLOCK_BYTES)),
                                     verify, needed_by=f"the committed {frames} frames")
        if problem is not None:
            raise _damaged(path, f"{name} {problem}")
    return cols


def _map_readonly(file: Path, dtype: torch.dtype, shape: torch.Size, rows: int) -> MemoryMappedTensor:
    """The first ``rows`` rows of a column file as a MemoryMappedTensor, copy-on-write: read-only."""
    t = torch.from_file(str(file), shared=False, dtype=dtype, size=rows * shape[1:].numel())
    out = MemoryMappedTensor(t.view(rows, *shape[1:]))
    # What from_filename sets, so the tensor pickles by file name (to worker processes) as before.
    out.filename, out.index, out.parent_shape = file, None, out.shape
    return out


def load_dataset(
    path: str | os.PathLike, *, sampler: Sampler | None = None, batch_size: int | None = None,
    verify: str = "cheap",
) -> tuple[TensorDictReplayBuffer, DatasetInfo]:
    """The committed frames of a dataset as a buffer ready to sample, and its metadata.

    The buffer's storage is a read-only view of the memmap files holding exactly the committed
    rows (no copy, so 100k-frame datasets open at once); nothing on disk is written, extended or
    created: write through :class:`DatasetWriter`. ``verify`` (``"cheap"``, ``"full"``,
    ``"none"``; :func:`verify_dataset`) checks the files against their commits first, and a
    damaged one is a :class:`DamagedDatasetError`. ``sampler`` (e.g. an :class:`IndexSampler`
    over :func:`undersample_indices`) restricts sampling without copying data. An interrupted
    collection loads fine (``info.complete`` is False): every committed episode is whole.
    """
    path = Path(path)
    meta = read_metadata(path)
    cols = verify_dataset(path, verify, meta=meta)
    n = meta["frames"]
    if cols:
        data = TensorDict({k: _map_readonly(path / STORAGE_DIR / f"{k}.memmap", dt, sh, n)
                           for k, (dt, sh) in cols.items()}, batch_size=[n])
        storage = TensorStorage(data)
    else:
        storage = LazyTensorStorage(meta["capacity"])
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size)
    return rb, DatasetInfo.from_metadata(path, meta)


class DatasetWriter:
    """Opens (or resumes) a dataset directory and appends whole episodes, one commit each.

    ``config`` is what decides the data (at least ``towns``, ``frames`` — the target —
    and ``seed``); it is stored in a new directory and must equal the stored one exactly when
    resuming, as must the recording code (:func:`code_fingerprint`) while frames are missing.
    ``max_episode_len`` sizes a new storage (``frames + max_episode_len - 1`` rows: the last
    episode is never cut) and how many uncommitted rows a reopen zeroes. ``resume`` adds keys
    to the ``resume`` entry of a new ``dataset.json`` (e.g. how episode seeds are derived).
    """

    def __init__(self, path: str | os.PathLike, config: dict[str, Any], *, max_episode_len: int,
                 resume: dict[str, Any] | None = None) -> None:
        from semi_torchrl.utils import __version__

        missing = {"towns", "frames", "seed"} - set(config)
        if missing:
            raise ValueError(f"a dataset config needs the keys {sorted(missing)}")
        config = json.loads(json.dumps(config))  # as stored: tuples → lists, so it compares equal
        self.path, self.config = Path(path), config
        if (self.path / METADATA_FILE).exists():
            meta = read_metadata(self.path)
            self._check_config(meta)
            if meta["frames"] == 0:
                meta["code"] = code_fingerprint()  # nothing committed yet: nothing to mix
            elif meta["frames"] < config["frames"] and meta.get("code") != code_fingerprint():
                raise ValueError(
                    f"{self.path} was collected with a different config of the code: env/expert sources "
                    f"hash {meta.get('code')}, now {code_fingerprint()}; resuming would mix two experts "
                    "in one dataset. Collect into a new out_dir (or restore the old code)"
                )
            if meta["package_version"] != __version__:
                warnings.warn(f"resuming {self.path} written by semi-torchrl {meta['package_version']} with "
                              f"{__version__}", stacklevel=3)  # fmt: skip
        elif self.path.exists() and any(self.path.iterdir()):
            raise ValueError(f"{self.path} exists, is not empty and is not a dataset; refusing to write into it")
        else:
            self.path.mkdir(parents=True, exist_ok=True)
            meta = {
                "format": FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__,
                "code": code_fingerprint(), "towns": list(config["towns"]), "seed": config["seed"], "config": config,
                "capacity": config["frames"] + max_episode_len - 1, "frames": 0, "episodes": 0, "complete": False,
                "episode_seeds": [], "resume": {"next_episode": 0, **(resume or {})},
            }  # fmt: skip
            write_json_atomic(self.path / METADATA_FILE, meta)
        self._meta = meta
        self._data = None
        if meta["frames"]:  # checked first: load_memmap would extend a cut file with zeros, hashed next as frames
            verify_dataset(self.path, "cheap", meta=meta)
            self._data = TensorDict.load_memmap(self.path / STORAGE_DIR)  # zeroed: an interrupted commit's rows
            self._data[meta["frames"] : min(meta["capacity"], meta["frames"] + max_episode_len)].zero_()

    def _check_config(self, meta: dict[str, Any]) -> None:
        stored, config = meta.get("config", {}), self.config
        if stored != config:
            diff = {k: (a, b) for k, a, b in config_diff(stored, config)}
            raise ValueError(f"{self.path} already holds a dataset collected with a different config (key: "
                             f"(stored, requested) = {diff}); resume with the same settings or use another out_dir")

    # ------------------------------------------------------------------ state
    @property
    def frames(self) -> int:
        """Frames committed so far."""
        return self._meta["frames"]

    @property
    def episodes(self) -> int:
        """Episodes committed so far."""
        return self._meta["episodes"]

    @property
    def target_frames(self) -> int:
        return self.config["frames"]

    @property
    def capacity(self) -> int:
        return self._meta["capacity"]

    @property
    def complete(self) -> bool:
        return self._meta["complete"]

    @property
    def next_episode(self) -> int:
        """The episode index to drive next (counts discarded episodes too, e.g. in teleop)."""
        return self._meta["resume"]["next_episode"]

    @property
    def info(self) -> DatasetInfo:
        return DatasetInfo.from_metadata(self.path, self._meta)

    # ------------------------------------------------------------------ writing
    def set_next_episode(self, next_episode: int) -> None:
        """Record (atomically) that episodes before ``next_episode`` were driven, e.g. discarded."""
        meta = json.loads(json.dumps(self._meta))
        meta["resume"]["next_episode"] = int(next_episode)
        write_json_atomic(self.path / METADATA_FILE, meta)
        self._meta = meta

    def commit_episode(
        self, rows: TensorDictBase, *, episode_seed: int, next_episode: int | None = None, **fields: Any
    ) -> DatasetInfo:
        """Append one whole episode's rows (keys :data:`FRAME_KEYS`) and commit it.

        The rows are written into the memmap files, fsync'd, and only then ``dataset.json``
        is replaced with the new counts (plus ``fields``, e.g. ``num_workers``), so a crash at
        any point leaves the previous commit intact. ``next_episode`` defaults to the number
        of committed episodes.
        """
        n = rows.shape[0] if rows.batch_dims == 1 else -1
        if n < 1 or self.frames + n > self.capacity:
            raise ValueError(
                f"an episode must be 1-D with 1..{self.capacity - self.frames} rows (capacity "
                f"{self.capacity}, {self.frames} committed), got batch {tuple(rows.batch_size)}"
            )
        keys = set(rows.keys())
        if not set(FRAME_KEYS) <= keys <= set(FRAME_KEYS) | set(OPTIONAL_FRAME_KEYS):
            raise ValueError(f"episode rows must hold the keys {sorted(FRAME_KEYS)} (and optionally "
                             f"{list(OPTIONAL_FRAME_KEYS)}), got {sorted(keys)}")
        if self._data is not None and keys != set(self._data.keys()):
            raise ValueError(f"episode rows hold the keys {sorted(keys)}, but this dataset's frames "
                             f"hold {sorted(self._data.keys())}")
        ensure_free_space(self.path, rows.bytes(), what=f"episode {self.episodes} ({n} frames) of "
                          f"the dataset {str(self.path)!r}")  # a full disk would SIGBUS the memmap write
        if self._data is None:  # first commit: lay the memmap out as TorchRL's LazyMemmapStorage does
            self._data = rows[0].clone().to("cpu").expand(self.capacity).memmap_like(
                prefix=self.path / STORAGE_DIR, existsok=True)  # fmt: skip
        self._data[self.frames : self.frames + n].update_(rows)
        fsync_tree(self.path / STORAGE_DIR)
        meta = json.loads(json.dumps(self._meta))  # our state follows the disk: commit, then adopt
        meta.update(frames=meta["frames"] + n, episodes=meta["episodes"] + 1, **fields)
        meta["complete"] = meta["frames"] >= self.target_frames
        meta["episode_seeds"].append(int(episode_seed))
        meta["resume"]["next_episode"] = meta["episodes"] if next_episode is None else int(next_episode)
        meta["integrity"] = self._hashes(meta.get("integrity"), meta["frames"])
        write_json_atomic(self.path / METADATA_FILE, meta)
        self._meta = meta
        return self.info

    def _hashes(self, integrity: dict[str, Any] | None, frames: int) -> dict[str, Any]:
        """The ``integrity`` entry for ``frames`` committed rows, from the previous commit's: rows
        before it are unchanged, so only its last partial block and the new ones are read (from
        the page cache, after the fsync). A dataset written before hashes is hashed whole."""
        integrity = integrity or {"algorithm": hashing.ALGORITHM, "block_bytes": BLOCK_BYTES, "columns": {}}
        bs, storage_dir = int(integrity["block_bytes"]), self.path / STORAGE_DIR
        cols = {f"{k}.memmap": hashing.file_record(storage_dir / f"{k}.memmap", frames * t[0].numel() * t.element_size(),
                                                   bs, integrity["columns"].get(f"{k}.memmap"))
                for k, t in self._data.items()}  # fmt: skip
        return {"algorithm": integrity["algorithm"], "block_bytes": bs,
                "storage_meta": hashing.file_digest(storage_dir / "meta.json"), "columns": cols}
