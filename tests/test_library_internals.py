"""The library internals the package still relies on, pinned for the installed versions.

Each of these is a private name of TorchRL or tensordict used on purpose (the comment at the use
says why); if an upgrade changes it, these tests name what broke instead of letting the package
misbehave quietly. The pins in pyproject.toml (torchrl, tensordict >=0.14,<0.15) keep them true.
"""

from __future__ import annotations

import inspect

import torch
from tensordict import TensorDict
from torchrl.collectors import MultiAsyncCollector, MultiCollector
from torchrl.envs import EnvBase


def test_envbase_step_runs_the_post_step_pass_that_dictobsenv_overrides():
    # semi_torchrl/envs/torchrl_env.py overrides EnvBase._step_proc_data to skip a pass that
    # would change nothing; EnvBase.step must still be what calls it
    assert callable(getattr(EnvBase, "_step_proc_data", None))
    assert "_step_proc_data" in inspect.getsource(EnvBase.step)


def test_multi_collector_starts_its_workers_in_run_processes_and_keeps_weight_sync_schemes():
    # semi_torchrl/data/collection.py wraps MultiAsyncCollector._run_processes to shut the
    # weight-sync schemes down when a worker fails to start (else the process hangs at exit)
    assert callable(getattr(MultiAsyncCollector, "_run_processes", None))
    assert "self._run_processes()" in inspect.getsource(MultiCollector.__init__)
    assert "self._weight_sync_schemes" in inspect.getsource(inspect.getmodule(MultiCollector))


def test_tensordict_new_unsafe_builds_what_the_checked_constructor_builds():
    # semi_torchrl/envs/torchrl_env.py builds each step's TensorDict unchecked
    src = {"pixels": torch.zeros(3, 4, 4, dtype=torch.uint8), "done": torch.zeros(1, dtype=torch.bool)}
    fast = TensorDict._new_unsafe(dict(src), batch_size=())
    ref = TensorDict(dict(src), batch_size=())
    assert fast.batch_size == ref.batch_size and set(fast.keys()) == set(ref.keys())
    assert all(torch.equal(fast[k], ref[k]) for k in src)
