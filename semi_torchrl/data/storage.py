"""Expert demonstrations on disk (paper §4.2) and rare-event undersampling (§3.3).

Layout of a dataset directory (see DESIGN.md "Dataset")::

    out_dir/
      dataset.json   metadata, the single source of truth (format, config, committed counts)
      storage/       a TorchRL LazyMemmapStorage (one memmap file per key, one row per frame)

Nothing lost, nothing mixed: a TorchRL collector yields *complete* episodes only
(``trajs_per_batch=1``: the episode in flight is held back by the collector), each episode is
appended to the storage, the memmap files are fsync'd and only then ``dataset.json`` is
replaced atomically with the new committed counts. Rows beyond the committed count are
garbage from an interrupted write; reopening truncates them. Resuming is rerunning the same
command: the config must match the stored one exactly.

Determinism: global episode ``g`` uses town ``towns[g % len(towns)]`` and reset seed
:func:`episode_seed` ``(seed, g)``; worker ``w`` of ``W`` drives episodes ``g ≡ w (mod W)`` and
the parent commits them in order ``g = 0, 1, 2, ...``. So the dataset depends on
``(towns, frames, seed, noise, env_options)`` only, not on the number of workers or on
interruptions. DART noise is a hash of ``(seed, episode, step)`` for the same reason.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.writers import RoundRobinWriter
from torchrl.envs import GymWrapper, StepCounter, TransformedEnv

from semi_torchrl.data.undersampling import (  # noqa: F401  (re-exported: part of the dataset API)
    BRAKE_THRESHOLD,
    STEER_THRESHOLD,
    IndexSampler,
    achieved_ratio,
    rare_mask,
    undersample_indices,
)
from semi_torchrl.envs.action import ACTION_HIGH, ACTION_LOW
from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.towns import check_collection_seed, get_town, is_eval_seed

FORMAT = "semi-torchrl-demonstrations"
FORMAT_VERSION = 1
METADATA_FILE = "dataset.json"
STORAGE_DIR = "storage"
FRAME_KEYS = (
    "pixels", "speed", "action", "episode", "step", "done", "terminated", "truncated",
    "collision", "route_heading_error", "route_lateral_offset", "town",
)  # fmt: skip
_M64 = (1 << 64) - 1
_NOISE_SALT = 0x5EED_DA27


# The sources that decide what a frame holds (paths relative to the package).
_RECORDING_SOURCES = ("envs/driving_env.py", "envs/action.py", "envs/bev.py", "envs/expert.py",
                      "envs/towns.py", "data/storage.py")


def code_fingerprint() -> str:
    """Hash of the sources that decide what is recorded (env, BEV, expert, towns, this file).

    Resuming with changed code would mix two experts in one dataset; the hash catches that.
    """
    import hashlib

    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parents[1]
    for name in _RECORDING_SOURCES:
        h.update((pkg / name).read_bytes())
    return h.hexdigest()[:16]


def _mix(x: int) -> int:
    """splitmix64 finaliser: a fixed, platform-independent integer hash."""
    x = (x + 0x9E3779B97F4A7C15) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    return x ^ (x >> 31)


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed (route) of global episode ``episode``: a hash of both, never an eval seed.

    A hash rather than ``seed + episode``, so datasets of seeds 0 and 1 share no routes.
    """
    h = _mix(_mix(int(seed)) ^ int(episode))
    while is_eval_seed(h % 2**31):
        h = _mix(h)
    return check_collection_seed(h % 2**31)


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


# ---------------------------------------------------------------------------------- env side
class EpisodeScheduleEnv(gym.Env):
    """Drives the episodes ``start, start + stride, ...``, each a freshly seeded reset.

    Each episode's town and seed come from its global index, so a worker can start at any
    episode (resume) and any number of workers produce the same episodes. A reset that follows
    no step replays the same episode (TorchRL and collectors may reset twice before stepping).
    Adds ``episode`` and ``town`` (int64 ``[1]``) to the observation.
    """

    metadata = {"render_modes": []}

    def __init__(self, towns: Sequence[str], *, seed: int, start: int, stride: int, **options: Any):
        self.towns, self.seed, self.stride = tuple(towns), seed, stride
        self.envs = [DrivingEnv(t, expert=True, **options) for t in self.towns]
        obs = dict(self.envs[0].observation_space.spaces)
        obs["episode"] = spaces.Box(0, 2**62, (1,), np.int64)
        obs["town"] = spaces.Box(0, len(self.towns) - 1, (1,), np.int64)
        self.observation_space = spaces.Dict(obs)
        self.action_space = self.envs[0].action_space
        self.episode, self._stepped = start, False

    def _tag(self, obs: dict) -> dict:
        obs["episode"] = np.array([self.episode], np.int64)
        obs["town"] = np.array([self.episode % len(self.towns)], np.int64)
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self._stepped:
            self.episode += self.stride
        self._stepped = False
        env = self.envs[self.episode % len(self.towns)]
        obs, info = env.reset(seed=episode_seed(self.seed, self.episode))
        return self._tag(obs), info

    def step(self, action):
        self._stepped = True
        obs, reward, terminated, truncated, info = self.envs[self.episode % len(self.towns)].step(action)
        return self._tag(obs), reward, terminated, truncated, info


def make_collect_env(
    towns: Sequence[str], *, seed: int, start: int, stride: int, single_thread: bool = False, **options: Any
) -> TransformedEnv:
    """The TorchRL env of one collection worker (module-level: picklable for worker processes)."""
    if single_thread:  # one worker per core: no intra-op threads competing with the others
        os.environ["OMP_NUM_THREADS"] = "1"
        torch.set_num_threads(1)
    base = GymWrapper(EpisodeScheduleEnv(towns, seed=seed, start=start, stride=stride, **options))
    return TransformedEnv(base, StepCounter())


class _DartNoise(nn.Module):
    """Executed action = clean expert action + N(0, std²), clipped; the label stays clean."""

    def __init__(self, std: float, seed: int) -> None:
        super().__init__()
        self.std, self.seed = float(std), int(seed)
        self.register_buffer("low", torch.as_tensor(ACTION_LOW), persistent=False)
        self.register_buffer("high", torch.as_tensor(ACTION_HIGH), persistent=False)

    def forward(self, expert_action: Tensor, episode: Tensor, step: Tensor) -> Tensor:
        # One generator per (episode, step): the noise does not depend on the process or on
        # where a collection was interrupted.
        lead = expert_action.shape[:-1]
        ep, st = episode.reshape(-1).tolist(), step.reshape(-1).tolist()
        noise = torch.stack([
            torch.randn(3, generator=torch.Generator().manual_seed(
                _mix(_mix(_mix(self.seed ^ _NOISE_SALT) ^ int(e)) ^ int(s)) >> 1))
            for e, s in zip(ep, st, strict=True)
        ]).reshape(*lead, 3)  # fmt: skip
        noisy = expert_action + self.std * noise.to(expert_action)
        return torch.maximum(torch.minimum(noisy, self.high), self.low)


def make_collect_policy(noise: float = 0.0, seed: int = 0) -> TensorDictModule:
    """The expert policy: ``expert_action`` → ``action``, plus DART noise when ``noise > 0``."""
    if noise == 0:
        from semi_torchrl.envs.expert import make_expert

        return make_expert()
    return TensorDictModule(
        _DartNoise(noise, seed), in_keys=["expert_action", "episode", "step_count"], out_keys=["action"]
    )


# ---------------------------------------------------------------------------------- storage
def _write_json_atomic(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)  # make the rename itself durable
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    for p in root.rglob("*.memmap"):
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _open_buffer(storage_dir: Path, capacity: int, length: int, *, clear_beyond: int = 0) -> TensorDictReplayBuffer:
    """A buffer over the memmap files in ``storage_dir`` holding exactly ``length`` rows.

    TorchRL reopens a memmap storage only through its checkpoint files (``rb.loads``), which
    are not written atomically; so this mirrors ``TensorStorageCheckpointer.loads`` (set the
    storage's TensorDict and length, the writer's cursor) with the length from our metadata.
    Rows ``[length, length + clear_beyond)`` (a half-written episode) are zeroed.
    """
    storage = LazyMemmapStorage(capacity, scratch_dir=storage_dir, existsok=True)
    writer = RoundRobinWriter()
    if length > 0:
        if not (storage_dir / "meta.json").exists():
            raise ValueError(f"{storage_dir.parent}: metadata says {length} frames but {storage_dir} holds no storage")
        data = TensorDict.load_memmap(storage_dir)
        if data.shape[0] != capacity or length > capacity:
            raise ValueError(f"{storage_dir}: storage has {data.shape[0]} rows, expected {capacity} (≥ {length} committed)")
        if clear_beyond:
            data[length : min(capacity, length + clear_beyond)].zero_()
        storage._storage, storage.initialized, storage._len = data, True, length
        writer.load_state_dict({"_cursor": length, "_write_count": length})
    return TensorDictReplayBuffer(storage=storage, writer=writer)


def _episode_frames(td: TensorDictBase) -> TensorDict:
    """One complete trajectory from the collector → the dataset's per-frame rows."""
    nxt = td.get("next")
    ep = td.get("episode").reshape(-1)
    step = td.get("step_count").reshape(-1)
    done = nxt.get("done").reshape(-1)
    n = ep.numel()
    if not ((ep == ep[0]).all() and torch.equal(step, torch.arange(n)) and done[-1] and not done[:-1].any()):
        raise RuntimeError(
            f"the collector yielded an incomplete or mixed trajectory (episodes {ep.unique().tolist()}, "
            f"steps {step[:3].tolist()}..., done at {done.nonzero().flatten().tolist()})"
        )
    return TensorDict(
        {
            "pixels": td.get("pixels"),
            "speed": td.get("speed"),
            "action": td.get("expert_action"),
            "episode": ep.long(),
            "step": step.long(),
            "done": nxt.get("done"),
            "terminated": nxt.get("terminated"),
            "truncated": nxt.get("truncated"),
            "collision": nxt.get("collision"),
            "route_heading_error": td.get("route_heading_error"),
            "route_lateral_offset": td.get("route_lateral_offset"),
            "town": td.get("town").reshape(-1).long(),
        },
        batch_size=[n],
    ).clone()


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


def _info(path: Path, meta: dict) -> DatasetInfo:
    return DatasetInfo(
        path=path, frames=meta["frames"], episodes=meta["episodes"], towns=tuple(meta["towns"]),
        seed=meta["seed"], complete=meta["complete"], config=meta["config"], metadata=meta,
    )  # fmt: skip


def load_dataset(
    path: str | os.PathLike, *, sampler: Sampler | None = None, batch_size: int | None = None
) -> tuple[TensorDictReplayBuffer, DatasetInfo]:
    """The committed frames of a dataset as a buffer ready to sample, and its metadata.

    ``sampler`` (e.g. an :class:`IndexSampler` over :func:`undersample_indices`) restricts
    sampling without copying data. An interrupted collection loads fine (``info.complete`` is
    False): every committed episode is whole.
    """
    path = Path(path)
    meta = read_metadata(path)
    rb = _open_buffer(path / STORAGE_DIR, meta["capacity"], meta["frames"])
    if sampler is not None or batch_size is not None:
        rb = TensorDictReplayBuffer(storage=rb.storage, writer=rb.writer, sampler=sampler, batch_size=batch_size)
    return rb, _info(path, meta)


# ---------------------------------------------------------------------------------- collect
def _check_config(path: Path, meta: dict, config: dict) -> None:
    stored = meta.get("config", {})
    if stored != config:
        diff = {k: (stored.get(k), config.get(k)) for k in sorted(set(stored) | set(config)) if stored.get(k) != config.get(k)}
        raise ValueError(
            f"{path} already holds a dataset collected with a different config "
            f"(key: (stored, requested) = {diff}); resume with the same settings or use another out_dir"
        )


def collect(
    out_dir: str | os.PathLike,
    *,
    towns: Sequence[str] = ("roundabout",),
    frames: int,
    seed: int,
    num_workers: int = 1,
    env_options: dict[str, Any] | None = None,
    noise: float = 0.0,
    progress: bool = True,
    on_episode: Callable[[DatasetInfo], None] | None = None,
    frames_per_batch: int = 128,
) -> DatasetInfo:
    """Collect (or resume collecting) at least ``frames`` expert frames into ``out_dir``.

    Stops after the first committed episode that reaches ``frames`` (episodes are never cut,
    so up to one episode more is stored). ``noise`` is the DART std of the executed action.
    ``on_episode`` is called after each commit (a hook for progress or tests).
    ``frames_per_batch`` is the collector's polling granularity: larger is cheaper per step
    but steps up to that many frames more past the end (never stored). Returns the
    final :class:`DatasetInfo`; running it again on a complete dataset returns at once.
    With ``num_workers > 1`` the workers are spawned processes: call it from a script under
    ``if __name__ == "__main__":``.
    """
    from tqdm.auto import tqdm

    from semi_torchrl import __version__

    towns = tuple(towns)
    if not towns:
        raise ValueError("towns must name at least one town")
    for t in towns:
        if not get_town(t).train:
            warnings.warn(f"collecting in {t!r}, which is not a training town", stacklevel=2)
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be a positive int, got {frames!r}")
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive int, got {num_workers!r}")
    if not (isinstance(noise, int | float) and math.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite number ≥ 0, got {noise!r}")
    for w in range(num_workers):
        check_collection_seed(seed + w)  # every worker seed must be a collection seed
    env_options = dict(env_options or {})
    if {"expert", "render_mode"} & set(env_options):
        raise ValueError("env_options may not set 'expert' (always on) or 'render_mode'")
    max_len = env_options.get("max_steps") or max(get_town(t).max_steps for t in towns)
    config = json.loads(json.dumps(
        {"towns": list(towns), "frames": frames, "seed": seed, "noise": float(noise), "env_options": env_options}
    ))  # fmt: skip

    path = Path(out_dir)
    if (path / METADATA_FILE).exists():
        meta = read_metadata(path)
        _check_config(path, meta, config)
        if meta["frames"] == 0:
            meta["code"] = code_fingerprint()  # nothing committed yet: nothing to mix
        elif meta["frames"] < frames and meta.get("code") != code_fingerprint():
            raise ValueError(
                f"{path} was collected with a different config of the code: env/expert sources "
                f"hash {meta.get('code')}, now {code_fingerprint()}; resuming would mix two experts "
                "in one dataset. Collect into a new out_dir (or restore the old code)"
            )
        if meta["package_version"] != __version__:
            warnings.warn(f"resuming {path} written by semi-torchrl {meta['package_version']} with {__version__}", stacklevel=2)
    elif path.exists() and any(path.iterdir()):
        raise ValueError(f"{path} exists, is not empty and is not a dataset; refusing to write into it")
    else:
        path.mkdir(parents=True, exist_ok=True)
        meta = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__,
            "code": code_fingerprint(), "towns": list(towns), "seed": seed, "config": config, "capacity": frames + max_len - 1,
            "frames": 0, "episodes": 0, "complete": False, "episode_seeds": [],
            "resume": {"next_episode": 0, "episode_seed": "splitmix64(seed, episode) v1"},
        }  # fmt: skip
        _write_json_atomic(path / METADATA_FILE, meta)
    committed, g = meta["frames"], meta["episodes"]
    rb = _open_buffer(path / STORAGE_DIR, meta["capacity"], committed, clear_beyond=max_len)
    if committed >= frames:
        return _info(path, meta)

    options = {**env_options, "single_thread": num_workers > 1}
    env_fns = [
        partial(make_collect_env, towns, seed=seed, start=g + (w - g) % num_workers, stride=num_workers, **options)
        for w in range(num_workers)
    ]
    policy = make_collect_policy(noise, seed)
    kwargs = dict(frames_per_batch=frames_per_batch, total_frames=-1, trajs_per_batch=1, traj_format="cat",
                  auto_register_policy_transforms=False)  # fmt: skip
    if num_workers == 1:
        from torchrl.collectors import Collector

        collector = Collector(env_fns[0], policy, **kwargs)
    else:
        from torchrl.collectors import MultiAsyncCollector

        collector = MultiAsyncCollector(env_fns, policy, **kwargs)
    pending: dict[int, TensorDict] = {}
    bar = tqdm(total=frames, initial=committed, unit="frame", desc=f"collect {path.name}", disable=not progress)
    try:
        for traj in collector:
            ep = _episode_frames(traj)
            pending[int(ep["episode"][0])] = ep
            while g in pending and committed < frames:  # commit in episode order
                ep = pending.pop(g)
                rb.extend(ep)
                _fsync_tree(path / STORAGE_DIR)
                committed, g = committed + ep.shape[0], g + 1
                meta.update(frames=committed, episodes=g, complete=committed >= frames, num_workers=num_workers)
                meta["episode_seeds"].append(episode_seed(seed, g - 1))
                meta["resume"]["next_episode"] = g
                _write_json_atomic(path / METADATA_FILE, meta)
                bar.update(ep.shape[0])
                bar.set_postfix(episodes=g)
                if on_episode is not None:
                    on_episode(_info(path, meta))
            if committed >= frames:
                break
    finally:
        bar.close()
        collector.shutdown()
    return _info(path, meta)


# ---------------------------------------------------------------------------------- inspection
def _frames(path: str | os.PathLike) -> tuple[TensorDictBase, DatasetInfo]:
    from semi_torchrl.data.sequences import frames_view

    rb, info = load_dataset(path)
    return (frames_view(rb) if info.frames else TensorDict({}, [0])), info


def summarize(
    path: str | os.PathLike, *, brake_threshold: float = BRAKE_THRESHOLD, steer_threshold: float = STEER_THRESHOLD
) -> dict[str, Any]:
    """Counts and distributions of a dataset (reads every column but ``pixels``)."""
    data, info = _frames(path)
    out: dict[str, Any] = {
        "path": str(info.path), "frames": info.frames, "episodes": info.episodes, "complete": info.complete,
        "target_frames": info.config["frames"], "towns": list(info.towns), "seed": info.seed,
        "noise": info.config["noise"],
    }  # fmt: skip
    if not info.frames:
        return out
    action = data.get("action").clone()
    town = data.get("town").clone()
    last = data.get("done").reshape(-1).clone()
    coll = data.get("collision").reshape(-1).clone()
    out["frames_per_town"] = {t: int((town == i).sum()) for i, t in enumerate(info.towns)}
    out["collision_frames"] = int(coll.sum())
    out["collision_episodes"] = int((coll & last).sum())
    out["collision_rate"] = out["collision_episodes"] / info.episodes
    out["mean_episode_length"] = info.frames / info.episodes
    out["mean_speed"] = float(data.get("speed").float().mean())
    out["mean_abs_lateral_offset"] = float(data.get("route_lateral_offset").abs().mean())
    hists = {}
    for j, (name, lo) in enumerate((("throttle", 0.0), ("brake", 0.0), ("steer", -1.0))):
        bins = 10 if lo == 0 else 20
        edges = torch.linspace(lo, 1.0, bins + 1)
        hists[name] = {"edges": [round(float(e), 4) for e in edges],
                       "counts": torch.histc(action[:, j], bins, lo, 1.0).long().tolist()}  # fmt: skip
    out["action_histograms"] = hists
    rare = rare_mask(action, brake_threshold=brake_threshold, steer_threshold=steer_threshold)
    out["rare"] = {
        "brake_threshold": brake_threshold, "steer_threshold": steer_threshold,
        "rare_frames": int(rare.sum()), "rare_fraction": float(rare.float().mean()),
        "abundant_per_rare": achieved_ratio(action, brake_threshold=brake_threshold, steer_threshold=steer_threshold),
    }  # fmt: skip
    return out


def format_summary(s: dict[str, Any]) -> str:
    """A few human-readable lines of :func:`summarize`'s dict."""
    lines = [f"{s['path']}: {s['frames']} frames ({s['target_frames']} asked), {s['episodes']} episodes, "
             f"towns {s['towns']}, seed {s['seed']}, noise {s['noise']}" + ("" if s["complete"] else " [INCOMPLETE]")]  # fmt: skip
    if s["frames"]:
        r = s["rare"]
        lines += [
            f"  frames per town: {s['frames_per_town']}; mean episode {s['mean_episode_length']:.1f} frames",
            f"  expert collisions: {s['collision_episodes']}/{s['episodes']} episodes "
            f"({100 * s['collision_rate']:.1f} %), {s['collision_frames']} collision frames",
            f"  mean speed {s['mean_speed']:.2f} m/s, mean |lateral offset| {s['mean_abs_lateral_offset']:.2f} m",
            f"  rare frames (brake > {r['brake_threshold']} or |steer| > {r['steer_threshold']}): "
            f"{r['rare_frames']} ({100 * r['rare_fraction']:.1f} %), rare : abundant = 1 : {r['abundant_per_rare']:.2f}",
        ]
        for name, h in s["action_histograms"].items():
            lines.append(f"  {name:8s} [{h['edges'][0]:g}, {h['edges'][-1]:g}] counts {h['counts']}")
    return "\n".join(lines)


def contact_sheet(path: str | os.PathLike, png_path: str | os.PathLike, n: int = 16, seed: int = 0) -> Path:
    """A PNG grid of ``n`` random BEV frames, titled with episode, step and expert action."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data, info = _frames(path)
    if not info.frames:
        raise ValueError(f"{path} holds no frames yet: nothing to draw")
    n = min(int(n), info.frames)
    rows = torch.randperm(info.frames, generator=torch.Generator().manual_seed(seed))[:n].sort().values
    cols = math.ceil(math.sqrt(n))
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(2.0 * cols, 2.3 * math.ceil(n / cols)), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, r in zip(axes.flat, rows.tolist(), strict=False):
        f = data[r]
        ax.imshow(f.get("pixels").permute(1, 2, 0).numpy(), interpolation="nearest")
        t, b, s = f.get("action").tolist()
        ax.set_title(f"ep {int(f.get('episode'))} t {int(f.get('step'))}\nT{t:.2f} B{b:.2f} S{s:+.2f}", fontsize=7)
    fig.suptitle(f"{info.path.name}: {n} of {info.frames} frames", fontsize=9)
    fig.tight_layout()
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return png_path
