"""benchmarks/bench_env.py's in-loop share: the gym env's own time inside a TorchRL loop."""

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_env  # noqa: E402


def test_env_share_counts_every_inner_step_and_stays_below_the_loop_time():
    """Why: the share replaces cross-run ratios that host drift made unreadable, so it must time
    exactly the wrapped DrivingEnv.step calls of this env (one per TorchRL step) and no more."""
    acts = bench_env.expert_drive("rural", 0, 12)
    env = bench_env.make_env("rural", seed=0, max_steps=len(acts) + 1)
    env.reset()
    dts = bench_env._time_inner_steps(env)
    for a in acts[:5]:
        env.env.step(a)
    assert len(dts) == 5 and all(dt > 0 for dt in dts)
    other = bench_env.make_env("rural", seed=0, max_steps=len(acts) + 1)  # not wrapped
    other.reset()
    other.env.step(acts[0])
    assert len(dts) == 5
    for fn in (bench_env.bench_torchrl, bench_env.bench_torchrl_step):
        rate, share = fn("rural", 0, acts, 10)
        assert rate > 0 and 0.0 < share < 1.0, (fn.__name__, rate, share)
    assert np.isfinite(share)


def test_floor_env_is_a_valid_torchrl_env_with_the_towns_spaces():
    """bench_floor times TorchRL over a stub env: it must be a real TorchRL env of the towns'
    spaces (the specs the towns' env has), or the floor would time something else."""
    from torchrl.envs.utils import check_env_specs

    from semi_torchrl.envs.driving_env import DrivingEnv
    from semi_torchrl.envs.torchrl_env import DictObsEnv

    real = DrivingEnv("rural")
    stub = DictObsEnv(bench_env._StubGym(real.observation_space, real.action_space))
    check_env_specs(stub)
    assert stub.observation_spec == bench_env.make_env("rural", seed=0).observation_spec
    floor = bench_env.bench_floor("rural", 20, 2)
    assert len(floor["rollout_us_reps"]) == len(floor["step_loop_us_reps"]) == 2
    assert floor["rollout_us"] == min(floor["rollout_us_reps"]) > 0
    assert floor["step_loop_us"] == min(floor["step_loop_us_reps"]) > 0
