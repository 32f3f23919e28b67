"""Worker processes do not outlive their parent, and collectors do not hang the exit.

A driver killed with ``kill -9`` runs no clean-up, so its pool's workers are re-parented and,
without a watchdog, drive their shards on (two such orphans were once found half an hour
later). The test starts a real parent process, kills it mid-shard and waits for its worker.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

PARENT = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    from semi_torchrl.evaluation.workers import run_shards

    def slow(payload, shard):
        Path(payload).write_text(str(os.getpid()))  # the worker is in its shard now
        time.sleep(120)
        return shard

    if __name__ == "__main__":
        run_shards(slow, [0], payload=sys.argv[1], num_workers=1, on_done=lambda s, r: None)
    """
)


def _script_env() -> dict[str, str]:
    """The environment of a test script run in a subprocess: this checkout importable."""
    return {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the worker through /proc")
def test_worker_exits_when_its_parent_is_killed(tmp_path: Path) -> None:
    script, marker = tmp_path / "parent.py", tmp_path / "worker.pid"
    script.write_text(PARENT)
    env = _script_env()
    parent = subprocess.Popen([sys.executable, str(script), str(marker)], env=env)
    try:
        deadline = time.monotonic() + 120  # spawning imports torch: slow on a loaded machine
        while not marker.exists() or not marker.read_text():
            assert parent.poll() is None, "the parent exited before its worker started"
            assert time.monotonic() < deadline, "the worker never started its shard"
            time.sleep(0.2)
        worker = int(marker.read_text())
        assert _alive(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 20
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(worker), f"worker {worker} still runs after its parent was killed"
    finally:
        if parent.poll() is None:
            parent.kill()
        if marker.exists() and marker.read_text() and _alive(int(marker.read_text())):
            os.kill(int(marker.read_text()), signal.SIGKILL)


COLLECTOR_HELD_AT_EXIT = textwrap.dedent(
    """
    from functools import partial

    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.envs import GymEnv

    from semi_torchrl.data.collection import _local_collector

    HELD = []  # the collector stays referenced until the interpreter exits

    if __name__ == "__main__":
        policy = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
        with _local_collector([partial(GymEnv, "Pendulum-v1")] * 2, policy, 50) as collector:
            HELD.append(collector)
            for i, _ in enumerate(collector):
                if i >= 1:
                    break
        print("done", flush=True)
    """
)


def test_a_collector_referenced_at_exit_does_not_hang_the_interpreter(tmp_path: Path) -> None:
    """TorchRL 0.14 leaves a multi-process collector's weight-sync schemes to ``__del__``, which
    hangs at interpreter exit; ``_local_collector`` shuts them down (without it this script
    never exits: measured, killed at 120 s)."""
    script = tmp_path / "held.py"
    script.write_text(COLLECTOR_HELD_AT_EXIT)
    env = _script_env()
    try:
        out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True,
                             timeout=150)
    except subprocess.TimeoutExpired:
        pytest.fail("the script did not exit: a collector's clean-up hung the interpreter")
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("done")


def _parent_pid(payload: object, shard: int) -> int:
    return os.getppid()


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the server's command line in /proc")
def test_pools_fork_their_workers_from_one_preloaded_server() -> None:
    """Every pool's workers are children of the same forkserver, which imported the package
    before forking (so a later pool skips the imports); the driver is never their parent."""
    from semi_torchrl.evaluation import workers

    if "forkserver" not in __import__("multiprocessing").get_all_start_methods():
        pytest.skip("no forkserver on this OS (workers are spawned)")
    parents: list[int] = []
    for pool in range(2):
        lost = workers.run_shards(_parent_pid, [0, 1], payload=None, num_workers=2,
                                  on_done=lambda s, r: parents.append(r))
        assert lost == [] and len(parents) == 2 * (pool + 1)
    assert len(set(parents)) == 1 and parents[0] != os.getpid()
    server = parents[0]
    with open(f"/proc/{server}/cmdline", "rb") as f:
        cmd = f.read().decode(errors="replace")
    assert "forkserver" in cmd and "semi_torchrl.evaluation.evaluate" in cmd


THREADS = textwrap.dedent(
    """
    import json, os, sys
    from semi_torchrl.evaluation.workers import run_shards

    def blas_threads(payload, shard):
        import numpy as np
        before = len(os.listdir(f"/proc/{os.getpid()}/task"))
        a = np.random.rand(400, 400)
        a @ a  # OpenBLAS starts its pool's threads on a product this size
        return before, len(os.listdir(f"/proc/{os.getpid()}/task"))

    if __name__ == "__main__":
        env = dict(os.environ)
        out = []
        run_shards(blas_threads, [0, 1], payload=None, num_workers=2, on_done=lambda s, r: out.append(r))
        print(json.dumps({"threads": out, "environ_restored": dict(os.environ) == env}))
    """
)


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="counts the worker's threads through /proc")
def test_workers_start_with_one_blas_thread_whatever_the_drivers_environment(tmp_path: Path) -> None:
    """With OMP_NUM_THREADS unset in the driver, a worker forked from the forkserver ran a second,
    spinning OpenBLAS thread (numpy sizes its pool at import, in the server), and two workers
    evaluated 3-4x slower than with it set. The pool's processes now start with one
    thread whatever the driver's environment, which is left as it was."""
    script = tmp_path / "threads.py"
    script.write_text(THREADS)
    env = {k: v for k, v in _script_env().items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["environ_restored"]
    for before, after in res["threads"]:
        assert after == before, res  # no OpenBLAS thread beside the worker's own
