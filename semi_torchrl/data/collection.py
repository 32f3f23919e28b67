"""Collecting expert demonstrations (paper §4.2) with TorchRL collectors.

Nothing lost, nothing mixed: a TorchRL collector yields *complete* episodes only
(``trajs_per_batch=1``: the episode in flight is held back by the collector), and each one is
committed through :class:`~semi_torchrl.data.storage.DatasetWriter` (rows, fsync, then the
metadata), so an interruption loses at most the episodes in flight.

Determinism: global episode ``g`` uses town ``towns[g % len(towns)]`` and reset seed
:func:`episode_seed` ``(seed, g)``; worker ``w`` of ``W`` drives episodes ``g ≡ w (mod W)`` and
the parent commits them in order ``g = 0, 1, 2, ...``. So the dataset depends on
``(towns, frames, seed, noise, perturb, episode_len, env_options)`` only, not on the number of
workers or on interruptions. DART noise and recovery perturbations (``semi_torchrl.data.dart``)
are hashes of ``(seed, episode, step)`` for the same reason.

Episode length: a test (evaluation) runs up to the town's cap of 2500 frames, but routes never
run out, so one collection episode could fill a small dataset with a single start and a single
traffic draw. Collection therefore truncates its episodes at ``episode_len`` frames (default
:data:`EPISODE_LEN` = 250, 50 s at 5 Hz): more episodes, hence more starts, routes and traffic
seeds, per dataset. Measured (docs/DESIGN.md, "More and shorter episodes"): 40k frames in
250-frame episodes against 20k in 500-frame ones closed the policy's train/held-out loss gap
(0.06 vs 0.14 → 0.09 vs 0.09).
``episode_len`` is the env's ``max_steps`` during collection (set it here, not in
``env_options``); ``None`` keeps the towns' own cap.

This file decides what a frame holds, so it is part of
:func:`~semi_torchrl.data.storage.code_fingerprint`: editing it refuses to resume old datasets.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import MultiAsyncCollector
from torchrl.envs import EnvBase

from semi_torchrl.data.dart import Perturbation, make_collect_policy, mix64
from semi_torchrl.data.storage import DatasetInfo, DatasetWriter
from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.torchrl_env import DictObsEnv
from semi_torchrl.envs.towns import WithTowns, check_collection_seed, get_town, is_eval_seed
from semi_torchrl.utils.threads import keep_torch_threads

__all__ = ["EPISODE_LEN", "EpisodeScheduleEnv", "collect", "episode_seed", "make_collect_env",
           "make_collect_policy"]

EPISODE_LEN = 250
"""Default frames per collection episode (50 s at 5 Hz; the towns' test cap is 2500)."""

def episode_seed(seed: int, episode: int) -> int:
    """Reset seed (route) of global episode ``episode``: a hash of both, never an eval seed.

    A hash rather than ``seed + episode``, so datasets of seeds 0 and 1 share no routes.
    """
    h = mix64(mix64(int(seed)) ^ int(episode))
    while is_eval_seed(h % 2**31):
        h = mix64(h)
    return check_collection_seed(h % 2**31)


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
) -> EnvBase:
    """The TorchRL env of one collection worker (module-level: picklable for worker processes)."""
    if single_thread:  # one worker per core: no intra-op threads competing with the others
        os.environ["OMP_NUM_THREADS"] = "1"
        torch.set_num_threads(1)
    return DictObsEnv(EpisodeScheduleEnv(towns, seed=seed, start=start, stride=stride, **options))


# ---------------------------------------------------------------------------------- collect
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
            "expert_state": td.get("expert_state"),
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


def _check_args(towns: tuple[str, ...], frames: int, seed: int, num_workers: int, noise: float,
                episode_len: int | None, env_options: dict[str, Any]) -> None:  # fmt: skip
    if not towns:
        raise ValueError("towns must name at least one town")
    for t in towns:
        if not get_town(t).train:
            warnings.warn(f"collecting in {t!r}, which is not a training town", stacklevel=3)
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be a positive int, got {frames!r}")
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive int, got {num_workers!r}")
    if not (isinstance(noise, int | float) and math.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite number ≥ 0, got {noise!r}")
    for w in range(num_workers):
        check_collection_seed(seed + w)  # every worker seed must be a collection seed
    if episode_len is not None and (isinstance(episode_len, bool) or not isinstance(episode_len, int)
                                    or episode_len < 1):
        raise ValueError(f"episode_len must be a positive int or None, got {episode_len!r}")
    if {"expert", "render_mode"} & set(env_options):
        raise ValueError("env_options may not set 'expert' (always on) or 'render_mode'")
    if "max_steps" in env_options:
        raise ValueError("env_options may not set 'max_steps': the episode length of a collection "
                         "is episode_len")


def _open_writer(
    out_dir: str | os.PathLike, towns: tuple[str, ...], frames: int, seed: int, num_workers: int,
    episode_len: int | None, env_options: dict[str, Any], noise: float, perturb: Perturbation | None = None,
) -> tuple[DatasetWriter, dict[str, Any]]:
    """Check the arguments, open (or resume) the dataset; returns the writer and the options of
    every worker's ``make_collect_env`` (shared with ``semi_torchrl.distributed``)."""
    _check_args(towns, frames, seed, num_workers, noise, episode_len, env_options)
    if env_options.get("confounded") and "light_source" not in env_options:
        # the expert drives: its light shows its own command, not the DART-perturbed action
        # (envs/driving_env.py, LIGHT_SOURCES); light_source="action" is the earlier design
        env_options = {**env_options, "light_source": "expert"}
    max_len = episode_len or max(get_town(t).max_steps for t in towns)
    config = json.loads(json.dumps(
        {"towns": list(towns), "frames": frames, "seed": seed, "noise": float(noise),
         "episode_len": episode_len, "env_options": env_options}
    ))  # fmt: skip
    if perturb is not None and perturb.active:  # off: the config of datasets from before the option
        config["perturb"] = perturb.to_config()
    writer = DatasetWriter(out_dir, config, max_episode_len=max_len,
                           resume={"episode_seed": "splitmix64(seed, episode) v1"})  # fmt: skip
    options = {**env_options, "single_thread": num_workers > 1}
    if episode_len is not None:
        options["max_steps"] = episode_len
    return writer, options


def _worker_starts(first: int, num_workers: int) -> list[int]:
    """Worker ``w``'s first episode at or after ``first`` (resume): the one ``≡ w (mod W)``."""
    return [first + (w - first) % num_workers for w in range(num_workers)]


def _collector_kwargs(frames_per_batch: int) -> dict[str, Any]:
    """The collector settings of every backend: endless, one *complete* episode per batch."""
    return dict(frames_per_batch=frames_per_batch, total_frames=-1, trajs_per_batch=1, traj_format="cat",
                auto_register_policy_transforms=False)  # fmt: skip


@contextmanager
def _local_collector(env_fns: Sequence[Callable[[], EnvBase]], policy: Any, frames_per_batch: int) -> Iterator[Any]:
    """The local backend's TorchRL collector over ``env_fns`` (one ``Collector`` in this process
    for one env, a ``MultiAsyncCollector`` of worker processes otherwise), shut down on exit.
    Shared by the collection and the DAgger rounds. The multi-process collector lowers this
    process's torch threads (``keep_torch_threads``): they are restored on exit."""
    with keep_torch_threads():
        if len(env_fns) == 1:
            from torchrl.collectors import Collector

            collector = Collector(env_fns[0], policy, **_collector_kwargs(frames_per_batch))
        else:
            collector = _MultiAsyncCollector(list(env_fns), policy, **_collector_kwargs(frames_per_batch))
        try:
            yield collector
        finally:
            collector.shutdown()
            _shutdown_weight_sync(collector)


class _MultiAsyncCollector(MultiAsyncCollector):
    """TorchRL's ``MultiAsyncCollector``, with its weight-sync schemes shut down when a worker
    fails to start.

    TorchRL 0.14 shuts the half-built collector down and re-raises, but leaves the schemes to
    their ``__del__``; the traceback keeps the collector alive until interpreter exit, where
    that ``__del__`` hangs (see ``_shutdown_weight_sync``). Observed: a worker spawned from a
    script without a ``__main__`` guard raised in its bootstrap and then never exited, so its
    parent waited on it for 35 min. A subclass, because the caller has no collector to clean
    up until ``__init__`` returns. ``_run_processes`` and ``_weight_sync_schemes`` are private
    TorchRL names; tests/test_library_internals.py pins them for the installed version.
    """

    def _run_processes(self) -> None:
        try:
            super()._run_processes()
        except BaseException:
            _shutdown_weight_sync(self)
            raise


def _shutdown_weight_sync(collector: Any) -> None:
    """Shut the collector's weight-sync schemes down now, while threads can still start.

    TorchRL 0.14's ``MultiAsyncCollector.shutdown`` leaves them to their ``__del__``, which puts
    on a multiprocessing queue (starting its feeder thread); when that ``__del__`` runs at
    interpreter exit (a collector still referenced from a module global or a traceback), the
    thread never starts and the process hangs instead of exiting (observed: a script hung
    13 min after its last line). Shutting them down is idempotent, so ``__del__`` is a no-op.
    """
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        try:
            scheme.shutdown()
        except Exception as err:  # clean-up after the collector is down: report, never mask
            warnings.warn(f"collector weight-sync shutdown failed: {err!r}", stacklevel=2)


def _commit_in_order(
    writer: DatasetWriter, episodes: Iterable[TensorDict], *, frames: int, seed: int, num_workers: int,
    progress: bool, on_episode: Callable[[DatasetInfo], None] | None,
) -> None:
    """Commit episodes (rows of ``_episode_frames``, arriving in any order) in episode order
    ``g = writer.episodes, g + 1, ...`` until ``frames`` are stored. Shared by the local and the
    Ray backends, so both write the same dataset."""
    from tqdm.auto import tqdm

    g = writer.episodes  # collection commits every episode it drives, in order
    pending: dict[int, TensorDict] = {}
    bar = tqdm(total=frames, initial=writer.frames, unit="frame", desc=f"collect {writer.path.name}",
               disable=not progress)  # fmt: skip
    try:
        for ep in episodes:
            pending[int(ep["episode"][0])] = ep
            while g in pending and writer.frames < frames:  # commit in episode order
                ep = pending.pop(g)
                info = writer.commit_episode(ep, episode_seed=episode_seed(seed, g), num_workers=num_workers)
                g += 1
                bar.update(ep.shape[0])
                bar.set_postfix(episodes=g)
                if on_episode is not None:
                    on_episode(info)
            if writer.frames >= frames:
                break
    finally:
        bar.close()


def collect(
    out_dir: str | os.PathLike,
    *,
    towns: Sequence[str] = ("central",),
    frames: int,
    seed: int,
    num_workers: int = 1,
    episode_len: int | None = EPISODE_LEN,
    env_options: dict[str, Any] | None = None,
    noise: float = 0.0,
    perturb: Perturbation | dict[str, Any] | None = None,
    progress: bool = True,
    on_episode: Callable[[DatasetInfo], None] | None = None,
    frames_per_batch: int = 128,
) -> DatasetInfo:
    """Collect (or resume collecting) at least ``frames`` expert frames into ``out_dir``.

    Stops after the first committed episode that reaches ``frames`` (episodes are never cut,
    so up to one episode more is stored). ``noise`` is the DART std of the executed action;
    ``perturb`` (a ``Perturbation`` or its mapping, default off) adds recovery perturbations.
    ``episode_len`` caps each episode (the env's ``max_steps``; ``None``: the towns' own cap,
    2500); an episode also ends at a collision, leaving the road or the ego blocked.
    ``on_episode`` is called after each commit (a hook for progress or tests).
    ``frames_per_batch`` is the collector's polling granularity: larger is cheaper per step
    but steps up to that many frames more past the end (never stored). Returns the
    final :class:`DatasetInfo`; running it again on a complete dataset returns at once.
    With ``num_workers > 1`` the workers are spawned processes: call it from a script under
    ``if __name__ == "__main__":``. ``semi_torchrl.distributed.collect_ray`` is the same on a
    Ray cluster (same dataset, bit for bit).
    """
    towns = tuple(towns)
    env_options = dict(env_options or {})
    perturb = Perturbation.from_config(perturb)
    writer, options = _open_writer(out_dir, towns, frames, seed, num_workers, episode_len, env_options, noise,
                                   perturb)
    if writer.frames >= frames:
        return writer.info

    # WithTowns: a collector's worker process also knows the driver's user towns
    env_fns = [WithTowns(partial(make_collect_env, towns, seed=seed, start=start, stride=num_workers,
                                 **options))
               for start in _worker_starts(writer.episodes, num_workers)]  # fmt: skip
    policy = make_collect_policy(noise, seed, perturb)
    with _local_collector(env_fns, policy, frames_per_batch) as collector:
        _commit_in_order(writer, map(_episode_frames, collector), frames=frames, seed=seed,
                         num_workers=num_workers, progress=progress, on_episode=on_episode)
    return writer.info
