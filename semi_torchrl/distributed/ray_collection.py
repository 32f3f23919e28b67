"""Collection on Ray: actors that each run the local backend's TorchRL ``Collector`` over one
episode stripe, the driver committing their episodes in episode order (``drive_ray``), for the
expert's collection (``collect_ray``) and the DAgger rounds' driving (``pipeline/dagger.py``).
Why actors of our own, determinism and failures: ``distributed/ray.py``'s docstring."""

from __future__ import annotations

import functools
import os
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from functools import partial
from typing import Any

import torch
from tensordict import TensorDict

from semi_torchrl.data.collection import (
    EPISODE_LEN,
    _collector_kwargs,
    _commit_in_order,
    _episode_frames,
    _open_writer,
    _worker_starts,
    make_collect_env,
    make_collect_policy,
)
from semi_torchrl.data.dart import Perturbation
from semi_torchrl.data.storage import DatasetInfo, DatasetWriter
from semi_torchrl.distributed.ray import (
    RayOptions,
    RayWorkerError,
    _check_resources,
    _get,
    init_ray,
)
from semi_torchrl.envs.towns import WithTowns

__all__ = ["collect_ray", "drive_ray"]

_AHEAD = 2  # rounds of W episodes a collection worker may run ahead of the last commit
_IN_FLIGHT = 2  # episodes asked of one collection worker at a time (it never idles between calls)


class _CollectWorker:
    """One Ray actor: the local backend's TorchRL ``Collector`` over one episode stripe (the
    expert's collection, or a DAgger round's policy driving)."""

    def __init__(self, env_fn: Callable[[], Any], policy: Any, *, frames_per_batch: int, threads: int,
                 keys: Sequence[str] | None = None) -> None:
        from torchrl.collectors import Collector

        torch.set_num_threads(threads)
        self._collector = Collector(env_fn, policy, **_collector_kwargs(frames_per_batch))
        self._episodes = iter(self._collector)
        self._keys = list(keys) if keys else None

    def ready(self) -> int:
        return os.getpid()

    def next_episode(self) -> TensorDict:
        """The next complete episode of this stripe, as dataset rows (only ``keys`` if given)."""
        ep = _episode_frames(next(self._episodes))
        return ep.select(*self._keys) if self._keys else ep


@functools.cache
def _remote_worker(ray: Any) -> Any:
    return ray.remote(_CollectWorker)


def _worker_name(w: int, start: int, stride: int) -> str:
    return f"collection worker {w} of {stride} (episodes {start}, {start + stride}, ...)"


def _wait_started(ray: Any, actors: Sequence[Any], names: Sequence[str], timeout: float) -> None:
    refs = {a.ready.remote(): w for w, a in enumerate(actors)}
    ready, pending = ray.wait(list(refs), num_returns=len(refs), timeout=timeout)
    for ref in ready:
        _get(ray, ref, names[refs[ref]])
    if pending:
        late = ", ".join(names[refs[r]] for r in pending)
        raise RayWorkerError(f"Ray {late} did not start within {timeout:g} s (ray.start_timeout_s); "
                             f"free resources: {ray.available_resources()}")


def _episodes(ray: Any, actors: Sequence[Any], starts: Sequence[int], names: Sequence[str],
              committed: Callable[[], int]) -> Iterator[TensorDict]:
    """Complete episodes from the actors as they finish (any order; the caller orders them)."""
    stride = len(actors)
    asked = list(starts)  # the next episode each actor will be asked for
    inflight: dict[Any, tuple[int, int]] = {}  # ref -> (worker, episode)
    busy = [0] * stride

    def ask() -> None:
        limit = committed() + _AHEAD * stride
        for w, actor in enumerate(actors):
            while busy[w] < _IN_FLIGHT and asked[w] < limit:
                inflight[actor.next_episode.remote()] = (w, asked[w])
                asked[w] += stride
                busy[w] += 1

    ask()
    while inflight:  # never empty: the next episode to commit is always asked for
        (ref,), _ = ray.wait(list(inflight), num_returns=1)
        w, ep = inflight.pop(ref)
        busy[w] -= 1
        yield _get(ray, ref, f"{names[w]} on episode {ep}")
        ask()


def collect_ray(
    out_dir: str | os.PathLike,
    *,
    towns: Sequence[str] = ("central",),
    frames: int,
    seed: int,
    num_workers: int | None = None,
    episode_len: int | None = EPISODE_LEN,
    env_options: dict[str, Any] | None = None,
    noise: float = 0.0,
    perturb: Perturbation | Mapping[str, Any] | None = None,
    progress: bool = True,
    on_episode: Callable[[DatasetInfo], None] | None = None,
    frames_per_batch: int = 128,
    options: RayOptions | Mapping[str, Any] | None = None,
) -> DatasetInfo:
    """``semi_torchrl.data.collect`` on Ray: the same arguments, the same dataset, bit for bit.

    ``num_workers`` Ray actors (default ``options.num_workers``) each run a TorchRL collector;
    the driver (this process) writes the dataset, so ``out_dir`` is on the driver's disk and
    resuming works as locally. Raises :class:`RayWorkerError` when a worker dies or does not
    start in time.
    """
    opts = RayOptions.of(options)
    workers = opts.num_workers if num_workers is None else num_workers
    towns = tuple(towns)
    perturb = Perturbation.from_config(perturb)
    writer, env_opts = _open_writer(out_dir, towns, frames, seed, workers, episode_len,
                                    dict(env_options or {}), noise, perturb)
    if writer.frames >= frames:
        return writer.info
    env_opts["single_thread"] = True  # one env per reserved CPU
    drive_ray(writer, lambda start, stride: WithTowns(partial(make_collect_env, towns, seed=seed,
                                                              start=start, stride=stride, **env_opts)),
              make_collect_policy(noise, seed, perturb), num_workers=workers, frames=frames, seed=seed,
              progress=progress, on_episode=on_episode, frames_per_batch=frames_per_batch, options=opts)
    return writer.info


def drive_ray(
    writer: DatasetWriter,
    env_fn_of: Callable[[int, int], Callable[[], Any]],
    policy: Any,
    *,
    num_workers: int,
    frames: int,
    seed: int,
    progress: bool = True,
    on_episode: Callable[[DatasetInfo], None] | None = None,
    frames_per_batch: int = 128,
    options: RayOptions | Mapping[str, Any] | None = None,
    keys: Sequence[str] | None = None,
) -> None:
    """Drive episodes on ``num_workers`` Ray actors until ``writer`` holds ``frames`` frames,
    committed in episode order (``_commit_in_order``, as the local backend does).

    ``env_fn_of(start, stride)`` is worker ``start``'s env factory over the episodes ``start,
    start + stride, ...`` (``make_collect_env``'s schedule); ``policy`` is shipped to every
    actor (a TensorDict module or the collection's expert policy). Shared by ``collect_ray``
    and the DAgger rounds (``pipeline/dagger.py``), so both give their local datasets."""
    opts = RayOptions.of(options)
    ray = init_ray(opts.address)
    _check_resources(ray, opts)
    threads = max(1, int(opts.num_cpus_per_worker))
    tag = uuid.uuid4().hex[:8]
    starts = _worker_starts(writer.episodes, num_workers)
    names = [_worker_name(w, s, num_workers) for w, s in enumerate(starts)]
    worker_cls = _remote_worker(ray)
    actors = [
        worker_cls.options(name=f"semi-collect-{tag}-w{w}", num_cpus=opts.num_cpus_per_worker,
                           max_restarts=0, max_task_retries=0).remote(
            env_fn_of(s, num_workers), policy, frames_per_batch=frames_per_batch, threads=threads, keys=keys)
        for w, s in enumerate(starts)
    ]  # fmt: skip
    try:
        _wait_started(ray, actors, names, opts.start_timeout_s)
        episodes = _episodes(ray, actors, starts, names, lambda: writer.episodes)
        try:
            _commit_in_order(writer, episodes, frames=frames, seed=seed, num_workers=num_workers,
                             progress=progress, on_episode=on_episode)
        finally:
            episodes.close()
    finally:
        for a in actors:
            ray.kill(a)
