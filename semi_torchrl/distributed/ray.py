"""The Ray backend: collection actors and evaluation tasks whose rollouts stay TorchRL's.

Why Ray actors and tasks of our own rather than ``torchrl.collectors.distributed.RayCollector``
(torchrl 0.14): its iterator stops at once with ``total_frames=-1`` (our collections are
endless until the dataset is full), its start-up waits on an untimed ``ray.get`` (a worker
that cannot be scheduled hangs the run), and a batch or a failure does not say which
collector it came from. Each actor here runs the local backend's own TorchRL ``Collector``
over its own episode stripe instead, so TorchRL still does every rollout.

Determinism, the same way as the local backend:

* **Collection.** Actor ``w`` of ``W`` drives episodes ``g ≡ w (mod W)`` through
  ``make_collect_env`` and ``make_collect_policy`` (the same env, policy and collector
  settings as ``semi_torchrl.data.collect``) and returns each *complete* episode already as
  dataset rows; the driver commits them in episode order with the local backend's own loop
  (``collection._commit_in_order``). So the dataset is the local one, bit for bit, whatever
  ``W``. An actor is asked for at most two episodes at a time and never for one more than
  two rounds (``2 W`` episodes) ahead of the last committed episode, so a fast worker cannot
  fill the driver's memory.
* **Evaluation.** One Ray task per (row, town, training seed, batch of routes) calls
  ``evaluate_policy`` itself (policy and VQ-VAE shipped once per row through the object
  store); the driver appends the returned ``RouteResult`` s to ``routes.jsonl`` in the order
  a local run writes them and skips routes already there (resume), so the file equals the
  local one.

Collection lives in ``distributed/ray_collection.py``.

Failures: a worker that dies (process killed, node lost, out of memory) is a
:class:`RayWorkerError` naming the worker or task; an exception raised *inside* a worker is
re-raised as itself (Ray's ``RayTaskError`` also is an instance of the original type), with a
note naming where it ran. A collection worker that has not started within
``start_timeout_s`` (no free CPU, a failing env) is an error too, never a hang.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from semi_torchrl.envs.towns import eval_route_seeds
from semi_torchrl.evaluation.evaluate import evaluate_policy
from semi_torchrl.evaluation.metrics import RouteResult
from semi_torchrl.evaluation.report import append_route_result, load_results
from semi_torchrl.evaluation.rollout import BASELINES
from semi_torchrl.methods import WithRegistry
from semi_torchrl.utils.io import repair_jsonl

__all__ = ["INSTALL_HINT", "RayOptions", "RayWorkerError", "evaluate_ray", "init_ray", "require_ray"]

INSTALL_HINT = "backend=ray needs `pip install -e .[ray]` (Ray is not installed in this environment)"
_LOCAL_ONLY = ("parallel", "num_workers")  # evaluate_policy keys of the local backend's own workers


class RayWorkerError(RuntimeError):
    """A Ray worker died or never started; the message names it."""


@dataclass(frozen=True)
class RayOptions:
    """Where the Ray backend runs and how wide (the main job's ``ray:`` section)."""

    address: str | None = None  # null: $RAY_ADDRESS (ray job submit), else a `ray start` instance here, else a new one
    num_workers: int = 2  # collection actors; evaluation tasks in flight
    num_cpus_per_worker: float = 1.0  # CPUs Ray reserves per worker (1: one env per core)
    route_batch: int | None = None  # routes per evaluation task (null: a town's routes; 1: most parallel)
    max_retries: int = 1  # an evaluation task whose worker died is re-run this often, then reported
    start_timeout_s: float = 300.0  # a collection worker not started by then is an error, not a hang
    num_gpus_per_worker: float = 0.0  # GPUs per evaluation task, for device=cuda (0.25: four share one)

    def __post_init__(self) -> None:
        for name in ("num_workers", "max_retries"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "num_workers" else 0):
                raise ValueError(f"ray.{name} must be an int ≥ {1 if name == 'num_workers' else 0}, got {v!r}")
        if self.route_batch is not None and (isinstance(self.route_batch, bool) or
                                             not isinstance(self.route_batch, int) or self.route_batch < 1):
            raise ValueError(f"ray.route_batch must be a positive int or null, got {self.route_batch!r}")
        if not self.num_cpus_per_worker > 0 or not self.start_timeout_s > 0:
            raise ValueError("ray.num_cpus_per_worker and ray.start_timeout_s must be > 0")
        if isinstance(self.num_gpus_per_worker, bool) or not self.num_gpus_per_worker >= 0:
            raise ValueError(f"ray.num_gpus_per_worker must be >= 0, got {self.num_gpus_per_worker!r}")

    @classmethod
    def of(cls, x: RayOptions | Mapping[str, Any] | None) -> RayOptions:
        """From a config section (a DictConfig or a dict), or the defaults for None."""
        if x is None or isinstance(x, cls):
            return x or cls()
        from semi_torchrl.utils.config import to_plain

        return cls(**dict(to_plain(x)))


def require_ray() -> Any:
    """The ``ray`` module, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as err:
        raise ImportError(INSTALL_HINT) from err
    return ray


def init_ray(address: str | None = None) -> Any:
    """Attach to (or start) the Ray instance once per process; an existing one is reused as is
    (a test's ``ray.init(num_cpus=2)``, or the job's own under ``ray job submit``)."""
    ray = require_ray()
    if not ray.is_initialized():  # a new local instance needs no dashboard; a cluster keeps its own
        ray.init(address=address, include_dashboard=False)
    return ray


def _check_resources(ray: Any, opts: RayOptions, gpus_per_worker: float = 0.0) -> None:
    """A worker that asks for more CPUs or GPUs than the cluster has would wait forever."""
    have = ray.cluster_resources()
    cpus, gpus = float(have.get("CPU", 0)), float(have.get("GPU", 0))
    if cpus < opts.num_cpus_per_worker:
        raise RayWorkerError(f"the Ray cluster has {cpus:g} CPU(s); a worker needs "
                             f"ray.num_cpus_per_worker={opts.num_cpus_per_worker:g}: no worker could start")
    if gpus < gpus_per_worker:
        raise RayWorkerError(f"the Ray cluster has {gpus:g} GPU(s); an evaluation task needs "
                             f"ray.num_gpus_per_worker={gpus_per_worker:g}: no task could start")


def _get(ray: Any, ref: Any, what: str) -> Any:
    """``ray.get`` with the worker named: its own exception re-raised, its death a RayWorkerError."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:  # raised inside the worker: keep its type
        if hasattr(err, "add_note"):
            err.add_note(f"(raised in Ray {what})")
        raise
    except ray.exceptions.RayError as err:  # the worker process or its node is gone
        raise RayWorkerError(f"Ray {what} died: {type(err).__name__}: {err}") from err


# ------------------------------------------------------------------------------ evaluation
def _eval_task(kwargs: dict[str, Any], policy: Any, vqvae: Any, routes: list[int], threads: int,
               registry: WithRegistry | None = None) -> list[RouteResult]:
    """``evaluate_policy`` on some routes of one (row, town, seed), inside a Ray worker.

    Runs exactly ``routes`` (``evaluate_policy(routes=...)``: its batching, its rollouts, its
    metrics) and returns them in the order it appended them to a private JSONL, which is the
    order a local run writes (a batch streams routes as they finish); ``registry``: the
    driver's user towns and methods, registered here first."""
    if registry is not None:
        registry.restore()
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory(prefix="semi-eval-") as tmp:
        jsonl = Path(tmp) / "routes.jsonl"
        out = {r.route: r for r in evaluate_policy(policy, vqvae=vqvae, jsonl_path=jsonl,
                                                   routes=routes, **kwargs)}
        appended = [r.route for r in load_results(jsonl)]
    return [out[i] for i in appended]


def evaluate_ray(
    rows: Sequence[Mapping[str, Any]],
    *,
    jsonl_path: str | os.PathLike | None = None,
    retry_failed: bool = False,
    options: RayOptions | Mapping[str, Any] | None = None,
) -> list[RouteResult]:
    """``evaluate_policy(**row, jsonl_path=..., retry_failed=...)`` for each row in turn, on Ray.

    Each row holds ``evaluate_policy``'s keyword arguments (``policy``, ``method``, ``towns``,
    ``num_routes``, ``max_steps``, ``vqvae``, ``n_s``, ``seeds``, ``env_options``, ``label``;
    its local-worker keys ``parallel``/``num_workers`` are dropped: a task is one worker).
    Returns what the local calls return, in their order, and appends the same lines to
    ``jsonl_path``; with ``options.route_batch`` null (a task per town and seed, batched as
    locally) also in the same order, so the file is the local one byte for byte. A worker that
    dies after ``options.max_retries`` re-runs is a RayWorkerError.
    """
    opts = RayOptions.of(options)
    on_gpu = sorted({str(r["device"]) for r in rows if str(r.get("device", "cpu")).startswith("cuda")})
    if on_gpu and not opts.num_gpus_per_worker > 0:  # Ray hides every GPU from a task that asks for none
        raise ValueError(f"device={on_gpu[0]} on Ray needs ray.num_gpus_per_worker > 0 (e.g. 1, or 0.25 "
                         "for four tasks per GPU): Ray shows a task only the GPUs it asked for")
    path = Path(jsonl_path) if jsonl_path is not None else None
    done: dict[tuple, RouteResult] = {}
    if path is not None and path.exists():
        repair_jsonl(path)
        done = {r.key: r for r in load_results(path) if not (retry_failed and r.failed)}

    order: list[tuple] = []  # every (town, route, seed, label) key, in evaluate_policy's order
    new: dict[tuple, RouteResult] = {}
    tasks: list[tuple[str, dict[str, Any], Any, Any, list[int]]] = []  # (name, kwargs, policy, vqvae, routes)
    for row in rows:
        kw = {k: v for k, v in dict(row).items() if k not in _LOCAL_ONLY}
        policy, vqvae = kw.pop("policy", None), kw.pop("vqvae", None)
        kw["label"] = kw.get("label") or kw["method"]
        seeds = [int(s) for s in kw.pop("seeds", (0,))]
        if kw["method"] in BASELINES:  # evaluate_policy's rule: one policy per training seed
            policies: list[Any] = [None] * len(seeds)
        else:
            policies = list(policy) if isinstance(policy, (list, tuple)) else [policy]
        if len(policies) != len(seeds):
            raise ValueError(f"got {len(policies)} policies for {len(seeds)} seeds; give one per seed")
        num_routes = int(kw.setdefault("num_routes", 10))
        for town in kw.pop("towns"):
            if kw.get("route_seeds") is None:  # an unknown town or route count fails here, at once
                eval_route_seeds(town, num_routes)
            for seed, pol in zip(seeds, policies, strict=True):
                keys = [(town, i, seed, kw["label"]) for i in range(num_routes)]
                if set(keys) & set(order):
                    raise ValueError(f"two rows evaluate {kw['label']!r} in {town} with seed {seed}: "
                                     "give them different labels")
                todo = [i for i, k in enumerate(keys) if k not in done]
                order += keys
                step = opts.route_batch or max(1, len(todo))
                unit = {**kw, "towns": [town], "seeds": (seed,)}
                what = f"evaluation task {kw['label']!r} {town} seed {seed}"
                for b in range(0, len(todo), step):
                    batch = todo[b : b + step]
                    tasks.append((f"{what} routes {batch}", unit, pol, vqvae, batch))
    if tasks:
        _run_eval_tasks(tasks, new, path, opts)
    return [new[k] if k in new else done[k] for k in order]  # (row, town, seed, route) order


def _run_eval_tasks(tasks: list, new: dict[tuple, RouteResult], path: Path | None, opts: RayOptions) -> None:
    """Run the tasks, ``num_workers`` at a time; commit their results in task order."""
    ray = init_ray(opts.address)
    _check_resources(ray, opts, opts.num_gpus_per_worker)
    remote = ray.remote(_eval_task).options(num_cpus=opts.num_cpus_per_worker, num_gpus=opts.num_gpus_per_worker,
                                            max_retries=opts.max_retries)
    threads = max(1, int(opts.num_cpus_per_worker))
    shipped: dict[int, Any] = {}  # id(object) -> its ObjectRef: each policy / VQ-VAE sent once
    registry = WithRegistry(None)  # the driver's user towns and methods, for every task

    def ship(obj: Any) -> Any:
        if obj is None:
            return None
        if id(obj) not in shipped:
            shipped[id(obj)] = ray.put(obj)
        return shipped[id(obj)]

    inflight: dict[Any, int] = {}
    finished: dict[int, list[RouteResult]] = {}
    submitted = committed = 0
    try:
        while committed < len(tasks):
            while len(inflight) < opts.num_workers and submitted < len(tasks):
                _, unit, pol, vq, batch = tasks[submitted]
                inflight[remote.remote(unit, ship(pol), ship(vq), batch, threads, registry)] = submitted
                submitted += 1
            (ref,), _ = ray.wait(list(inflight), num_returns=1)
            t = inflight.pop(ref)
            finished[t] = _get(ray, ref, tasks[t][0])
            while committed in finished:  # the local order: row, town, seed, then the task's own
                for r in finished.pop(committed):
                    if path is not None:
                        append_route_result(path, r)
                    new[r.key] = r
                committed += 1
    finally:
        for ref in inflight:
            ray.cancel(ref, force=True)

