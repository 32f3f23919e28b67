"""``DictObsEnv``: a gymnasium env with a Dict-of-Box observation as a lean TorchRL ``EnvBase``.

Why not ``TransformedEnv(GymWrapper(env), StepCounter())``, as before? That stack cost about
0.42 ms per step on a 2-core machine before the env did any work (a stub env that returns a
fixed observation; docs/DESIGN.md, "Towns and environment"): GymWrapper
encodes each of the 12 observation entries through its spec (58 spec lookups a step), and the
``TransformedEnv`` layer alone (an empty one costs 0.2 ms) clones the input and walks the
transform for ``StepCounter``. The rural town's env steps in 1.9 ms, so that overhead alone put
the TorchRL env at 0.73–0.86× the gym env it wraps, against the target of within 10 %. This class does
what that stack did for our envs, and nothing else: the observation arrays become tensors
(``torch.from_numpy``: every array the env returns is freshly made), ``step_count`` counts the
steps of the episode as ``StepCounter`` did (same key, spec and values), terminated /
truncated / done and the reward are read as GymWrapper reads them, and ``set_seed`` resets the
env with that seed as GymWrapper's does (``DrivingEnv`` replays a seeded episode that has not
started, so the rollout's own reset gives that route). Everything else is TorchRL's
``EnvBase``: specs, ``rollout``, batching in ``SerialEnv`` / ``ParallelEnv``, collectors,
``append_transform``. The specs equal the GymWrapper + StepCounter specs key for key (tested),
and a seeded rollout equals theirs value for value (tested), so datasets do not change.

Only what our envs use is supported: a ``gymnasium.spaces.Dict`` of ``Box`` observations, a
``Box`` action, the gymnasium 5-tuple step API, no info-dict reader.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["DictObsEnv"]

_STEP_COUNT_MAX = torch.iinfo(torch.int64).max  # StepCounter's bound without max_steps


def _box_spec(space: spaces.Box, device: torch.device | None) -> Any:
    """The spec GymWrapper makes of a Box: unbounded for a discrete dtype or for bounds that are
    all infinite (a half-open box, such as [0, inf), stays bounded)."""
    if not isinstance(space, spaces.Box):
        raise TypeError(f"only Box spaces are supported, got {type(space).__name__}")
    dtype = torch.from_numpy(np.zeros((), space.dtype)).dtype
    if not dtype.is_floating_point:  # bool, uint8, ints
        return Unbounded(shape=space.shape, dtype=dtype, device=device)
    low, high = np.asarray(space.low), np.asarray(space.high)
    if (low == -np.inf).all() and (high == np.inf).all():
        return Unbounded(shape=space.shape, dtype=dtype, device=device)
    return Bounded(low=torch.as_tensor(low, dtype=dtype), high=torch.as_tensor(high, dtype=dtype),
                   shape=space.shape, dtype=dtype, device=device)


class DictObsEnv(EnvBase):
    """TorchRL env over ``env`` (a gymnasium env with a ``Dict`` of ``Box`` observations)."""

    def __init__(self, env: gym.Env, *, device: str | torch.device | None = None) -> None:
        obs_space = env.observation_space
        if not isinstance(obs_space, spaces.Dict):
            raise TypeError(f"the observation space must be a gymnasium Dict, got {type(obs_space).__name__}")
        super().__init__(device=device)
        self._env = env
        self._keys = tuple(obs_space.spaces)
        dev = self.device
        specs = {k: _box_spec(s, dev) for k, s in obs_space.spaces.items()}
        specs["step_count"] = Bounded(low=0, high=_STEP_COUNT_MAX, shape=(1,), dtype=torch.int64,
                                      device=dev)
        self.observation_spec = Composite(specs, shape=())
        self.action_spec = _box_spec(env.action_space, dev)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=dev)
        flag = Categorical(2, shape=(1,), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=())
        self._count = 0

    @property
    def env(self) -> gym.Env:
        """The wrapped gymnasium env."""
        return self._env

    def __getattr__(self, attr: str) -> Any:
        # As GymWrapper: what the TorchRL env lacks is looked up on the gymnasium env
        # (``env.expert``, ``env.route``), through any TransformedEnv on top.
        try:
            return super().__getattr__(attr)
        except AttributeError:
            env = self.__dict__.get("_env")
            if env is None or attr.startswith("__"):
                raise
            return getattr(env, attr)

    def _out(self, obs: dict[str, np.ndarray], extra: dict[str, torch.Tensor]) -> TensorDictBase:
        out = {k: torch.from_numpy(np.asarray(obs[k])) for k in self._keys}
        out.update(extra)
        out["step_count"] = torch.tensor([self._count], dtype=torch.int64)
        # Unchecked construction, as GymWrapper's own once its first step validated: every entry
        # is built here with its spec's dtype and shape (tests/test_towns_env.py checks them).
        # A private tensordict name: tests/test_library_internals.py pins its behaviour.
        td = TensorDict._new_unsafe(out, batch_size=())
        return td if self.device is None or self.device.type == "cpu" else td.to(self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        obs, _ = self._env.reset(**kwargs)
        self._count = 0
        no = torch.zeros(1, dtype=torch.bool)
        return self._out(obs, {"done": no, "terminated": no.clone(), "truncated": no.clone()})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy()
        obs, reward, terminated, truncated, _ = self._env.step(action)
        self._count += 1
        term = torch.tensor([bool(terminated)])
        trunc = torch.tensor([bool(truncated)])
        return self._out(obs, {"reward": torch.tensor([float(reward)], dtype=torch.float32),
                               "terminated": term, "truncated": trunc, "done": term | trunc})

    def _step_proc_data(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # Why skip EnvBase's post-step pass: it reshapes the reward to its spec and completes
        # missing done keys by walking the specs, ~0.04 ms a step (a fifth of this env's TorchRL
        # step cost; benchmarks/results/bench_env.md, the post-step pass column) for nothing
        # here: ``_step`` builds the reward and all three done keys at their specs' shapes and
        # dtypes (tests/test_towns_env.py checks that the pass would change nothing). With
        # ``run_type_checks`` on, it runs. tests/test_library_internals.py pins that
        # EnvBase.step still calls this private hook.
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict)
        return next_tensordict

    def _set_seed(self, seed: int | None) -> None:
        # As GymWrapper (gymnasium): a reset with the seed; the env's next plain reset replays it.
        self._reset(seed=seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._env.close()
        super().close(raise_if_closed=raise_if_closed)
