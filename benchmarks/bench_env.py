"""Environment throughput, side by side in one run: a raw highway-env reference and every town.

Measures:

* ``raw`` (once, the reference): highway-env's own ``roundabout-v0`` scenario, stepped with its
  own ``step()`` (``ContinuousAction``, its default Kinematics observation, 15 Hz simulation /
  5 Hz policy) under an open-loop action (gentle throttle, small random steer), a seeded reset
  every ``raw_episode`` steps. Only its reward/info code, which assumes discrete actions and
  raises in ``reset()``, is replaced by constants (:func:`raw_roundabout`). No BEV, no route.
* per town, on the expert's own drive of one route (``seed``), *replayed* open-loop on
  ``DrivingEnv(expert=False)`` (same seed + same actions = the same states, without the
  expert's cost):

  * ``gym``: the :class:`DrivingEnv` step (town traffic, route, BEV, signals), timed per step;
    ``early_ms`` = mean over steps ``[0, steps)``, ``late_ms`` = mean over ``[late_at,
    late_at + steps)`` of the same route (the cost must stay flat along a long test; null when
    the expert's test ended before);
  * ``torchrl``: ``make_env`` (``DictObsEnv``) driven by ``env.rollout`` with the same
    actions through a replay policy module, steps ``[0, steps)``;
  * ``torchrl step``: the same env stepped with ``env.step`` + ``step_mdp`` and the action
    written in, no policy module, nothing stacked (the env's own cost, as ``gym`` times it);
  * ``bev_ms``: the BEV rasteriser alone, on poses the drive visited; ``bev_share`` of an early step;
  * ``reset_ms``: ``DrivingEnv.reset`` with ``resets`` different seeds;
  * ``parallel`` (``parallel_towns``): ``ParallelEnv(2)`` vs ``ParallelEnv(1)`` driven by the
    expert, default and ``use_buffers=False``.
* ``floor`` (once): TorchRL's own cost of a step, ``DictObsEnv`` over a stub gym env with the
  towns' observation space that returns a fixed observation (no simulation), in ``env.rollout``
  and in the step loop. Why: it bounds the env's share a loop can reach in a town whose env
  steps in t ms, t / (t + floor), so a share under 90 % is TorchRL's fixed cost, not the
  wrapper's, where even that bound is under 90 % (rural's rollout on an AVX512 host,
  benchmarks/results/bench_env_avx512.md).

    python benchmarks/bench_env.py                 # writes benchmarks/results/bench_env.*
    python benchmarks/bench_env.py steps=50 late_at=100 towns=[village] parallel_towns=[] out=runs/bench
    python benchmarks/bench_env.py --help          # every key, its default and meaning

Keys and defaults: ``BenchEnvConfig`` below; presets ``benchmarks/configs/bench_env/``.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
import types
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torchrl  # noqa: E402
from gymnasium.envs.registration import load_env_creator  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.envs import EnvBase, ParallelEnv  # noqa: E402
from torchrl.envs.utils import step_mdp  # noqa: E402

from semi_torchrl import make_env, make_expert  # noqa: E402
from semi_torchrl.envs.action import STEER_MAX, action_to_controls  # noqa: E402
from semi_torchrl.envs.driving_env import DrivingEnv  # noqa: E402
from semi_torchrl.envs.towns import eval_towns  # noqa: E402
from semi_torchrl.utils.config import compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.results import machine  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"
RAW_ID = "roundabout-v0"


@dataclass
class BenchEnvConfig:
    towns: list[str] = field(default_factory=eval_towns)  # towns to measure
    steps: int = 300  # steps per measurement window
    late_at: int = 1000  # start of the late window on the same route (flat cost along a route)
    seed: int = 0  # the route the expert drives (a collection seed)
    resets: int = 10  # seeds timed for reset_ms
    raw_episode: int = 150  # raw: steps between resets
    parallel_towns: list[str] = field(default_factory=lambda: ["central"])  # + ParallelEnv(2) vs (1)
    # gym and TorchRL timed alternately this many times, the fastest of each kept: whichever
    # ran first paid the process's first-run costs (with one rep `central`, the first town,
    # read TorchRL 1.20x its gym env)
    reps: int = 3
    out: str | None = None  # results folder (null: benchmarks/results)


def raw_roundabout() -> gym.Env:
    """highway-env's ``roundabout-v0`` with continuous actions: its class, its ``step``.

    ``gym.make("roundabout-v0")`` with ``ContinuousAction`` raises in its own ``reset()``
    (``_rewards`` tests ``action in [0, 2]``, a discrete-action assumption), so the reward and
    info methods are replaced by constants; everything else is highway-env's.
    """
    base = load_env_creator(gym.spec(RAW_ID).entry_point)
    cls = type(f"Continuous{base.__name__}", (base,),
               {"_info": lambda self, obs, action=None: {}, "_reward": lambda self, action: 0.0})
    return cls(config={"action": {"type": "ContinuousAction"}, "simulation_frequency": 15,
                       "policy_frequency": 5, "duration": 1e9})


def open_loop_actions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.zeros((n, 3), np.float32)
    a[:, 0] = 0.3
    a[:, 2] = rng.uniform(-0.05, 0.05, n)
    return a


def bench_raw(n: int, episode: int) -> float:
    """Steps/s of highway-env's own roundabout-v0 ``step`` (open-loop action)."""
    sim = raw_roundabout()
    acts = open_loop_actions(n)
    sim.reset(seed=0)
    start = time.perf_counter()
    for i in range(n):
        if i and i % episode == 0:
            sim.reset(seed=i)
        acc, steer = action_to_controls(acts[i])
        # highway-env's ContinuousAction maps [-1, 1] to ±5 m/s² and ±π/4 rad.
        sim.step(np.array([acc / 5.0, steer / STEER_MAX], np.float32))
    return n / (time.perf_counter() - start)


def expert_drive(town: str, seed: int, n: int) -> np.ndarray:
    """The expert's actions on route ``seed``, up to ``n`` steps or the end of its test."""
    env = DrivingEnv(town, expert=True, max_steps=max(n, 1))
    obs, _ = env.reset(seed=seed)
    acts = []
    for _ in range(n):
        acts.append(obs["expert_action"])
        obs, _, term, trunc, _ = env.step(obs["expert_action"])
        if term or trunc:
            break
    return np.asarray(acts, np.float32)


def bench_gym(town: str, seed: int, acts: np.ndarray, steps: int, late_at: int) -> dict:
    """Replay ``acts`` on DrivingEnv: per-step times, BEV ms on visited poses."""
    env = DrivingEnv(town, max_steps=len(acts) + 1)
    env.reset(seed=seed)
    dts, poses = [], []
    for i, a in enumerate(acts):
        t0 = time.perf_counter()
        env.step(a)
        dts.append(time.perf_counter() - t0)
        if i % 10 == 0:
            poses.append(env.vehicle_boxes())
    dts = np.asarray(dts)
    start = time.perf_counter()
    for ego, others in poses * 5:
        env.bev.render(ego, others)
    bev_ms = 1000 * (time.perf_counter() - start) / (5 * len(poses))
    early = 1000 * float(dts[:steps].mean())
    late = 1000 * float(dts[late_at:late_at + steps].mean()) if len(dts) >= late_at + steps else None
    return {"early_ms": early, "late_ms": late, "late_vs_early": late / early if late else None,
            "gym_steps_s": 1000 / early, "bev_ms": bev_ms, "bev_share": bev_ms / early,
            "route_steps": len(acts)}  # fmt: skip


def bench_reset(town: str, n: int) -> float:
    env = DrivingEnv(town)
    env.reset(seed=0)  # maps and rasters are cached per process: time the per-test reset
    start = time.perf_counter()
    for s in range(1, n + 1):
        env.reset(seed=s)
    return 1000 * (time.perf_counter() - start) / n


class _Replay(nn.Module):
    def __init__(self, acts: np.ndarray) -> None:
        super().__init__()
        self.acts = torch.as_tensor(acts)

    def forward(self, step_count: torch.Tensor) -> torch.Tensor:
        return self.acts[step_count.reshape(-1).clamp(max=len(self.acts) - 1)].reshape(*step_count.shape[:-1], 3)


def _time_inner_steps(env: EnvBase) -> list[float]:
    """Time the wrapped ``DrivingEnv.step`` calls inside the TorchRL env: their sum over the
    loop's wall time is the env's own share of it, measured in the same run, so it does not move
    with the host's speed between reps (the cross-run ratios scatter by up to 30 %)."""
    inner, step, dts = env.env, env.env.step, []

    def timed(action):
        t0 = time.perf_counter()
        out = step(action)
        dts.append(time.perf_counter() - t0)
        return out

    inner.step = timed  # an instance attribute: this env only
    return dts


def bench_torchrl(town: str, seed: int, acts: np.ndarray, steps: int) -> tuple[float, float]:
    """``env.rollout`` steps/s, and the gym env's own share of its wall time."""
    env = make_env(town, seed=seed, max_steps=len(acts) + 1)
    policy = TensorDictModule(_Replay(acts), in_keys=["step_count"], out_keys=["action"])
    td = env.reset()  # route `seed` (a reset before any step replays the seeded episode)
    dts = _time_inner_steps(env)
    start = time.perf_counter()
    env.rollout(steps, policy, auto_reset=False, tensordict=td, break_when_any_done=False)
    wall = time.perf_counter() - start
    return steps / wall, sum(dts) / wall


def bench_torchrl_step(town: str, seed: int, acts: np.ndarray, steps: int,
                       envbase_pass: bool = False) -> tuple[float, float]:
    """The TorchRL env alone, as the gym loop times ``DrivingEnv.step`` alone: ``env.step`` then
    ``step_mdp`` (what carries ``next`` to the root), the action written into the tensordict, no
    policy module and no trajectory kept (``rollout`` adds both: ``bench_torchrl``).
    ``envbase_pass``: with EnvBase's own post-step pass, which ``DictObsEnv`` skips (~0.04 ms a step)."""
    env = make_env(town, seed=seed, max_steps=len(acts) + 1)
    if envbase_pass:
        env._step_proc_data = types.MethodType(EnvBase._step_proc_data, env)
    a = torch.as_tensor(acts)
    td = env.reset()
    dts = _time_inner_steps(env)
    start = time.perf_counter()
    for i in range(steps):
        td.set("action", a[i])
        td = step_mdp(env.step(td), keep_other=True)
    wall = time.perf_counter() - start
    return steps / wall, sum(dts) / wall


def bench_parallel(town: str, n: int, workers: int, use_buffers: bool) -> float:
    fns = [partial(make_env, town, seed=s, expert=True) for s in range(workers)]
    penv = ParallelEnv(workers, fns, use_buffers=use_buffers)
    try:
        penv.rollout(3, make_expert(), break_when_any_done=False)
        steps = max(1, n // workers)
        start = time.perf_counter()
        penv.rollout(steps, make_expert(), break_when_any_done=False)
        return steps * workers / (time.perf_counter() - start)
    finally:
        penv.close()


class _StubGym(gym.Env):
    """The towns' spaces, a fixed observation, no simulation (``bench_floor``)."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.observation_space, self.action_space = observation_space, action_space
        self._obs = {k: np.asarray(v) for k, v in observation_space.sample().items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        return {k: v.copy() for k, v in self._obs.items()}, {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        return {k: v.copy() for k, v in self._obs.items()}, 0.0, False, False, {}


def bench_floor(town: str, steps: int, reps: int) -> dict:
    """TorchRL's per-step cost (µs) over a stub env with ``town``'s spaces: ``env.rollout`` with a
    policy module, and the ``env.step`` + ``step_mdp`` loop (the fastest of ``reps``)."""
    from semi_torchrl.envs.torchrl_env import DictObsEnv

    real = DrivingEnv(town)
    env = DictObsEnv(_StubGym(real.observation_space, real.action_space))
    real.close()
    act = torch.zeros(env.action_spec.shape)
    policy = TensorDictModule(lambda speed: act.clone(), in_keys=["speed"], out_keys=["action"])
    roll, loop = [], []
    for _ in range(reps):
        start = time.perf_counter()
        env.rollout(steps, policy, break_when_any_done=False)
        roll.append((time.perf_counter() - start) / steps * 1e6)
        td = env.reset()
        start = time.perf_counter()
        for _ in range(steps):
            td.set("action", act.clone())
            td = step_mdp(env.step(td), keep_other=True)
        loop.append((time.perf_counter() - start) / steps * 1e6)
    return {"rollout_us": min(roll), "step_loop_us": min(loop), "rollout_us_reps": roll, "step_loop_us_reps": loop}


def _f(x: float | None, fmt: str) -> str:
    return "–" if x is None else format(x, fmt)


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "bench_env", argv, schema=BenchEnvConfig)
    args: BenchEnvConfig = OmegaConf.to_object(cfg)
    out = Path(args.out) if args.out else RESULTS
    torch.set_num_threads(1)
    raw = bench_raw(args.steps, args.raw_episode)
    print(json.dumps({"raw": RAW_ID, "raw_steps_s": round(raw, 1)}), flush=True)
    floor = bench_floor(args.towns[0], max(args.steps, 1000), args.reps)
    print(json.dumps({"floor": {k: round(v, 1) for k, v in floor.items() if not k.endswith("reps")}}), flush=True)
    rows = []
    for town in args.towns:
        acts = expert_drive(town, args.seed, args.late_at + args.steps)
        steps = min(args.steps, len(acts))
        if args.reps < 1:
            raise ValueError(f"reps must be >= 1, got {args.reps}")
        gyms, tls, tsteps, tpass = [], [], [], []
        for _ in range(args.reps):  # alternating, so neither side always runs first
            gyms.append(bench_gym(town, args.seed, acts, steps, args.late_at))
            tls.append(bench_torchrl(town, args.seed, acts, steps))
            tsteps.append(bench_torchrl_step(town, args.seed, acts, steps))
            tpass.append(bench_torchrl_step(town, args.seed, acts, steps, envbase_pass=True))
        row = {"town": town, "steps": steps, **max(gyms, key=lambda g: g["gym_steps_s"])}
        row["torchrl_steps_s"] = max(r for r, _ in tls)
        row["torchrl_step_steps_s"] = max(r for r, _ in tsteps)
        row["torchrl_step_envbase_pass_steps_s"] = max(r for r, _ in tpass)
        # the gym env's own share of each TorchRL loop, same run (median over reps)
        row["rollout_env_share"] = float(np.median([sh for _, sh in tls]))
        row["step_loop_env_share"] = float(np.median([sh for _, sh in tsteps]))
        row["gym_steps_s_reps"] = [g["gym_steps_s"] for g in gyms]
        row["torchrl_steps_s_reps"] = [r for r, _ in tls]
        row["torchrl_step_steps_s_reps"] = [r for r, _ in tsteps]
        row["torchrl_step_envbase_pass_steps_s_reps"] = [r for r, _ in tpass]
        row["rollout_env_share_reps"] = [sh for _, sh in tls]
        row["step_loop_env_share_reps"] = [sh for _, sh in tsteps]
        row["torchrl_vs_gym"] = row["torchrl_steps_s"] / row["gym_steps_s"]
        row["torchrl_step_vs_gym"] = row["torchrl_step_steps_s"] / row["gym_steps_s"]
        row["envbase_pass_vs_gym"] = row["torchrl_step_envbase_pass_steps_s"] / row["gym_steps_s"]
        row["torchrl_vs_raw"] = row["torchrl_steps_s"] / raw
        # the best env share each loop can reach over TorchRL's fixed cost (bench_floor)
        step_us = 1e6 / row["gym_steps_s"]
        row["rollout_share_bound"] = step_us / (step_us + floor["rollout_us"])
        row["step_loop_share_bound"] = step_us / (step_us + floor["step_loop_us"])
        row["reset_ms"] = bench_reset(town, args.resets)
        if town in args.parallel_towns:
            one = bench_parallel(town, args.steps, 1, True)
            row["parallel1_steps_s"] = one
            row["parallel2_vs_1"] = bench_parallel(town, args.steps, 2, True) / one
            row["parallel2_nobuf_vs_1"] = bench_parallel(town, args.steps, 2, False) / one
        rows.append(row)
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    meta = {
        "command": "python benchmarks/bench_env.py " + " ".join(sys.argv[1:]),
        "machine": machine(),
        "torch": torch.__version__, "torchrl": torchrl.__version__, "python": platform.python_version(),
        "raw": RAW_ID, "raw_steps_s": raw, "floor": floor, "config": OmegaConf.to_container(cfg),
        "targets": {"bev_share": "<= 0.10", "late_vs_early": "~1 (flat)", "parallel2_vs_1": ">= 1.8"},
    }  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_env.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# bench_env", "", f"Command: `{meta['command'].strip()}`  ",
        f"Machine: {meta['machine']}, torch {meta['torch']}, torchrl {meta['torchrl']}", "",
        f"Reference: raw highway-env `{RAW_ID}` (its own `step()`, ContinuousAction, Kinematics obs, "
        f"open-loop action): **{raw:.0f} steps/s**. Towns: the expert's drive of route seed {args.seed} "
        f"replayed open-loop; early = steps [0, {args.steps}), late = [{args.late_at}, "
        f"{args.late_at + args.steps}) of the same route. DrivingEnv and TorchRL env timed alternately "
        f"{args.reps}×, the fastest of each kept (every rep in the JSON).", "",
        "| town | DrivingEnv steps/s | early ms | late ms | late/early | TorchRL env steps/s | TorchRL/gym "
        "| TorchRL/raw | env.step loop steps/s | step loop/gym | step loop with EnvBase's post-step pass/gym | BEV ms | BEV share | reset ms "
        "| ParallelEnv(2)/1 | (use_buffers=False) | env's share of the rollout (bound) | env's share of the step loop (bound) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['town']} | {r['gym_steps_s']:.0f} | {r['early_ms']:.2f} | {_f(r['late_ms'], '.2f')} | "
            f"{_f(r['late_vs_early'], '.2f')} | {r['torchrl_steps_s']:.0f} | {r['torchrl_vs_gym']:.2f}× | "
            f"{r['torchrl_vs_raw']:.2f}× | {r['torchrl_step_steps_s']:.0f} | {r['torchrl_step_vs_gym']:.2f}× | "
            f"{r['envbase_pass_vs_gym']:.2f}× | "
            f"{r['bev_ms']:.2f} | {100 * r['bev_share']:.1f} % | "
            f"{r['reset_ms']:.1f} | {_f(r.get('parallel2_vs_1'), '.2f')} | {_f(r.get('parallel2_nobuf_vs_1'), '.2f')} | "
            f"{100 * r['rollout_env_share']:.1f} % ({100 * r['rollout_share_bound']:.0f} %) | "
            f"{100 * r['step_loop_env_share']:.1f} % ({100 * r['step_loop_share_bound']:.0f} %) |"
        )  # fmt: skip
    lines += ["", "TorchRL env steps/s: `env.rollout` with a replay policy module (TorchRL's generic "
              "loop: policy call, `step`, `step_mdp`, a copy of each step's tensordict and the stacked "
              "trajectory; evaluation runs the step loop, batched, and collection TorchRL's `Collector`). "
              "env.step loop: "
              "`env.step` + `step_mdp` with the action written in, the TorchRL analogue of the gym loop, "
              "which times `DrivingEnv.step` alone (the env's cost without the rollout's). "
              "With EnvBase's post-step pass: the same loop with TorchRL's reward reshape and done-key "
              "completion, which `DictObsEnv` skips (its `_step` already builds them). "
              "Env's share: the time inside `DrivingEnv.step` over the TorchRL loop's wall time, in the "
              "same run (median of the reps): 1 − share is what TorchRL and our wrapper add, free of "
              "the host's drift between the gym and TorchRL reps; the target ≥ 90 % is the "
              "TorchRL env's 'within 10 % of the gym env'. "
              f"TorchRL's floor: {floor['rollout_us']:.0f} µs a step in `env.rollout` and "
              f"{floor['step_loop_us']:.0f} µs in the step loop, over a stub env with the towns' spaces "
              "and no simulation (`bench_floor`); (bound): the share each loop could reach over that "
              "fixed cost, DrivingEnv's step / (its step + the floor).",
              "", "Targets: BEV ≤ 10 % of a step; late/early ≈ 1 (flat cost along a route); "
              "2 workers ≥ 1.8× one. A late cell is – when the expert's test ended before "
              f"step {args.late_at + args.steps} (route_steps in the JSON)."]
    (out / "bench_env.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    run_recipe(main)
