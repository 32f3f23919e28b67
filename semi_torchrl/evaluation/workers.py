"""Route shards on worker processes: the cores simulate, nothing waits on a per-step exchange.

Why processes with whole shards rather than a ``ParallelEnv``: on the 2-core machine a
``ParallelEnv(2)`` stepped in lock-step with the parent's policy gave 0.9–1.1× one env (every
step waits for the slowest worker, then the workers wait for the parent's encoder and policy).
Routes are independent, so each worker process instead runs whole shards
(:func:`semi_torchrl.evaluation.batched.run_routes_batched`, TorchRL rollouts on a
``SerialEnv``) with its own copy of the policy, and only results travel back.

Robustness: a worker that dies (killed, out of memory, a crash in native code) breaks the pool;
the shards it lost are reported by name (``on_lost``) and retried once in a fresh pool, then
returned as lost, so the caller records their routes as failures. Nothing waits forever on a
dead process: ``concurrent.futures`` notices the death (``BrokenProcessPool``). The other way
round too: a worker whose parent dies (``kill -9``, an OOM kill of the driver) exits within a
second (``_exit_with_parent``) instead of driving its shard on as an orphan holding a core;
before it, two such orphans were found still running half an hour after their parent was killed.

Workers start from a **forkserver** preloaded with this package (``_PRELOAD``), not by plain
``spawn``. Why: a spawned worker imports torch, tensordict, torchrl and highway-env before it
drives a frame, 4.8 s for a pool of two on a fast host and 12.9 s on a slow one, and a program
that evaluates several times (the main job's select and evaluate stages, table2's ~60 evaluations)
paid it for every pool. The forkserver imports them once, in a fresh single-threaded process, and
forks each worker from it, so every pool after the first starts in a fraction of a second
(``benchmarks/bench_eval.py``'s cold and warm start-up). Plain ``fork`` of the driver would be
faster still but is unsafe: the driver may hold torch/OpenMP threads. Semantics are spawn's: a
worker imports the caller's ``__main__`` as ``__mp_main__``, so scripts still need
``if __name__ == "__main__":``. Where the OS has no forkserver, ``spawn``.

**One thread per pool, from the start.** The forkserver (or a spawned worker) starts with
``OMP_NUM_THREADS=1`` and ``OPENBLAS_NUM_THREADS=1`` in its environment
(``_ONE_THREAD_ENV``), whatever the driver's. Why: numpy's OpenBLAS sizes its thread pool
from the environment when numpy is imported, which the forkserver's preload does; setting the
variable later in ``_init`` is too late for it. Without it, on a 2-core machine each worker
ran a second OpenBLAS thread at ~48 % of a core beside its main thread, and two workers
evaluated a trained SEMI policy at 88–110 frames/s against 357–411 with it (and 215 in one
process), so the main job's evaluate stage took 240–374 s instead of 91 s whenever
``OMP_NUM_THREADS`` was not set in the shell and no earlier stage had set it in the driver
(a resumed run). Tested: a worker's OpenBLAS has one thread with the variable unset.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from semi_torchrl.methods import WithRegistry

__all__ = ["run_shards"]

_STATE: dict[str, Any] = {}

# What the forkserver imports once for every worker it forks: the evaluation entry points and,
# through them, torch, tensordict, torchrl, gymnasium and highway-env; then ``_freeze``, which
# freezes them out of the garbage collections (its docstring).
_PRELOAD = ["semi_torchrl.evaluation.evaluate", "semi_torchrl.evaluation._freeze"]
# The environment a pool's processes start with: one OpenMP and one OpenBLAS thread (docstring)
_ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@contextlib.contextmanager
def _environ(overrides: dict[str, str]) -> Any:
    """``os.environ`` with ``overrides`` inside the block, the caller's values restored after."""
    old = {k: os.environ.get(k) for k in overrides}
    os.environ.update(overrides)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _context() -> mp.context.BaseContext:
    """The forkserver context, preloaded (module docstring); spawn where there is none."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)  # read when the server starts; later calls change nothing
    return ctx


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _exit_with_parent(parent: int, period_s: float = 1.0) -> None:
    """Exit this worker as soon as the driver ``parent`` is gone. A daemon thread polls
    (portable, unlike Linux's ``PR_SET_PDEATHSIG``); ``os._exit`` because the main thread may be
    deep in a rollout. A forkserver's worker is the server's child, not the driver's, so the
    thread watches both: the driver itself, and its own parent (the server exits with the
    driver, and the worker is then re-parented)."""
    own_parent = os.getppid()

    def watch() -> None:
        while os.getppid() == own_parent and _alive(parent):
            time.sleep(period_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _init(payload: Any, init: Callable[[Any], Any] | None, parent: int, registry: Any) -> None:
    _exit_with_parent(parent)
    registry.restore()  # the driver's user towns and methods (methods.WithRegistry)
    # One torch thread per worker: the workers already use every core (measured fastest).
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    _STATE["payload"] = init(payload) if init is not None else payload


def _call(fn: Callable[[Any, Any], Any], shard: Any) -> Any:
    return fn(_STATE["payload"], shard)


def run_shards(
    fn: Callable[[Any, Any], Any],
    shards: Sequence[Any],
    *,
    payload: Any,
    num_workers: int,
    on_done: Callable[[Any, Any], None],
    on_lost: Callable[[Any, str], None] | None = None,
    init: Callable[[Any], Any] | None = None,
    retries: int = 1,
) -> list[Any]:
    """Run ``fn(payload, shard)`` for every shard on ``num_workers`` worker processes.

    ``payload`` (the policies, the VQ-VAE) is sent once per worker, ``init(payload)`` runs there
    first. ``on_done(shard, result)`` is called in this process as each shard finishes;
    ``on_lost(shard, reason)`` when a worker died under it. Returns the shards still lost
    after ``retries`` fresh pools. An exception raised *by* ``fn`` is not a lost worker: it
    propagates (``fn`` should record its own per-route failures).
    """
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be an int >= 1, got {num_workers!r}")
    todo = list(shards)
    for _attempt in range(retries + 1):
        if not todo:
            return []
        lost: list[Any] = []
        with ProcessPoolExecutor(min(num_workers, len(todo)), mp_context=_context(),
                                 initializer=_init,
                                 initargs=(payload, init, os.getpid(), WithRegistry(None))) as pool:
            # The pool starts its processes on the first submit (and the forkserver with the
            # first of them, once per driver): they inherit this environment
            with _environ(_ONE_THREAD_ENV):
                futures = {pool.submit(_call, fn, s): s for s in todo}
            while futures:
                finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                for fut in finished:
                    shard = futures.pop(fut)
                    try:
                        result = fut.result()
                    except BrokenProcessPool as err:
                        lost.append(shard)
                        if on_lost is not None:
                            on_lost(shard, f"worker process died ({err})")
                        continue
                    on_done(shard, result)
        todo = lost
    return todo
