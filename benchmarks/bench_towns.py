"""The protocol's own check: the expert and the floors on every town's 10 evaluation routes.

The town protocol's acceptance figures, measured on the fixed evaluation routes with the paper's
2500-frame cap, in one run:

* **expert**, per town: collision frames (% of frames), routes that survive the whole cap,
  average speed on free road as a share of the speed limit (free road: nothing within 40 m
  ahead in the expert's path, no yield, on a road between junctions at least 30 m from its end,
  the route straight enough that the limit is the target), distance driven;
* **floors**: the ``stop`` (full brake) and ``zero`` (no input) rows' driving score against
  the expert's, per town (the score's denominator is the expert's distance on the same route);
* **speed coverage**: the share of the expert's evaluation frames whose speed lies in the
  training town's [1st, 99th] percentile of *collected* frames (the main job's recipe: DART
  noise 0.1 on the actions, collection seeds, ``episode_len`` frames per episode).

Every row is scored by the project's own metrics (``evaluation/metrics.py`` +
``evaluation/driving_score.py``, as in every report). Routes run in ``workers`` processes;
the env is the gymnasium ``DrivingEnv`` (the TorchRL wrapper adds nothing to what is measured
here; its equivalence is tested in ``tests/test_evaluation.py``).

    python benchmarks/bench_towns.py                          # writes benchmarks/results/bench_towns.*
    python benchmarks/bench_towns.py num_routes=2 max_steps=300 towns=[village] out=runs/bench
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from semi_torchrl.envs.driving_env import DrivingEnv  # noqa: E402
from semi_torchrl.envs.towns import eval_route_seeds, eval_towns, train_towns  # noqa: E402
from semi_torchrl.evaluation.metrics import aggregate_all, route_metrics  # noqa: E402
from semi_torchrl.utils.config import compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import machine  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"
KEYS = ("collision", "speed", "route_heading_error", "route_lateral_offset", "route_distance",
        "crashed", "offroad", "blocked", "traffic_speed")
ROWS = {"expert": None, "zero": np.zeros(3, np.float32), "stop": np.array([0.0, 1.0, 0.0], np.float32)}


@dataclass
class BenchTownsConfig:
    towns: list[str] = field(default_factory=eval_towns)  # evaluation towns
    num_routes: int = 10  # evaluation routes per town (the paper's 10)
    max_steps: int = 2500  # frame cap per route (the paper's 2500)
    workers: int = 2  # processes (one route each at a time)
    coverage_episodes: int = 10  # training-town collection episodes for the speed percentiles
    coverage_noise: float = 0.1  # DART noise of those episodes (the main job's)
    episode_len: int = 500  # frames per collection episode (the main job's)
    out: str | None = None  # results folder (null: benchmarks/results)


def _drive(job: tuple) -> dict:
    """One route: the rows' arrays + the expert's free-road flags. Runs in a worker."""
    row, town, route, seed, max_steps, noise = job
    env = DrivingEnv(town, expert=True, max_steps=max_steps, bev_size=32)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rec: dict[str, list] = {k: [] for k in (*KEYS, "done", "limit", "free")}
    t0, steps, info = time.perf_counter(), 0, {}
    while True:
        ex = env.expert
        free = False
        if row == "expert":
            lane = env.route_lanes[env.route_k]
            s = lane.local_coordinates(env.ego.position)[0]
            path = ex._path()
            others = [v for v in env.sim.road.vehicles if v is not env.ego]
            gap, _ = ex._leader_in_path(path, others)
            free = (">" in env.route[env.route_k][0] and lane.length - s > 30.0 and (gap is None or gap > 40.0)
                    and ex._yield_gap(path, others) is None and ex._curve_speed(path) >= ex.cruise - 1e-6)
        action = obs["expert_action"] if row in ("expert", "collect") else ROWS[row]
        if row == "collect":
            action = np.clip(action + rng.normal(0.0, noise, 3), [0, 0, -1], [1, 1, 1]).astype(np.float32)
        obs, _, term, trunc, info = env.step(action)
        steps += 1
        for k in KEYS:
            rec[k].append(float(obs[k][0]))
        rec["done"].append(bool(term or trunc))
        rec["limit"].append(float(obs["speed_limit"][0]))
        rec["free"].append(free)
        if term or trunc:
            break
    return {"row": row, "town": town, "route": route, "seed": seed, "max_steps": max_steps,
            "arrays": {k: np.asarray(v) for k, v in rec.items()}, "steps_s": steps / (time.perf_counter() - t0),
            "traffic_crashes": info.get("traffic_crashes", 0), "traffic_stuck": info.get("traffic_stuck", 0)}


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "bench_towns", argv, schema=BenchTownsConfig)
    a: BenchTownsConfig = OmegaConf.to_object(cfg)
    out = Path(a.out) if a.out else RESULTS
    jobs = [(row, t, i, s, a.max_steps, 0.0) for t in a.towns
            for i, s in enumerate(eval_route_seeds(t, a.num_routes)) for row in ROWS]
    train = train_towns()[0]
    jobs += [("collect", train, i, 1000 + i, a.episode_len, a.coverage_noise) for i in range(a.coverage_episodes)]
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(a.workers) as pool:
        done = list(pool.imap_unordered(_drive, sorted(jobs, key=lambda j: j[0] != "expert"), chunksize=1))
    wall = time.perf_counter() - t0
    results = [route_metrics(d["arrays"], town=d["town"], route=d["route"], method=d["row"],
                             route_seed=d["seed"], max_steps=d["max_steps"]) for d in done if d["row"] in ROWS]
    agg = aggregate_all(results, reference=[r for r in results if r.method == "expert"])
    collected = np.concatenate([d["arrays"]["speed"] for d in done if d["row"] == "collect"])
    lo, hi = np.percentile(collected, [1, 99])
    rows = []
    for t in a.towns:
        ex = [d for d in done if d["row"] == "expert" and d["town"] == t]
        sp = np.concatenate([d["arrays"]["speed"] for d in ex])
        free = np.concatenate([d["arrays"]["free"] for d in ex])
        lim = np.concatenate([d["arrays"]["limit"] for d in ex])
        frames = sum(len(d["arrays"]["speed"]) for d in ex)
        crash_frames = sum(int(d["arrays"]["collision"].sum()) for d in ex)
        e_ds = agg["expert"][t].to_dict()["driving_score"]
        rows.append({
            "town": t, "expert_frames": frames, "expert_collision_pct": 100.0 * crash_frames / frames,
            "expert_survived": sum(len(d["arrays"]["speed"]) == a.max_steps and not d["arrays"]["collision"].any()
                                   for d in ex), "routes": len(ex),
            "expert_free_speed_vs_limit": float((sp[free] / lim[free]).mean()) if free.any() else None,
            "expert_free_frames_pct": 100.0 * float(free.mean()),
            "expert_mean_kmh": float(sp.mean() * 3.6),
            "expert_distance_m": float(np.mean([d["arrays"]["route_distance"][-1] for d in ex])),
            "speed_coverage_pct": 100.0 * float(((sp >= lo) & (sp <= hi)).mean()),
            "expert_driving_score": e_ds,
            "stop_driving_score": agg["stop"][t].to_dict()["driving_score"],
            "zero_driving_score": agg["zero"][t].to_dict()["driving_score"],
            "traffic_crashes_per_1000_frames": 1000.0 * sum(d["traffic_crashes"] for d in ex) / frames,
            "expert_steps_s": float(np.mean([d["steps_s"] for d in ex])),
        })
    meta = {"command": "python benchmarks/bench_towns.py " + " ".join(sys.argv[1:]),
            "machine": machine(), "wall_s": wall,
            "train_speed_p1_p99_ms": [float(lo), float(hi)], "config": OmegaConf.to_container(cfg),
            "targets": {"expert_collision_pct": "<= 0.05", "expert_survived": ">= 9 of 10",
                        "expert_free_speed_vs_limit": ">= 0.70", "floors": "stop, zero driving score <= 20 % of expert",
                        "speed_coverage_pct": ">= 95"}}
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_towns.json").write_text(json.dumps({"meta": meta, "rows": rows,
                                                      "aggregates": {m: {t: x.to_dict() for t, x in v.items()}
                                                                     for m, v in agg.items()}}, indent=2, default=str))
    def f(x, fmt=".1f"):
        return "–" if x is None else format(x, fmt)
    lines = ["# bench_towns", "", f"Command: `{meta['command'].strip()}`  ", f"Machine: {meta['machine']}; wall "
             f"{wall / 60:.1f} min", "", f"{a.num_routes} evaluation routes per town, cap {a.max_steps} frames. Training-town "
             f"collected speeds (DART noise {a.coverage_noise}, {a.coverage_episodes} episodes): 1st–99th percentile "
             f"{lo:.1f}–{hi:.1f} m/s.", "",
             "| town | expert collision % frames | survive the cap | free-road speed / limit (free frames %) | "
             "expert km/h | expert m/route | speed coverage % | driving score expert / zero / stop | "
             "traffic crashes /1000 fr | steps/s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['town']} | {r['expert_collision_pct']:.3f} | {r['expert_survived']}/{r['routes']} | "
                     f"{f(r['expert_free_speed_vs_limit'], '.2f')} ({r['expert_free_frames_pct']:.0f} %) | "
                     f"{r['expert_mean_kmh']:.1f} | {r['expert_distance_m']:.0f} | {r['speed_coverage_pct']:.1f} | "
                     f"{f(r['expert_driving_score'])} / {f(r['zero_driving_score'])} / {f(r['stop_driving_score'])} | "
                     f"{r['traffic_crashes_per_1000_frames']:.1f} | {r['expert_steps_s']:.0f} |")
    lines += ["", "Targets (the town protocol's): expert ≤ 0.05 % collision frames and ≥ 9/10 routes surviving the cap per town; "
              "free-road speed ≥ 0.70 of the limit; zero/stop driving score ≤ 20 % of the expert's; speed coverage "
              "≥ 95 %. Traffic crashes are traffic-only (cleared at once, never counted against the ego)."]
    (out / "bench_towns.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    run_recipe(main)
