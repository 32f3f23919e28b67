"""Running the closed-loop tests of a row (one method) or of several rows: plan, then drive.

The env, the transforms and the policy preparation are :mod:`semi_torchrl.evaluation.rollout`;
this module decides which routes still need driving (resume from the JSONL), and where they run:
in this process, or shard by shard on worker processes (:mod:`semi_torchrl.evaluation.workers`).

Why ``evaluate_rows_local`` runs every row in **one** worker pool: each row in its own pool paid
the spawn and import of fresh workers and left a core idle while the row's last shard finished
(measured in the main job: 20–35 s between rows, four rows; benchmarks/results/bench_eval_rows.md
times one pool against a pool per row). Planned together, the shards of all rows (the policy, then
the expert, zero and stop rows) form one queue, so both workers stay busy until the last route;
each worker receives every row's policy once. The per-route results are the same as row by row (a
route's result depends only on its policy and route seed; tested).
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from semi_torchrl.envs.towns import check_collection_seed, eval_route_seeds, get_town
from semi_torchrl.evaluation.batched import RouteShard, run_routes_batched, split_shards
from semi_torchrl.evaluation.device import models_on, on_device
from semi_torchrl.evaluation.invariant import RowwiseActor
from semi_torchrl.evaluation.metrics import RouteResult, route_metrics
from semi_torchrl.evaluation.report import append_route_result, load_results
from semi_torchrl.evaluation.rollout import (
    BASELINES,
    DEFAULT_BATCH,
    DEFAULT_BATCH_INVARIANT,
    Baseline,
    _eval_mode,
    _is_sequence,
    _resolve_n_s,
    _row,
    eval_transforms,
    make_eval_env,
    prepare_policy,
)
from semi_torchrl.evaluation.workers import run_shards
from semi_torchrl.methods import DEFAULT_N_S
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.utils.device import check_device
from semi_torchrl.utils.io import repair_jsonl

__all__ = ["TIMINGS", "evaluate_policy", "evaluate_rows_local"]

CPU = torch.device("cpu")

# Wall-clock stamps (``time.time()``) of the last ``_drive`` in this process: ``drive_start``,
# ``drive_end`` and, with worker processes, ``first_shard_start`` and ``workers_ready`` (the
# earliest, and the ``num_workers``-th earliest, start of a shard: the pool's start-up ends
# there). Why: benchmarks/bench_eval_e2e.py splits a run of the recipe into start-up and
# rollout with them (the recipe writes them out when asked); nothing else reads them.
TIMINGS: dict[str, float] = {}


def _frames_done(env: Any) -> int:
    """Steps the underlying DrivingEnv took (for a failure record); 0 if unknown."""
    try:
        return int(env.steps)  # TorchRL forwards the attribute to the wrapped DrivingEnv
    except AttributeError:
        return 0


def _failure(town: str, route: int, seed: int, label: str, err: BaseException, frames: int) -> RouteResult:
    reason = f"{type(err).__name__}: {err}".strip()
    return RouteResult.failure(town=town, route=route, seed=seed, method=label,
                               reason=reason[:500], frames=frames)


def _run_route(
    policy: Any, *, method: str, label: str, town: str, route: int, route_seed: int,
    seed: int, max_steps: int, vqvae: VQVAE | None, n_s: int, env_options: dict, split: str = "eval",
    device: torch.device = CPU,
) -> RouteResult:
    """One test; any exception of the policy, env or metrics becomes a recorded failure.
    ``policy`` and ``vqvae`` are already on ``device`` (``models_on``)."""
    env = make_eval_env(town, route_seed, method=method, vqvae=vqvae, n_s=n_s, split=split,
                        max_steps=max_steps, device=device, **env_options)
    try:
        actor = prepare_policy(policy, method, env)
        actor = on_device(actor, None if policy is None else actor, device)
        try:
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                td = env.rollout(max_steps, actor, break_when_any_done=True)
            return route_metrics(td, town=town, route=route, method=label, seed=seed,
                                 route_seed=route_seed, max_steps=max_steps)
        except Exception as err:  # noqa: BLE001  (any policy bug is a failed route)
            return _failure(town, route, seed, label, err, _frames_done(env))
    finally:
        env.close()


def _run_shard(shard: RouteShard, policy: Any, *, method: str, label: str, vqvae: VQVAE | None,
               env_options: dict, batch: int, batch_invariant: bool, device: str = "cpu",
               on_result: Callable[[RouteResult], None]) -> list[RouteResult]:
    """A shard's routes, ``batch`` at a time; if the batch raises, the routes it had not
    finished run one at a time, so each failure is recorded against its own route. The
    networks run on ``device``, copied there in this process (``evaluation.device``)."""
    row = _row(method)
    dev = torch.device(device)
    policy, vqvae = models_on(dev, policy, vqvae)
    opts = {**env_options, **(row.env_options if isinstance(row, Baseline) else {})}
    rowwise = batch_invariant and not isinstance(row, Baseline)  # a baseline runs no network

    def prepare(p: Any, env: Any) -> Any:
        actor = prepare_policy(p, method, env)
        return on_device(RowwiseActor(actor) if rowwise else actor, None if p is None else actor, dev)

    finished: dict[int, RouteResult] = {}

    def keep(r: RouteResult) -> None:
        finished[r.route] = r
        on_result(r)

    with _eval_mode(policy):
        if batch > 1 and len(shard.routes) > 1:
            try:
                run_routes_batched(
                    policy, prepare=prepare,
                    make_transforms=lambda: eval_transforms(method, vqvae, shard.n_s, rowwise=rowwise, device=dev),
                    town=shard.town, routes=shard.routes, method=method, label=label,
                    seed=shard.seed, max_steps=shard.max_steps, env_options=opts, batch=batch,
                    on_result=keep, split=shard.split)
            except Exception:  # noqa: BLE001  (re-run one by one below: per-route failures)
                pass
        for i, rs in shard.routes:
            if i not in finished:
                keep(_run_route(policy, method=method, label=label, town=shard.town, route=i,
                                route_seed=rs, seed=shard.seed, max_steps=shard.max_steps,
                                vqvae=vqvae, n_s=shard.n_s, env_options=env_options, split=shard.split,
                                device=dev))
    return [finished[i] for i, _ in shard.routes]


def _worker_shard(payload: dict, item: tuple[int, RouteShard]) -> tuple[float, list[RouteResult]]:
    """Worker-side entry of ``workers.run_shards``: row ``i``'s shard with this worker's copy
    of that row's policy; returns when the worker began it (``TIMINGS``) and its results."""
    began = time.time()
    i, shard = item
    row = payload[i]
    return began, _run_shard(shard, row["policies"][shard.seed], method=row["method"], label=row["label"],
                             vqvae=row["vqvae"], env_options=row["env_options"], batch=row["batch"],
                             batch_invariant=row["batch_invariant"], device=row["device"],
                             on_result=lambda r: None)


@dataclass
class _Plan:
    """One row's routes: those still to drive (``shards``), those already in the JSONL (``done``)."""

    label: str
    order: list[tuple]  # the (town, route, seed, label) keys in the returned order
    done: dict[tuple, RouteResult]
    shards: list[RouteShard]
    policies: dict[int, Any]
    kw: dict[str, Any]  # method, label, vqvae, env_options, batch, batch_invariant
    path: Path | None
    new: dict[tuple, RouteResult] = field(default_factory=dict)

    def finish(self, r: RouteResult) -> None:
        if self.path is not None:
            append_route_result(self.path, r)
        self.new[r.key] = r

    def results(self) -> list[RouteResult]:
        return [self.new[k] if k in self.new else self.done[k] for k in self.order]


def _plan(
    policy: Any, *, method: str, towns: Sequence[str], num_routes: int = 10, max_steps: int | None = None,
    vqvae: VQVAE | None = None, n_s: int | None = None, seeds: Sequence[int] = (0,),
    env_options: dict | None = None, jsonl_path: str | os.PathLike | None = None, batch: int = DEFAULT_BATCH,
    label: str | None = None, retry_failed: bool = False, routes: Sequence[int] | None = None,
    route_seeds: Sequence[int] | None = None, batch_invariant: bool = DEFAULT_BATCH_INVARIANT,
    first_route: int = 0, device: str = "cpu",
) -> _Plan:
    """Every argument of ``evaluate_policy`` checked, and the routes it still has to drive."""
    _row(method)  # a clear error for an unknown method, before any env is built
    device = str(check_device(device))  # a string: it travels to workers that never touched CUDA
    label = label or method
    env_options = dict(env_options or {})
    if "max_steps" in env_options:
        raise ValueError("pass max_steps as an argument, not in env_options")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an int >= 1, got {batch!r}")
    seeds = [int(s) for s in seeds]
    if len(set(seeds)) != len(seeds) or not seeds:
        raise ValueError(f"seeds must be distinct training seeds, got {seeds}")
    if method in BASELINES:
        policies: list[Any] = [None] * len(seeds)
    elif isinstance(policy, (list, tuple)):
        policies = list(policy)
    else:
        policies = [policy]
    if len(policies) != len(seeds):
        raise ValueError(f"got {len(policies)} policies for {len(seeds)} seeds; give one per seed")
    by_seed = dict(zip(seeds, policies, strict=True))
    towns = list(towns)
    for t in towns:
        get_town(t)
    if isinstance(first_route, bool) or not isinstance(first_route, int) or first_route < 0:
        raise ValueError(f"first_route must be an int >= 0, got {first_route!r}")
    if route_seeds is not None and first_route:
        raise ValueError("first_route selects evaluation routes; route_seeds replaces them: give one")
    if routes is not None:
        routes = sorted({int(i) for i in routes})
        bad = [i for i in routes if not first_route <= i < first_route + num_routes]
        if bad:
            raise ValueError(f"routes {bad} outside [{first_route}, {first_route + num_routes}) "
                             f"(first_route={first_route}, num_routes={num_routes})")
    if route_seeds is not None:  # validation routes: collection seeds, never an evaluation route
        route_seeds = [check_collection_seed(int(s)) for s in route_seeds]
        if not route_seeds or num_routes != len(route_seeds):
            raise ValueError(f"route_seeds: give num_routes={num_routes} collection seeds, got {route_seeds}")
    path = Path(jsonl_path) if jsonl_path is not None else None
    done: dict[tuple, RouteResult] = {}
    if path is not None and path.exists():
        if repair_jsonl(path):
            warnings.warn(f"{path}: dropping a truncated last line", stacklevel=3)
        done = {r.key: r for r in load_results(path) if not (retry_failed and r.failed)}
    order: list[tuple] = []
    shards: list[RouteShard] = []
    for town in towns:
        cap = max_steps if max_steps is not None else get_town(town).max_steps
        # (route index, reset seed); an evaluation route's index is its seed's, whatever first_route
        indexed = list(enumerate(route_seeds if route_seeds is not None
                                 else eval_route_seeds(town, first_route + num_routes)[first_route:],
                                 start=first_route))
        if routes is not None:
            indexed = [indexed[i - first_route] for i in routes]
        for seed, pol in by_seed.items():
            k_ns = _resolve_n_s(pol, method, n_s) if _is_sequence(method) else DEFAULT_N_S
            order += [(town, i, seed, label) for i, _ in indexed]
            todo = tuple((i, rs) for i, rs in indexed if (town, i, seed, label) not in done)
            if todo:
                shards.append(RouteShard(town, seed, todo, cap, k_ns, "eval" if route_seeds is None else "collect"))
    kw = dict(method=method, label=label, vqvae=vqvae, env_options=env_options, batch=batch,
              batch_invariant=bool(batch_invariant), device=device)
    return _Plan(label, order, done, shards, by_seed, kw, path)


def _drive(plans: Sequence[_Plan], *, parallel: bool, num_workers: int) -> None:
    """Drive every plan's shards: in this process, in turn, or as one queue on ``num_workers``
    worker processes (a shard whose worker died twice is recorded as failed routes)."""
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be an int >= 1, got {num_workers!r}")
    TIMINGS.clear()
    TIMINGS["drive_start"] = time.time()
    try:
        _drive_on(plans, parallel=parallel, num_workers=num_workers)
    finally:
        TIMINGS["drive_end"] = time.time()


def _drive_on(plans: Sequence[_Plan], *, parallel: bool, num_workers: int) -> None:
    """``_drive``'s work, on its checked arguments."""
    if not (parallel and num_workers > 1):
        for plan in plans:
            for shard in plan.shards:
                _run_shard(shard, plan.policies[shard.seed], on_result=plan.finish, **plan.kw)
        return
    items = [(i, s) for i, plan in enumerate(plans) for s in split_shards(plan.shards, num_workers)]
    if not items:
        return
    payload = {i: {"policies": plan.policies, **plan.kw} for i, plan in enumerate(plans) if plan.shards}

    def lost(item: tuple[int, RouteShard], reason: str) -> None:
        i, shard = item
        warnings.warn(f"evaluation of {plans[i].label} in {shard.town} (seed {shard.seed}, routes "
                      f"{[r for r, _ in shard.routes]}): {reason}; retrying", stacklevel=4)

    starts: list[float] = []

    def done(item: tuple[int, RouteShard], out: tuple[float, list[RouteResult]]) -> None:
        began, rs = out
        starts.append(began)
        for r in rs:
            plans[item[0]].finish(r)

    gone = run_shards(_worker_shard, items, payload=payload, num_workers=num_workers, on_lost=lost,
                      on_done=done)
    if starts:
        starts.sort()
        TIMINGS["first_shard_start"] = starts[0]
        TIMINGS["workers_ready"] = starts[min(num_workers, len(starts)) - 1]
    for i, shard in gone:  # died twice: recorded as failures, the evaluation goes on
        for r, _ in shard.routes:
            plans[i].finish(RouteResult.failure(town=shard.town, route=r, seed=shard.seed,
                                                method=plans[i].label, frames=0,
                                                reason="worker process died twice on this shard"))


def evaluate_policy(
    policy: Any,
    *,
    method: str,
    towns: Sequence[str],
    num_routes: int = 10,
    max_steps: int | None = None,
    vqvae: VQVAE | None = None,
    n_s: int | None = None,
    seeds: Sequence[int] = (0,),
    env_options: dict | None = None,
    jsonl_path: str | os.PathLike | None = None,
    parallel: bool = False,
    num_workers: int = 2,
    batch: int = DEFAULT_BATCH,
    label: str | None = None,
    retry_failed: bool = False,
    routes: Sequence[int] | None = None,
    route_seeds: Sequence[int] | None = None,
    batch_invariant: bool = DEFAULT_BATCH_INVARIANT,
    first_route: int = 0,
    device: str = "cpu",
) -> list[RouteResult]:
    """Evaluate one method on ``num_routes`` routes of each town; one ``RouteResult`` per test.

    Args:
        policy: a TensorDict policy (``make_policy``/``load_policy``), or a sequence of them,
            one per entry of ``seeds`` (training seeds). Ignored for the ``BASELINES``.
        method: one of ``EVAL_METHODS``; decides the env transforms.
        max_steps: episode cap (None: each town's own ``max_steps``).
        n_s: frames per sequence (None: the policy's own n_s, else 4).
        seeds: training seeds of the policies, recorded as ``RouteResult.seed`` (the
            method-seed dimension of the CIs).
        env_options: more ``make_env`` options (``bev_size``, ``confounded``, ``density``...).
        jsonl_path: stream results here; routes already in it are skipped (resume) and
            returned as loaded. ``retry_failed`` re-runs recorded failures.
        parallel: shard the routes over ``num_workers`` worker processes (each runs its
            routes batched, see ``evaluation.workers``).
        batch: routes of a town stepped together in one ``SerialEnv`` (one encoder and policy
            call per step for all of them; ``evaluation.batched``); 1 = one route at a time.
            With ``batch_invariant`` (the default) every route's results are one-at-a-time
            evaluation's, bit for bit.
        batch_invariant: encode and act on each route alone inside the batched step, so every
            route's results equal one-at-a-time evaluation's bit for bit, whatever ``batch``,
            ``parallel`` / ``num_workers`` or a resume (``evaluation.invariant``; 0.90-0.95× the
            frames/s). False: one encoder and policy call for the whole batch, whose floats at
            full model size change with the row count (the CPU kernels do), so ``batch``, the
            workers and a resume can each change a route's drive; results committed before
            batch-invariant evaluation became the default were computed so
            (benchmarks/results/evidence_batch_invariant.md).
        label: the name in the results (default ``method``).
        routes: only these route indices (each in ``[first_route, first_route + num_routes)``)
            of every town, e.g. one task's share of a distributed evaluation; None: all
            ``num_routes``.
        route_seeds: ``num_routes`` collection seeds to drive instead of the evaluation routes
            (validation routes of the training town, as ``dagger.select=drive`` uses them).
        first_route: drive evaluation routes ``first_route .. first_route + num_routes - 1``
            (``eval_route_seeds(town, first_route + num_routes)[first_route:]``), recorded under
            those indices, so their results never pair with another range's; 0: the first
            ``num_routes``. Routes past the ones the defaults were chosen on: docs/tuning.md.
        device: ``cpu``, ``cuda`` or ``cuda:N``: where the encoder and the policy run; the
            simulator, the records and the results stay on the CPU (``evaluation.device``).

    Returns the results in (town, seed, route) order, whatever order they finished in.
    """
    plan = _plan(policy, method=method, towns=towns, num_routes=num_routes, max_steps=max_steps,
                 vqvae=vqvae, n_s=n_s, seeds=seeds, env_options=env_options, jsonl_path=jsonl_path,
                 batch=batch, label=label, retry_failed=retry_failed, routes=routes,
                 route_seeds=route_seeds, batch_invariant=batch_invariant, first_route=first_route,
                 device=device)
    _drive([plan], parallel=parallel, num_workers=num_workers)
    return plan.results()


def evaluate_rows_local(rows: Sequence[Mapping[str, Any]], *, jsonl_path: str | os.PathLike | None = None,
                        retry_failed: bool = False) -> list[RouteResult]:
    """``evaluate_policy(**row)`` for every row, the rows' results in row order; rows that all
    ask for ``parallel`` with the same ``num_workers`` share one worker pool (module docstring)."""
    rows = [dict(r) for r in rows]
    modes = [(bool(r.pop("parallel", False)), r.pop("num_workers", 2)) for r in rows]
    plans = [_plan(**r, jsonl_path=jsonl_path, retry_failed=retry_failed) for r in rows]
    if len(set(modes)) == 1:
        _drive(plans, parallel=modes[0][0], num_workers=modes[0][1])
    else:  # rows that run differently: each its own way, in turn
        for plan, (parallel, num_workers) in zip(plans, modes, strict=True):
            _drive([plan], parallel=parallel, num_workers=num_workers)
    return [res for plan in plans for res in plan.results()]
