"""Environment throughput, side by side in one run, per town.

Measures, for every town:

* ``raw``: the highway-env scenario alone (highway-env's own ``step`` with ``ContinuousAction``
  and its default kinematics observation; only the discrete-action reward code is neutralised
  so it can run at all), at the same simulation/policy frequencies;
* ``gym``: our :class:`DrivingEnv` (same traffic, plus the semantic BEV, the route signals and
  our stepping loop);
* ``torchrl``: ``make_env`` (GymWrapper + StepCounter) driven by ``env.rollout``;
* ``bev_ms``: the BEV rasteriser alone, per frame, on the states the env visited;
* ``parallel``: ``ParallelEnv(2)`` vs one env, default and with ``use_buffers=False``.

Every variant drives the same open-loop action sequence (gentle throttle, small random steer)
and restarts episodes every ``episode`` steps, so all of them step comparable states.

    python benchmarks/bench_env.py            # all towns, writes benchmarks/results/bench_env.*
    python benchmarks/bench_env.py steps=200 towns=[roundabout,highway] parallel_towns=[roundabout]
    python benchmarks/bench_env.py --help     # every key, its default and meaning

Keys and defaults: ``BenchEnvConfig`` below; presets ``benchmarks/configs/bench_env/``.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torchrl  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs import ParallelEnv  # noqa: E402

from semi_torchrl import TOWNS, make_env  # noqa: E402
from semi_torchrl._utils.config import compose_config, run_recipe  # noqa: E402
from semi_torchrl.envs.action import STEER_MAX, action_to_controls  # noqa: E402
from semi_torchrl.envs.driving_env import DrivingEnv, _scenario_class  # noqa: E402

RESULTS = Path(__file__).parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"


@dataclass
class BenchEnvConfig:
    towns: list[str] = field(default_factory=lambda: sorted(TOWNS))  # towns to measure
    steps: int = 300  # steps per measurement (highway, intersection: a third, at least 60)
    episode: int = 50  # steps per episode before a reset
    parallel_towns: list[str] = field(default_factory=lambda: ["roundabout", "highway"])  # + ParallelEnv


def actions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.zeros((n, 3), np.float32)
    a[:, 0] = 0.3
    a[:, 2] = rng.uniform(-0.05, 0.05, n)
    return a


def bench_raw(town: str, n: int, episode: int) -> float:
    t = TOWNS[town]
    cfg = {"action": {"type": "ContinuousAction"}, "simulation_frequency": 15, "policy_frequency": 5,
           "duration": 1e9, **dict(t.config)}
    if t.env_id == "two-way-v0":
        cfg["observation"] = {"type": "Kinematics"}  # its default TTC observation needs discrete actions
    sim = _scenario_class(t.env_id)(config=cfg)
    acts = actions(n)
    sim.reset(seed=0)
    start = time.perf_counter()
    for i in range(n):
        if i and i % episode == 0:
            sim.reset(seed=i)
        acc, steer = action_to_controls(acts[i])
        # highway-env's ContinuousAction maps [-1, 1] to ±5 m/s² and ±π/4 rad.
        sim.step(np.array([acc / 5.0, steer / STEER_MAX], np.float32))
    return n / (time.perf_counter() - start)


def bench_gym(town: str, n: int, episode: int) -> tuple[float, float]:
    env = DrivingEnv(town, offroad_is_collision=False)
    acts = actions(n)
    env.reset(seed=0)
    poses = []
    start = time.perf_counter()
    for i in range(n):
        if i and i % episode == 0:
            env.reset(seed=i)
        env.step(acts[i])
        if i % 10 == 0:
            poses.append(env.vehicle_boxes())
    rate = n / (time.perf_counter() - start)
    start = time.perf_counter()
    reps = 0
    for ego, others in poses * 5:
        env.bev.render(ego, others)
        reps += 1
    bev_ms = 1000 * (time.perf_counter() - start) / reps
    return rate, bev_ms


def _policy(td: TensorDict) -> TensorDict:
    shape = td.batch_size
    return td.set("action", torch.tensor([0.3, 0.0, 0.0]).expand(*shape, 3).clone())


def bench_torchrl(town: str, n: int, episode: int) -> float:
    env = make_env(town, seed=0, max_steps=episode, offroad_is_collision=False)
    env.rollout(5, _policy, break_when_any_done=False)
    start = time.perf_counter()
    env.rollout(n, _policy, break_when_any_done=False)
    return n / (time.perf_counter() - start)


def bench_parallel(town: str, n: int, episode: int, workers: int, use_buffers: bool) -> float:
    fns = [partial(make_env, town, seed=s, max_steps=episode, offroad_is_collision=False) for s in range(workers)]
    penv = ParallelEnv(workers, fns, use_buffers=use_buffers)
    try:
        penv.rollout(3, _policy, break_when_any_done=False)
        steps = n // workers
        start = time.perf_counter()
        penv.rollout(steps, _policy, break_when_any_done=False)
        return steps * workers / (time.perf_counter() - start)
    finally:
        penv.close()


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "bench_env", argv, schema=BenchEnvConfig)
    args: BenchEnvConfig = OmegaConf.to_object(cfg)
    torch.set_num_threads(1)
    rows = []
    for town in args.towns:
        n = args.steps if town not in ("highway", "intersection") else max(args.steps // 3, 60)
        raw = bench_raw(town, n, args.episode)
        gym_rate, bev_ms = bench_gym(town, n, args.episode)
        trl = bench_torchrl(town, n, args.episode)
        row = {
            "town": town, "steps": n, "raw_steps_s": raw, "gym_steps_s": gym_rate, "torchrl_steps_s": trl,
            "bev_ms": bev_ms, "step_ms": 1000 / gym_rate, "bev_share": bev_ms / (1000 / gym_rate),
            "torchrl_vs_raw": trl / raw, "gym_vs_raw": gym_rate / raw,
        }
        if town in args.parallel_towns:
            one = bench_parallel(town, n, args.episode, 1, True)
            row["parallel1_steps_s"] = one
            row["parallel2_steps_s"] = bench_parallel(town, n, args.episode, 2, True)
            row["parallel2_nobuf_steps_s"] = bench_parallel(town, n, args.episode, 2, False)
            row["parallel2_vs_1"] = row["parallel2_steps_s"] / one
            row["parallel2_nobuf_vs_1"] = row["parallel2_nobuf_steps_s"] / one
        rows.append(row)
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    meta = {
        "command": "python " + " ".join(sys.argv),
        "machine": f"{platform.platform()} | {platform.processor() or platform.machine()} | {os.cpu_count()} CPUs",
        "torch": torch.__version__, "torchrl": torchrl.__version__, "python": platform.python_version(),
        "targets": {"bev_share": "<= 0.10", "torchrl_vs_raw": ">= 0.85", "parallel2_vs_1": ">= 1.8"},
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "bench_env.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# bench_env", "", f"Command: `{meta['command']}`  ", f"Machine: {meta['machine']}, torch {meta['torch']}, "
        f"torchrl {meta['torchrl']}", "",
        "| town | raw steps/s | DrivingEnv steps/s | TorchRL env steps/s | TorchRL/raw | BEV ms | BEV share of step | ParallelEnv(2)/1 | (use_buffers=False) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        par = f"{r['parallel2_vs_1']:.2f}×" if "parallel2_vs_1" in r else "–"
        parnb = f"{r['parallel2_nobuf_vs_1']:.2f}×" if "parallel2_nobuf_vs_1" in r else "–"
        lines.append(
            f"| {r['town']} | {r['raw_steps_s']:.0f} | {r['gym_steps_s']:.0f} | {r['torchrl_steps_s']:.0f} | "
            f"{r['torchrl_vs_raw']:.2f}× | {r['bev_ms']:.2f} | {100 * r['bev_share']:.1f} % | {par} | {parnb} |"
        )
    lines += ["", "Targets: BEV ≤ 10 % of a step; TorchRL env ≥ 0.85× raw; 2 workers ≥ 1.8× one."]
    (RESULTS / "bench_env.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    run_recipe(main)
