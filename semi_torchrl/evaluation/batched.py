"""Batched closed-loop evaluation: ``batch`` routes of one town step together in a ``SerialEnv``.

Why this shape (evaluation's speed, measured by ``benchmarks/bench_eval.py``:
benchmarks/results/bench_eval.md):

* **One policy call per step for all routes.** The env transforms (``VQEncode``, the
  ``CatFrames`` of the sequence methods) sit on top of a ``SerialEnv`` of ``batch`` route
  envs, so each step makes one batched encoder call and one batched policy call, whose fixed
  costs (TorchRL dispatch, tensordict bookkeeping, a small conv/MLP) are shared by the batch.
  The simulation itself (highway-env, the BEV) is serial inside the process: on this machine
  per-step IPC with ``ParallelEnv`` workers cost more than it saved (DESIGN.md), so the cores
  are used by *sharding routes over processes* (:mod:`semi_torchrl.evaluation.workers`), each
  running its own batch with no per-step communication.
* **A route that ends is replaced by the next pending one.** A slot whose route ended is
  reset onto the next route seed by a partial reset through TorchRL's ``"_reset"`` mask, which
  also restarts that slot's ``CatFrames`` history, with the seed passed to that sub-env's
  reset through ``SerialEnv``'s documented per-worker ``list_of_kwargs`` (``DictObsEnv``
  hands it to ``DrivingEnv.reset(seed=...)``, the same episode ``set_seed`` and a plain reset
  gave, with one reset less), so the batch stays full; when no route is pending, the slot is
  masked out of the step with TorchRL's ``"_step"`` mask and simulates nothing.
* **Equal to one-at-a-time evaluation.** A route seed fixes the town's traffic and route
  (``DrivingEnv.reset(seed)``); a slot re-seeded with route ``s`` replays exactly what a fresh
  env seeded with ``s`` drives, and the first frames are padded the same way, so a
  deterministic policy gives the same per-route results (tested in
  ``tests/test_batched_eval.py``) as long as its floats do not depend on the batch. At full
  model size they do (the CPU kernels change with the row count), so there ``batch_invariant``
  (``evaluation.invariant``) computes each row alone to keep this equality.
* **A failing batch loses nothing.** When the batch raises (a policy or env bug), the caller
  re-runs its unfinished routes one at a time so each failure is recorded against its own
  route (``evaluate._run_route``); finished routes are kept.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import torch
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.transforms import Compose
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from semi_torchrl.envs import make_env
from semi_torchrl.evaluation.metrics import DRIVING_KEYS, RouteResult, route_metrics

__all__ = ["RECORDED_KEYS", "RouteShard", "run_routes_batched", "split_shards"]

# What route_metrics reads from "next", per frame (scalars: cheap to keep for long routes)
RECORDED_KEYS = ("collision", "speed", "route_heading_error", "route_lateral_offset", "done",
                 *DRIVING_KEYS)


@dataclass(frozen=True)
class RouteShard:
    """Routes of one (town, training seed) that still have to run, in route order."""

    town: str
    seed: int
    routes: tuple[tuple[int, int], ...]  # (route index, route seed)
    max_steps: int
    n_s: int
    split: str = "eval"  # "collect": validation routes (collection seeds), make_env's check


def split_shards(shards: list[RouteShard], parts: int) -> list[RouteShard]:
    """Stripe each shard's routes over ``parts`` sub-shards (balanced across workers)."""
    out = []
    for s in shards:
        for j in range(min(parts, len(s.routes))):
            out.append(RouteShard(s.town, s.seed, s.routes[j::parts], s.max_steps, s.n_s, s.split))
    return out


class _Route:
    """The frames one slot has recorded for its current route."""

    def __init__(self, index: int, route_seed: int) -> None:
        self.index, self.route_seed = index, route_seed
        self.frames: dict[str, list[np.ndarray]] = {}

    def append(self, row: dict[str, np.ndarray]) -> None:
        for k, v in row.items():
            self.frames.setdefault(k, []).append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.stack(v) for k, v in self.frames.items()}


def run_routes_batched(
    policy: Any,
    *,
    prepare: Callable[[Any, TransformedEnv], Any],
    make_transforms: Callable[[], list],
    town: str,
    routes: Sequence[tuple[int, int]],
    method: str,
    label: str,
    seed: int,
    max_steps: int,
    env_options: dict,
    batch: int,
    on_result: Callable[[RouteResult], None] | None = None,
    split: str = "eval",
) -> list[RouteResult]:
    """Drive ``routes`` (``(route index, route seed)`` pairs of ``town``) ``batch`` at a time.

    ``prepare(policy, env)`` returns the module to run on the batched env (baselines are built
    from it; latent policies are switched to ``latent``); ``make_transforms()`` builds the
    observation transforms of the method (``rollout.eval_transforms``). Results come in the order routes
    finish; ``on_result`` is called for each one at once (the caller streams it to its JSONL).
    Any exception propagates: finished results were already passed to ``on_result``.
    """
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an int >= 1, got {batch!r}")
    routes = list(routes)
    if not routes:
        return []
    width = min(batch, len(routes))
    pending = routes[width:][::-1]  # pop() from the end = next route in order
    fns = [partial(make_env, town, seed=rs, split=split, max_steps=max_steps, **env_options)
           for _, rs in routes[:width]]
    env = TransformedEnv(SerialEnv(width, fns), Compose(*make_transforms()))
    results: list[RouteResult] = []
    try:
        actor = prepare(policy, env)
        slots: list[_Route | None] = [_Route(i, rs) for i, rs in routes[:width]]
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.reset()
            while any(s is not None for s in slots):
                active = torch.tensor([s is not None for s in slots])
                if not active.all():  # set before the actor: a row-wise one skips masked rows
                    td.set("_step", active.reshape(width, 1))
                td = actor(td)
                td = env.step(td)
                td.pop("_step", None)
                nxt = td.get("next")
                rows = {k: nxt.get(k).reshape(width, -1)[:, 0].numpy()
                        for k in RECORDED_KEYS if k in nxt.keys()}
                done = rows["done"].astype(bool)
                reset = torch.zeros(width, 1, dtype=torch.bool)
                reset_kwargs: list[dict[str, int]] = [{} for _ in range(width)]
                for k, slot in enumerate(slots):
                    if slot is None:
                        continue
                    slot.append({key: v[k] for key, v in rows.items()})
                    if not done[k]:
                        continue
                    r = route_metrics(slot.arrays(), town=town, route=slot.index, method=label,
                                      seed=seed, route_seed=slot.route_seed, max_steps=max_steps)
                    results.append(r)
                    if on_result is not None:
                        on_result(r)
                    if pending:
                        i, rs = pending.pop()
                        reset_kwargs[k] = {"seed": rs}  # this slot's reset starts route rs
                        slots[k] = _Route(i, rs)
                        reset[k] = True
                    else:
                        slots[k] = None
                td = step_mdp(td)
                if reset.any():
                    td.set("_reset", reset)
                    td = env.reset(td, list_of_kwargs=reset_kwargs)
                    td.pop("_reset", None)
    finally:
        env.close(raise_if_closed=False)
    return results
