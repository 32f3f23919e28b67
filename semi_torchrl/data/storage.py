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

Reading uses public APIs only (``TensorDict.load_memmap`` and a TorchRL ``TensorStorage``
over the committed rows): TorchRL can reopen a memmap storage only through its own checkpoint
files (``storage.loads``), which are not written atomically and would duplicate our counts.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler

from semi_torchrl.utils.config import config_diff
from semi_torchrl.utils.io import ensure_free_space, fsync_tree, write_json_atomic

__all__ = [
    "FORMAT", "FORMAT_VERSION", "FRAME_KEYS", "METADATA_FILE", "OPTIONAL_FRAME_KEYS", "STORAGE_DIR",
    "DatasetInfo", "DatasetWriter", "code_fingerprint", "load_dataset", "read_metadata",
]  # fmt: skip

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

# The sources that decide what a frame holds (paths relative to the package): the env, BEV,
# expert and towns, and the collection code (episode schedule, DART noise, frame rows).
_RECORDING_SOURCES = ("envs/driving_env.py", "envs/action.py", "envs/bev.py", "envs/expert.py",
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


def _open_memmap(storage_dir: Path, capacity: int, length: int) -> TensorDictBase | None:
    """The whole memmap TensorDict (``capacity`` rows) of a dataset, or None if it holds none."""
    if length == 0:
        return None
    if not (storage_dir / "meta.json").exists():
        raise ValueError(f"{storage_dir.parent}: metadata says {length} frames but {storage_dir} holds no storage")
    data = TensorDict.load_memmap(storage_dir)
    if data.shape[0] != capacity or length > capacity:
        raise ValueError(f"{storage_dir}: storage has {data.shape[0]} rows, "
                         f"expected {capacity} (≥ {length} committed)")
    return data


def load_dataset(
    path: str | os.PathLike, *, sampler: Sampler | None = None, batch_size: int | None = None
) -> tuple[TensorDictReplayBuffer, DatasetInfo]:
    """The committed frames of a dataset as a buffer ready to sample, and its metadata.

    The buffer's storage is a view of the memmap files holding exactly the committed rows
    (no copy, so 100k-frame datasets open at once); it is for reading: write through
    :class:`DatasetWriter`. ``sampler`` (e.g. an :class:`IndexSampler` over
    :func:`undersample_indices`) restricts sampling without copying data. An interrupted
    collection loads fine (``info.complete`` is False): every committed episode is whole.
    """
    path = Path(path)
    meta = read_metadata(path)
    data = _open_memmap(path / STORAGE_DIR, meta["capacity"], meta["frames"])
    storage = TensorStorage(data[: meta["frames"]]) if data is not None else LazyTensorStorage(meta["capacity"])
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

    def __init__(
        self,
        path: str | os.PathLike,
        config: dict[str, Any],
        *,
        max_episode_len: int,
        resume: dict[str, Any] | None = None,
    ) -> None:
        from semi_torchrl.utils import __version__

        missing = {"towns", "frames", "seed"} - set(config)
        if missing:
            raise ValueError(f"a dataset config needs the keys {sorted(missing)}")
        config = json.loads(json.dumps(config))  # as stored: tuples → lists, so it compares equal
        self.path, self.config = Path(path), config
        storage_dir = self.path / STORAGE_DIR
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
        self._data = _open_memmap(storage_dir, meta["capacity"], meta["frames"])
        if self._data is not None:  # rows of an episode whose commit was interrupted
            self._data[meta["frames"] : min(meta["capacity"], meta["frames"] + max_episode_len)].zero_()

    def _check_config(self, meta: dict[str, Any]) -> None:
        stored, config = meta.get("config", {}), self.config
        if stored != config:
            diff = {k: (a, b) for k, a, b in config_diff(stored, config)}
            raise ValueError(
                f"{self.path} already holds a dataset collected with a different config "
                f"(key: (stored, requested) = {diff}); resume with the same settings or use another out_dir"
            )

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
        write_json_atomic(self.path / METADATA_FILE, meta)
        self._meta = meta
        return self.info
