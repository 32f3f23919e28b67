"""Which policy of a DAgger run is evaluated: each candidate drives the same validation routes.

Why (docs/DESIGN.md, "Which policy is evaluated"): the last DAgger round is not always the best driver. Two
fresh-clone main jobs on one dataset went BC 29.3 → 51.5 → 66.8 and 38.5 → 41.2 → **22.1** in
``central``: a round can make the policy timid (its labels near crashes mostly say brake), and
the held-out loss, measured on expert episodes, cannot tell a crawler from a driver. So with
``dagger.select=drive`` every candidate (the BC policy and each round's) and the expert drive
the same ``select_routes`` *validation routes*: routes of the training town(s) from collection
seed ``dagger.select_seed`` (``episode_seed(select_seed, i)``; never an evaluation route, never
a round's own episodes), run exactly as the evaluation runs its routes (``evaluate_policy
(route_seeds=...)``: same rollouts, cap, metrics). The evaluated policy is the candidate with
the highest mean driving score there (route completion against the expert's distance on the same
route × the Leaderboard's infraction factors, ``evaluation/driving_score.py``); ties go to the
later round. The routes stream to ``<out_dir>/select/routes.jsonl`` (a re-run resumes).

A first version scored 2500 frames of collection episodes by distance × 0.6 per crash, without
the expert's distance or the min-speed rule; on the second of those runs it preferred the safe crawler
(round 2: 151 against round 1's 144, `central` 22.1 against 41.2), so it was replaced by this one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from semi_torchrl.data.collection import episode_seed
from semi_torchrl.distributed.backend import evaluate_rows
from semi_torchrl.evaluation.rollout import DEFAULT_BATCH, DEFAULT_BATCH_INVARIANT
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.pipeline.summary import summarize

__all__ = ["SELECT_MODES", "selects", "validation_route_seeds", "select_by_driving"]

SELECT_MODES = ("last", "drive")  # the last round's policy | the best driver on validation routes


def selects(mode: str, *, rounds: int, round_seed: int, select_seed: int, collect_seed: int) -> bool:
    """Whether ``dagger.select=mode`` adds a selection (``drive`` with ≥ 1 round); a bad mode, or
    a selection seed some round or the collection already drives, is a ``ValueError``."""
    if mode not in SELECT_MODES:
        raise ValueError(f"dagger.select must be one of {', '.join(SELECT_MODES)}, got {mode!r}")
    if mode != "drive" or not rounds:
        return False
    taken = {round_seed + r: f"dagger round {r}" for r in range(1, rounds + 1)}
    taken.setdefault(collect_seed, "collect.seed")
    if select_seed in taken:
        raise ValueError(f"dagger.select_seed={select_seed} is the collection seed of {taken[select_seed]}; "
                         "choose a seed that no round and no collection drives")
    return True


def validation_route_seeds(seed: int, num_routes: int) -> list[int]:
    """The route seeds of the validation routes: collection episodes ``0..num_routes-1`` of ``seed``."""
    return [episode_seed(int(seed), i) for i in range(num_routes)]


def select_by_driving(
    candidates: Mapping[str, tuple[Any, VQVAE | None]],
    jsonl_path: str | Path,
    *,
    towns: Sequence[str],
    method: str,
    n_s: int,
    num_routes: int,
    seed: int,
    max_steps: int | None,
    env_options: Mapping[str, Any],
    parallel: bool = True,
    num_workers: int = 2,
    batch: int = DEFAULT_BATCH,
    batch_invariant: bool = DEFAULT_BATCH_INVARIANT,
    device: str = "cpu",
    backend: str = "local",
    ray: Any = None,
) -> dict[str, Any]:
    """The expert and each candidate ``name -> (policy, vqvae)`` drive the same ``num_routes``
    validation routes of each town (locally one worker pool for all rows, or on Ray: ``backend``,
    ``ray``); returns ``{"chosen": name,
    "candidates": {name: summary}, "expert": summary, ...}`` (``pipeline.summary.summarize``)."""
    if not candidates:
        raise ValueError("select_by_driving needs at least one candidate policy")
    if isinstance(num_routes, bool) or not isinstance(num_routes, int) or num_routes < 1:
        raise ValueError(f"dagger.select_routes must be a positive int, got {num_routes!r}")
    if "expert" in candidates:
        raise ValueError("'expert' is the reference row's name; name the candidates otherwise")
    common = dict(towns=list(towns), num_routes=num_routes, max_steps=max_steps,
                  route_seeds=validation_route_seeds(seed, num_routes), env_options=dict(env_options),
                  parallel=parallel, num_workers=num_workers, batch=batch, batch_invariant=batch_invariant,
                  device=device)
    rows = [dict(policy=None, method="expert", **common)]
    rows += [dict(policy=p, method=method, label=name, vqvae=vq, n_s=n_s, **common)
             for name, (p, vq) in candidates.items()]
    summary = summarize(evaluate_rows(rows, backend=backend, ray=ray, jsonl_path=jsonl_path))
    names = list(candidates)
    score = {n: summary[n]["driving_score"] if summary[n]["driving_score"] is not None else -1.0 for n in names}
    chosen = max(names, key=lambda n: (score[n], names.index(n)))  # ties: the later round
    return {"chosen": chosen, "candidates": {n: summary[n] for n in names}, "expert": summary["expert"],
            "routes": num_routes, "seed": int(seed), "towns": list(towns), "jsonl": str(jsonl_path)}
