"""Closed-loop evaluation (paper §5.1): every method drives every route of every town once.

Why this shape:

* The policy sees exactly what it saw in training, built by TorchRL transforms on the env,
  never by ad-hoc state in a loop: ``cnn`` reads ``pixels``; latent methods get
  :class:`~semi_torchrl.transforms.VQEncode` (``latent [D, h, w]``); sequence methods
  (``sw``/``semi``/``dropout``) also get ``UnsqueezeTransform(-4)`` + ``CatFrames(N=n_s,
  dim=-4, padding="same")``, so ``latent`` is ``[n_s, D, h, w]`` = the last n_s frames,
  oldest first, with frame 0 repeated at an episode start (the training padding of
  :mod:`semi_torchrl.data.sequences`). Masking is training-only: no mask transform is built here.
* One test = one route seed driven from its reset until done or ``max_steps``, under
  ``torch.no_grad()`` and deterministic exploration. By default ``batch`` routes of a town run
  together in one ``SerialEnv`` (:mod:`semi_torchrl.evaluation.batched`: one encoder and policy
  call per step; an ended route's slot takes the next one), with the same per-route results as
  ``batch=1`` (``env.rollout(max_steps, policy, break_when_any_done=True)`` on a fresh env);
  ``parallel=True`` shards the routes over worker processes
  (:mod:`semi_torchrl.evaluation.workers`).
* A route on which the policy (or the env, e.g. ``ValueError`` on NaN actions) raises becomes
  ``RouteResult.failure(reason=...)`` and the evaluation goes on: one bad route must not
  lose hours of finished ones. ``KeyboardInterrupt`` still stops it.
* Each finished route is appended to a JSONL file at once (fsync); a re-run skips the
  routes already there (key: town, route, seed, method), so an interrupted evaluation resumes.
* ``BASELINES`` (:mod:`semi_torchrl.evaluation.baselines`: expert, zero, stop) are rows like
  any other.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchrl.envs import CatFrames, TransformedEnv, UnsqueezeTransform
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from semi_torchrl._utils.io import repair_jsonl
from semi_torchrl.envs import make_env
from semi_torchrl.envs.towns import eval_route_seeds, get_town
from semi_torchrl.evaluation.baselines import (
    BASELINES,
    Baseline,
    constant_policy,
    stop_policy,
    zero_policy,
)
from semi_torchrl.evaluation.batched import RouteShard, run_routes_batched, split_shards
from semi_torchrl.evaluation.metrics import RouteResult, route_metrics
from semi_torchrl.evaluation.report import append_route_result, load_results
from semi_torchrl.evaluation.workers import run_shards
from semi_torchrl.methods import DEFAULT_N_S, METHODS, Method, get_method
from semi_torchrl.modules.transforms import VQEncode
from semi_torchrl.modules.vqvae import VQVAE

__all__ = [
    "Baseline", "BASELINES", "EVAL_METHODS", "eval_transforms", "make_eval_env", "zero_policy",
    "stop_policy", "constant_policy", "reference_results", "policy_n_s", "prepare_policy",
    "evaluate_policy",
]


EVAL_METHODS = (*METHODS, *BASELINES)
DEFAULT_BATCH = 8  # routes stepped together (benchmarks/results/bench_eval.md)


def reference_results(results: Sequence[RouteResult]) -> list[RouteResult] | None:
    """The expert's rows among ``results`` (``reference=`` of the report); None if absent."""
    ref = [r for r in results if r.method in BASELINES and BASELINES[r.method].reference]
    return ref or None


def _row(method: str) -> Method | Baseline:
    """The registry record of a learned method, or a baseline row."""
    if method in BASELINES:
        return BASELINES[method]
    if method in METHODS:
        return get_method(method)
    raise ValueError(f"unknown method {method!r}; valid: {', '.join(EVAL_METHODS)}")


def _reads_latent(method: str) -> bool:
    return isinstance(r := _row(method), Method) and r.needs_vqvae


def _is_sequence(method: str) -> bool:
    return isinstance(r := _row(method), Method) and r.needs_vqvae and r.sequence


def eval_transforms(method: str, vqvae: VQVAE | None = None, n_s: int = DEFAULT_N_S) -> list[Transform]:
    """The observation transforms ``method`` needs on top of ``make_env`` (no masking)."""
    if not _reads_latent(method):
        return []
    if not isinstance(vqvae, VQVAE):
        raise ValueError(f"method {method!r} reads VQ-VAE latents: pass vqvae=<a trained VQVAE>")
    ts: list[Transform] = [VQEncode(vqvae.eval(), finetune=False)]  # frozen at test time
    if _is_sequence(method):
        if isinstance(n_s, bool) or not isinstance(n_s, int) or n_s < 1:
            raise ValueError(f"n_s must be an int >= 1, got {n_s!r}")
        # CatFrames concatenates along an existing dim: add the time dim first so the result
        # is [n_s, D, h, w] rather than [n_s * D, h, w].
        ts += [
            UnsqueezeTransform(-4, in_keys=["latent"]),
            CatFrames(N=n_s, dim=-4, in_keys=["latent"], padding="same"),
        ]
    return ts


def make_eval_env(
    town: str,
    seed: int,
    *,
    method: str,
    vqvae: VQVAE | None = None,
    n_s: int = DEFAULT_N_S,
    **env_options: Any,
) -> TransformedEnv:
    """``make_env(town, seed=seed, split="eval")`` plus the transforms ``method`` reads.

    ``seed`` must be an evaluation route seed (see ``eval_route_seeds``); ``method="expert"``
    turns on the env's privileged expert (``expert=True``).
    """
    row = _row(method)
    transforms = eval_transforms(method, vqvae, n_s)
    if isinstance(row, Baseline):
        env_options = {**env_options, **row.env_options}
    env = make_env(town, seed=seed, split="eval", **env_options)
    env = TransformedEnv(env)
    for t in transforms:
        env.append_transform(t)
    return env


def _net(policy: Any) -> Any:
    return getattr(policy, "module", policy)


def policy_n_s(policy: Any) -> int | None:
    """The n_s a ``SEMIPolicy`` was built with (None: single frame or not a SEMIPolicy)."""
    shape = getattr(_net(policy), "in_shape", None)
    return int(shape[0]) if shape is not None and len(shape) == 4 else None


def _resolve_n_s(policy: Any, method: str, n_s: int | None) -> int:
    built = policy_n_s(policy) if _is_sequence(method) else None
    if n_s is None:
        return built or DEFAULT_N_S
    if built is not None and built != n_s:
        raise ValueError(f"the policy was built for n_s={built} frames, but n_s={n_s} was asked")
    return n_s


def prepare_policy(policy: Any, method: str, env: TransformedEnv) -> Any:
    """The module to roll out on ``env`` (``make_eval_env``'s): a baseline row is built here,
    a latent method's policy is switched to read ``latent``, and its input shape is checked
    against the env's (a mismatch is a ValueError naming both, not 50 failed routes)."""
    row = _row(method)
    if isinstance(row, Baseline):
        return row.make(env)
    if policy is None:
        raise ValueError(f"method {method!r} needs a policy")
    if row.needs_vqvae and hasattr(policy, "with_latent_key"):
        policy = policy.with_latent_key("latent")
    _check_shapes(policy, method, env)
    return policy


def _check_shapes(policy: Any, method: str, env: TransformedEnv) -> None:
    """A policy/env size mismatch is a configuration error, not 50 failed routes."""
    net = _net(policy)
    spec = env.observation_spec
    if not _reads_latent(method) and hasattr(net, "image_size"):
        got = tuple(spec["pixels"].shape[-2:])
        if got != tuple(net.image_size):
            raise ValueError(f"the cnn policy expects {net.image_size} images, the env gives {got}: "
                             "set bev_size to the training size")
    elif _reads_latent(method) and hasattr(net, "in_shape"):
        want = tuple(net.in_shape)
        got = tuple(spec["latent"].shape[env.batch_dims:])  # a batched (SerialEnv) spec has a batch dim
        if got != want:
            raise ValueError(f"the {method} policy expects latent {want}, the env gives {got}: "
                             "check bev_size, the VQ-VAE and n_s")


@contextlib.contextmanager
def _eval_mode(module: Any) -> Iterator[None]:
    """Eval mode during the rollout, the caller's train/eval flag restored afterwards."""
    was = getattr(module, "training", None)
    if isinstance(module, nn.Module):
        module.eval()
    try:
        yield
    finally:
        if isinstance(module, nn.Module) and was:
            module.train()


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
    seed: int, max_steps: int, vqvae: VQVAE | None, n_s: int, env_options: dict,
) -> RouteResult:
    """One test; any exception of the policy, env or metrics becomes a recorded failure."""
    env = make_eval_env(town, route_seed, method=method, vqvae=vqvae, n_s=n_s,
                        max_steps=max_steps, **env_options)
    try:
        actor = prepare_policy(policy, method, env)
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
               env_options: dict, batch: int,
               on_result: Callable[[RouteResult], None]) -> list[RouteResult]:
    """A shard's routes, ``batch`` at a time; if the batch raises, the routes it had not
    finished run one at a time, so each failure is recorded against its own route."""
    row = _row(method)
    opts = {**env_options, **(row.env_options if isinstance(row, Baseline) else {})}
    finished: dict[int, RouteResult] = {}

    def keep(r: RouteResult) -> None:
        finished[r.route] = r
        on_result(r)

    with _eval_mode(policy):
        if batch > 1 and len(shard.routes) > 1:
            try:
                run_routes_batched(
                    policy, prepare=lambda p, env: prepare_policy(p, method, env),
                    make_transforms=lambda: eval_transforms(method, vqvae, shard.n_s),
                    town=shard.town, routes=shard.routes, method=method, label=label,
                    seed=shard.seed, max_steps=shard.max_steps, env_options=opts, batch=batch,
                    on_result=keep)
            except Exception:  # noqa: BLE001  (re-run one by one below: per-route failures)
                pass
        for i, rs in shard.routes:
            if i not in finished:
                keep(_run_route(policy, method=method, label=label, town=shard.town, route=i,
                                route_seed=rs, seed=shard.seed, max_steps=shard.max_steps,
                                vqvae=vqvae, n_s=shard.n_s, env_options=env_options))
    return [finished[i] for i, _ in shard.routes]


def _worker_shard(payload: dict, shard: RouteShard) -> list[RouteResult]:
    """Worker-side entry of ``workers.run_shards``: the shard with this worker's policy copy."""
    return _run_shard(shard, payload["policies"][shard.seed], method=payload["method"],
                      label=payload["label"], vqvae=payload["vqvae"],
                      env_options=payload["env_options"], batch=payload["batch"],
                      on_result=lambda r: None)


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
        parallel: shard the routes over ``num_workers`` spawned processes (each runs its
            routes batched, see ``evaluation.workers``); results are the same as serial.
        batch: routes of a town stepped together in one ``SerialEnv`` (one encoder and policy
            call per step for all of them; ``evaluation.batched``); 1 = one route at a time.
        label: the name in the results (default ``method``).
        routes: only these route indices (each in ``[0, num_routes)``) of every town, e.g. one
            task's share of a distributed evaluation; None: all ``num_routes``.

    Returns the results in (town, seed, route) order, whatever order they finished in.
    """
    _row(method)  # a clear error for an unknown method, before any env is built
    label = label or method
    env_options = dict(env_options or {})
    if "max_steps" in env_options:
        raise ValueError("pass max_steps as an argument, not in env_options")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an int >= 1, got {batch!r}")
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be an int >= 1, got {num_workers!r}")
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
    if routes is not None:
        routes = sorted({int(i) for i in routes})
        bad = [i for i in routes if not 0 <= i < num_routes]
        if bad:
            raise ValueError(f"routes {bad} outside [0, num_routes={num_routes})")
    path = Path(jsonl_path) if jsonl_path is not None else None
    done: dict[tuple, RouteResult] = {}
    if path is not None and path.exists():
        if repair_jsonl(path):
            warnings.warn(f"{path}: dropping a truncated last line", stacklevel=2)
        done = {r.key: r for r in load_results(path) if not (retry_failed and r.failed)}

    order: list[tuple] = []  # the (town, route, seed, label) keys in the returned order
    shards: list[RouteShard] = []
    for town in towns:
        cap = max_steps if max_steps is not None else get_town(town).max_steps
        route_seeds = list(enumerate(eval_route_seeds(town, num_routes)))
        if routes is not None:
            route_seeds = [route_seeds[i] for i in routes]
        for seed, pol in by_seed.items():
            k_ns = _resolve_n_s(pol, method, n_s) if _is_sequence(method) else DEFAULT_N_S
            order += [(town, i, seed, label) for i, _ in route_seeds]
            todo = tuple((i, rs) for i, rs in route_seeds if (town, i, seed, label) not in done)
            if todo:
                shards.append(RouteShard(town, seed, todo, cap, k_ns))

    new: dict[tuple, RouteResult] = {}

    def finish(r: RouteResult) -> None:
        if path is not None:
            append_route_result(path, r)
        new[r.key] = r

    kw = dict(method=method, label=label, vqvae=vqvae, env_options=env_options, batch=batch)
    if parallel and num_workers > 1 and shards:
        payload = {"policies": by_seed, **kw}

        def lost(shard: RouteShard, reason: str) -> None:
            warnings.warn(f"evaluation of {label} in {shard.town} (seed {shard.seed}, routes "
                          f"{[i for i, _ in shard.routes]}): {reason}; retrying", stacklevel=2)

        gone = run_shards(_worker_shard, split_shards(shards, num_workers), payload=payload,
                          num_workers=num_workers, on_lost=lost,
                          on_done=lambda shard, rs: [finish(r) for r in rs])
        for shard in gone:  # died twice: recorded as failures, the evaluation goes on
            for i, _ in shard.routes:
                finish(RouteResult.failure(town=shard.town, route=i, seed=shard.seed, method=label,
                                           reason="worker process died twice on this shard",
                                           frames=0))
    else:
        for shard in shards:
            _run_shard(shard, by_seed[shard.seed], on_result=finish, **kw)
    return [new[k] if k in new else done[k] for k in order]
