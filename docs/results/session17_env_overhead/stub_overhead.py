# ruff: noqa
# Session-17 diagnostic, kept as run: TorchRL per-step overhead of DictObsEnv over a stub gym env
# that returns a fixed rural observation instantly (best of 20 reps of 300 steps, alternated 3x).
import time, sys
import numpy as np, torch

torch.set_num_threads(1)
from semi_torchrl.envs import make_env
from semi_torchrl.envs.torchrl_env import DictObsEnv
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import step_mdp
import gymnasium as gym

g = make_env("rural", seed=0, max_steps=100000).env
obs, _ = g.reset(seed=0)


class Stub(gym.Env):
    def __init__(s, inner):
        s.observation_space = inner.observation_space
        s.action_space = inner.action_space
        s.obs = {k: np.asarray(v) for k, v in obs.items()}

    def reset(s, seed=None, options=None):
        return {k: v.copy() for k, v in s.obs.items()}, {}

    def step(s, a):
        return {k: v.copy() for k, v in s.obs.items()}, 0.0, False, False, {}


from torchrl.envs import EnvBase


class Fast(DictObsEnv):
    pass


class WithPass(DictObsEnv):
    _step_proc_data = EnvBase._step_proc_data


pol = TensorDictModule(
    lambda sc: torch.zeros(*sc.shape[:-1], 3), in_keys=["step_count"], out_keys=["action"]
)


def t_roll(e, n=300, reps=10):
    best = 1e9
    for _ in range(reps):
        td = e.reset()
        t = time.perf_counter()
        e.rollout(n, pol, auto_reset=False, tensordict=td, break_when_any_done=False)
        best = min(best, time.perf_counter() - t)
    return 1000 * best / n


def t_step(e, n=300, reps=10):
    best = 1e9
    a = torch.zeros(3)
    for _ in range(reps):
        td = e.reset()
        t = time.perf_counter()
        for i in range(n):
            td.set("action", a)
            td = step_mdp(e.step(td), keep_other=True)
        best = min(best, time.perf_counter() - t)
    return 1000 * best / n


def t_raw(e, n=300, reps=10):
    best = 1e9
    td = e.reset()
    td.set("action", torch.zeros(3))
    for _ in range(reps):
        t = time.perf_counter()
        for i in range(n):
            e._step(td)
        best = min(best, time.perf_counter() - t)
    return 1000 * best / n


for name, cls in [("with EnvBase pass", WithPass), ("DictObsEnv (skips it)", Fast)] * 3:
    e = cls(Stub(g))
    print(
        name,
        "rollout %.3f  step+mdp %.3f  _step %.3f ms"
        % (t_roll(e, reps=20), t_step(e, reps=20), t_raw(e)),
    )
