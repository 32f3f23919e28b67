"""benchmarks/bench_eval.py's clock: the shares of a row's time spent inside the timed functions."""

import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_eval  # noqa: E402


def test_importing_bench_eval_patches_nothing():
    """Why: the clock wraps DrivingEnv and VQEncode; only running the benchmark may do that."""
    from semi_torchrl.envs.driving_env import DrivingEnv

    assert not getattr(DrivingEnv.step, "_bench_eval_clock", False)


def test_clock_counts_the_time_inside_wrapped_functions_and_the_shares_sum_to_one():
    """Why: the env's share is the drift-free reading of the target 'policy, encoding and
    bookkeeping cost <= 20 %', so it must time exactly the wrapped calls, and what is left over
    must be the rest."""

    class Slow:
        def step(self, dt):
            time.sleep(dt)
            return dt

    clock = bench_eval._Clock()
    clock.wrap(Slow, "step", "env")
    start = time.perf_counter()
    assert Slow().step(0.02) == 0.02
    time.sleep(0.02)  # not wrapped: goes to the rest
    wall = time.perf_counter() - start
    shares = clock.shares(wall, env_alone_s=0.01)
    assert clock.s["env"] == pytest.approx(0.02, abs=0.01)
    assert 0.3 < shares["env_share"] < 0.7
    assert sum(shares[f"{k}_share"] for k in (*clock.KEYS, "rest")) == pytest.approx(1.0)
    assert shares["env_vs_alone"] == pytest.approx(clock.s["env"] / 0.01)
