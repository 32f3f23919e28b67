"""table2 with backend=ray on a local Ray instance: the local backend's results bit for bit, and
a training task whose worker is killed (SIGKILL) is retried, said so, and changes nothing.

One run of each backend (the table2 smoke preset, one method, one seed; the policy trains long
enough to be killed mid-way): the kill is of the Ray worker process running the task, found
by the pid the task wrote to the graph's start log (distributed/graph.py)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[1]
ARGS = ("--config-name", "smoke", "suites=[clean]", "methods=[sw]", "seeds=[0]", "job.threads=1",
        "job.eval.towns=[central]", "job.policy.train.steps=400", "job.policy.train.ckpt_every=50")


def _cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "benchmarks/table2.py", *ARGS, f"out_dir={out / 'w'}", f"results={out / 'res'}", *extra]


def _routes(out: Path) -> dict[str, list[str]]:
    """Every routes file of the experiment, its lines sorted (a batch writes routes as they
    finish): the per-route results, floats as written."""
    suite = out / "w" / "smoke" / "clean"
    files = {"baselines": suite / "baselines.jsonl", "sw_s0": suite / "sw_s0" / "eval" / "routes.jsonl"}
    return {k: sorted(p.read_text().splitlines()) for k, p in files.items()}


def _stats(out: Path) -> dict:
    """The merged statistics, their route lists sorted (they follow the routes files' order)."""
    suites = json.loads((out / "res" / "table2_smoke_stats.json").read_text())["suites"]
    for body in suites.values():
        body["routes"] = sorted(body["routes"], key=lambda r: json.dumps(r, sort_keys=True))
    return suites


def _started(start_logs: Path, task: str) -> int | None:
    for f in start_logs.glob("starts-*.jsonl"):
        for line in f.read_text().splitlines():
            if line.strip() and (x := json.loads(line))["task"] == task:
                return int(x["pid"])
    return None


def _training(run_dir: Path) -> bool:
    log = run_dir / "stages.jsonl"
    return log.exists() and any(json.loads(x) == {**json.loads(x), "stage": "policy", "status": "started"}
                                for x in log.read_text().splitlines() if x.strip())


def test_ray_gives_the_local_results_and_retries_a_killed_training_worker(tmp_path):
    local = subprocess.run(_cmd(tmp_path / "local"), cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert local.returncode == 0, local.stderr[-3000:]
    ray_out = tmp_path / "ray"
    driver = subprocess.Popen(_cmd(ray_out, "backend=ray", "ray.poll_s=1"), cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    killed = None
    try:
        deadline = time.monotonic() + 600
        while killed is None and driver.poll() is None and time.monotonic() < deadline:
            pid = _started(ray_out / "w" / "smoke" / "graph", "clean/sw_s0")
            if pid is not None and _training(ray_out / "w" / "smoke" / "clean" / "sw_s0"):
                os.kill(pid, signal.SIGKILL)  # the Ray worker running the training task
                killed = pid
            time.sleep(0.2)
        log, _ = driver.communicate(timeout=900)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert killed is not None, "the training task finished before it could be killed"
    assert driver.returncode == 0, log[-3000:]
    assert "[graph] clean/sw_s0: its worker died; retry 1 of 2" in log
    assert _routes(ray_out) == _routes(tmp_path / "local")
    assert _stats(ray_out) == _stats(tmp_path / "local")
    meta = json.loads((ray_out / "res" / "table2_smoke.json").read_text())["meta"]["graph"]
    assert meta["backend"] == "ray" and meta["retries"] == {"clean/sw_s0": 1} and meta["ray_startup_s"] > 0
