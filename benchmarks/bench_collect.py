"""Demonstration collection throughput in the training town, side by side in one run.

Variants (each drives ``frames`` policy steps, 5 Hz policy / 15 Hz sim):

* ``raw``: the reference of bench_env (one definition, :func:`bench_env.bench_raw`):
  highway-env's own ``roundabout-v0`` scenario stepped with its own ``step`` and
  ``ContinuousAction`` + its default Kinematics observation (only the discrete-action
  reward/info code is replaced by constants, so it can run at all); an open-loop action
  (gentle throttle, small random steer), a seeded reset every ``episode`` steps. No BEV, no
  expert, no TorchRL, nothing stored.
* ``gym+expert``: our ``DrivingEnv(expert=True)`` of the training town in a plain Python loop
  executing the expert's action, a seeded reset per episode (at ``episode_len`` frames or a
  termination, as in collection): the simulator + BEV + expert, no TorchRL, nothing stored.
* ``collect xN``: ``semi_torchrl.data.collect`` with N worker processes (TorchRL collector,
  memmap storage, fsync + atomic metadata per episode). ``steady`` is the committed frames/s
  from the end of the first round (the commit of the N-th episode) to the last commit; ``wall`` includes process start-up and
  the frames collected but not committed (the episodes in flight at the end).

The raw and expert variants visit different maps and states (highway-env's roundabout
open-loop vs our town closed-loop), so ``collect/raw`` compares the cost of a recorded expert
step with a bare highway-env step.

    python benchmarks/bench_collect.py            # writes benchmarks/results/bench_collect.*
    python benchmarks/bench_collect.py frames=2500 reps=2 out=runs/bench
    python benchmarks/bench_collect.py frames=50 episode_len=20 reps=1 out=runs/bench   # a check
    python benchmarks/bench_collect.py --help     # every key, its default and meaning

Keys and defaults: ``BenchCollectConfig`` below; presets ``benchmarks/configs/bench_collect/``.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
import torchrl  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_env  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from semi_torchrl import data as ds  # noqa: E402
from semi_torchrl.envs.driving_env import DrivingEnv  # noqa: E402
from semi_torchrl.envs.towns import train_towns  # noqa: E402
from semi_torchrl.utils.config import compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import machine as results_machine  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"
TOWN = train_towns()[0]


@dataclass
class BenchCollectConfig:
    frames: int = 3000  # policy steps per variant
    episode: int = 150  # raw: steps between resets
    episode_len: int = ds.EPISODE_LEN  # collection episodes (gym+expert and collect), as collect()
    reps: int = 2  # repetitions (interleaved); medians reported
    bev_size: int = 64
    out: str | None = None  # results folder (null: benchmarks/results)


def bench_raw(n: int, episode: int) -> float:
    """The same "raw" as bench_env (one definition): highway-env's own step, open-loop actions."""
    return bench_env.bench_raw(n, episode)


def bench_gym_expert(n: int, bev_size: int, episode_len: int) -> float:
    env = DrivingEnv(TOWN, expert=True, bev_size=bev_size, max_steps=episode_len)
    g = 0
    obs, _ = env.reset(seed=ds.episode_seed(0, g))
    start = time.perf_counter()
    for _ in range(n):
        obs, _, term, trunc, _ = env.step(obs["expert_action"])
        if term or trunc:
            g += 1
            obs, _ = env.reset(seed=ds.episode_seed(0, g))
    return n / (time.perf_counter() - start)


def bench_collect(n: int, workers: int, bev_size: int, episode_len: int) -> dict:
    stamps: list[tuple[float, int]] = []
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        info = ds.collect(Path(tmp) / "d", frames=n, seed=0, num_workers=workers, progress=False,
                          episode_len=episode_len, env_options={"bev_size": bev_size},
                          on_episode=lambda i: stamps.append((time.perf_counter(), i.frames)))  # fmt: skip
        wall = time.perf_counter() - start
        s = ds.summarize(Path(tmp) / "d")
    # Steady: from the commit that ends the first round (every worker's first episode: the
    # start-up is behind, and no episode counted was driven before the window opened) to the
    # last commit. Starting at the very first commit would count episodes the other workers
    # drove during start-up (it read 2.5x on 2 cores).
    (t0, f0), (t1, f1) = stamps[min(workers, len(stamps)) - 1], stamps[-1]
    return {"wall": info.frames / wall, "steady": (f1 - f0) / (t1 - t0) if t1 > t0 else float("nan"),
            "frames": info.frames, "episodes": info.episodes, "collision_episodes": s["collision_episodes"]}  # fmt: skip


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "bench_collect", argv, schema=BenchCollectConfig)
    args: BenchCollectConfig = OmegaConf.to_object(cfg)
    out = Path(args.out) if args.out else RESULTS
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    runs: dict[str, list] = {"raw": [], "gym+expert": [], "collect x1": [], "collect x2": []}
    for _ in range(args.reps):
        runs["raw"].append(bench_raw(args.frames, args.episode))
        runs["gym+expert"].append(bench_gym_expert(args.frames, args.bev_size, args.episode_len))
        runs["collect x1"].append(bench_collect(args.frames, 1, args.bev_size, args.episode_len))
        runs["collect x2"].append(bench_collect(args.frames, 2, args.bev_size, args.episode_len))
        print({k: v[-1] for k, v in runs.items()}, flush=True)
    load1 = os.getloadavg()
    med = {k: statistics.median(v) for k, v in runs.items() if k in ("raw", "gym+expert")}
    for k in ("collect x1", "collect x2"):
        med[k] = statistics.median(r["steady"] for r in runs[k])
        med[k + " wall"] = statistics.median(r["wall"] for r in runs[k])
    # Every collect run records the same episodes (seed 0; the data do not depend on workers).
    eps, coll = runs["collect x1"][0]["episodes"], runs["collect x1"][0]["collision_episodes"]
    ratios = {
        "collect x1 / raw": med["collect x1"] / med["raw"],
        "collect x1 / gym+expert": med["collect x1"] / med["gym+expert"],
        "collect x2 / collect x1": med["collect x2"] / med["collect x1"],
        "collect x2 / collect x1 (wall)": med["collect x2 wall"] / med["collect x1 wall"],
    }
    cmd = "python benchmarks/bench_collect.py " + " ".join(sys.argv[1:])
    machine = (f"{results_machine()}, torch {torch.__version__}, "
               f"torchrl {torchrl.__version__}, load avg before/after {load0[0]:.2f}/{load1[0]:.2f}")  # fmt: skip
    result = {"command": cmd.strip(), "machine": machine, "town": TOWN, "raw": bench_env.RAW_ID,
              "frames": args.frames, "reps": args.reps, "episode_len": args.episode_len,
              "bev_size": args.bev_size, "runs": runs, "median_frames_per_s": med, "ratios": ratios,
              "expert_collision_episodes": [coll, eps]}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_collect.json").write_text(json.dumps(result, indent=1))
    rows = [
        (f"raw highway-env {bench_env.RAW_ID} step (open-loop action, Kinematics obs)", med["raw"], ""),
        ("DrivingEnv + BEV + expert, Python loop", med["gym+expert"], ""),
        ("collect(), 1 worker, steady", med["collect x1"], f"{ratios['collect x1 / raw']:.2f}× raw (target ≥ 0.85×)"),
        ("collect(), 1 worker, wall incl. start-up", med["collect x1 wall"], ""),
        ("collect(), 2 workers, steady", med["collect x2"], f"{ratios['collect x2 / collect x1']:.2f}× 1 worker (target ≥ 1.8×)"),
        ("collect(), 2 workers, wall incl. start-up", med["collect x2 wall"], f"{ratios['collect x2 / collect x1 (wall)']:.2f}× 1 worker"),
    ]  # fmt: skip
    md = [f"# bench_collect\n\nCommand: `{cmd.strip()}`  \nMachine: {machine}\n",
          f"Town {TOWN}, {args.frames} frames per variant, episodes of ≤ {args.episode_len} frames, "
          f"BEV {args.bev_size}², medians of {args.reps} interleaved runs.\n",
          "| variant | frames/s | vs |", "|---|---|---|"]  # fmt: skip
    md += [f"| {name} | {v:.1f} | {vs} |" for name, v, vs in rows]
    md += [f"\ncollect() / DrivingEnv+expert loop (TorchRL collector + storage overhead): "
           f"{ratios['collect x1 / gym+expert']:.2f}×  ",
           f"Expert collisions: {coll}/{eps} episodes (the same seed-0 episodes in every collect run).\n",
           f"What \"raw\" is: highway-env 1.12.1 `{bench_env.RAW_ID}` with `ContinuousAction`, its own `step()` at "
           "15 Hz simulation / 5 Hz policy and its default Kinematics observation; reward/info code replaced by "
           "constants (`bench_env.raw_roundabout`); open-loop action; no BEV, no expert, no TorchRL, nothing "
           "stored. It is a reference for the cost of a bare highway-env step, not the same map or states."]  # fmt: skip
    (out / "bench_collect.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    run_recipe(main)
