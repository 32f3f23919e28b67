"""A task graph run in turn here, or as Ray tasks: a whole experiment past one machine.

``benchmarks/table2.py`` describes its experiment as :class:`Task` s (per suite and seed the
data, per row and seed a training + evaluation run, per suite the reference rows), each naming
the tasks whose results it needs. ``run_graph(backend="local")`` runs them in list order in
this process, raising a task's error as itself (the behaviour of a plain loop);
``backend="ray"`` submits every task at once as a Ray task with its declared ``num_cpus`` /
``num_gpus`` and its inputs as ``ObjectRef`` arguments, so Ray starts each one as soon as its
inputs exist and a CPU is free (not suite by suite), and the driver only waits.

Why our own loop over Ray tasks rather than a workflow engine (Ray Workflows is deprecated;
Ray DAGs add nothing to ``.remote`` with ``ObjectRef`` arguments): what the project needs is
three promises that plain ``ray.wait`` does not keep by itself:

* **A worker that dies is retried and said.** Ray re-runs the task (``max_retries``; a task's
  own exception is not retried: it would fail again). Every try of a task appends a line to a
  start log, ``<shared_dir>/graph/starts-<time>-<pid>.jsonl`` (task, pid, host, time), so the
  driver prints a second start as a retry; the log is also the record of what ran where. (A
  file, not a tracker actor: an actor is one more worker process to start, and on a busy
  2-core host that start alone took minutes.)
  A task that fails for good is recorded by name with its error, the tasks that needed it are
  recorded as skipped, and every other task goes on; ``GraphReport.raise_failures`` names
  them all in one error at the end.
* **Nothing hangs.** Before submitting, a task that asks for more CPUs or GPUs than the cluster
  has is an error; while waiting, if no task has started or finished for
  ``start_timeout_s`` and none is running, the waiting tasks are cancelled and named. Every
  wait has a timeout (``poll_s``).
* **A killed driver loses nothing.** The tasks write their run directories themselves, with
  the main job's stage markers, so re-running the same command resubmits every task and each
  reuses its finished stages (a training stage resumes from its checkpoint): the same resume
  as the local backend. When a driver dies, Ray kills the tasks it owns.

Artefacts travel through a shared directory, not the object store: a task writes its run
directory under ``shared_dir`` (table2's ``out_dir``) and returns a small dict of paths and
timings. Every task first checks that ``shared_dir`` is there, so a node that does not mount
it fails at once with that message instead of writing a private copy.
"""

from __future__ import annotations

import json
import os
import socket
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from semi_torchrl.distributed.ray import init_ray

__all__ = ["GRAPH_BACKENDS", "GraphError", "GraphOptions", "GraphReport", "Task", "run_graph"]

GRAPH_BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(*args, *results of deps)``; ``fn`` a module-level function (Ray
    ships it by reference), ``args`` picklable."""

    name: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    deps: tuple[str, ...] = ()
    num_cpus: float = 1.0
    num_gpus: float = 0.0


@dataclass(frozen=True)
class GraphOptions:
    """How ``backend="ray"`` runs the graph (table2's ``ray:`` section)."""

    address: str | None = None  # null: $RAY_ADDRESS, else a `ray start` instance here, else a new one
    max_retries: int = 2  # re-runs of a task whose worker died (its own exception is not retried)
    start_timeout_s: float = 900.0  # no task started or finished for this long, none running: an error
    poll_s: float = 10.0  # the driver's wait timeout (progress and liveness checks)
    shared_dir: str | None = None  # a directory every task must see (the experiment's out_dir)

    def __post_init__(self) -> None:
        if isinstance(self.max_retries, bool) or not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise ValueError(f"ray.max_retries must be an int >= 0, got {self.max_retries!r}")
        for key in ("start_timeout_s", "poll_s"):
            if not float(getattr(self, key)) > 0:
                raise ValueError(f"ray.{key} must be > 0, got {getattr(self, key)!r}")


class GraphError(RuntimeError):
    """Tasks of a graph failed for good (or it could not be scheduled); the message names each."""


@dataclass
class GraphReport:
    """What a graph run gave: each finished task's result, and what failed and why."""

    results: dict[str, Any] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)  # name -> its error, one line
    skipped: dict[str, str] = field(default_factory=dict)  # name -> the failed input it needed
    retries: dict[str, int] = field(default_factory=dict)  # name -> re-runs after its worker died
    wall_s: float = 0.0
    startup_s: float = 0.0  # attaching to (or starting) Ray, before any task

    def raise_failures(self) -> None:
        """A GraphError naming every failed and skipped task, if any."""
        if self.failed or self.skipped:
            lines = [f"{n}: {e}" for n, e in self.failed.items()]
            lines += [f"{n}: not run, its input {d} failed" for n, d in self.skipped.items()]
            raise GraphError(f"{len(self.failed)} task(s) failed, {len(self.skipped)} skipped "
                             "(the finished ones are kept; re-run the same command to resume): "
                             + "; ".join(lines))


def _check(tasks: Sequence[Task]) -> None:
    seen: set[str] = set()
    for t in tasks:
        if t.name in seen:
            raise ValueError(f"two tasks are named {t.name!r}")
        if missing := [d for d in t.deps if d not in seen]:
            raise ValueError(f"task {t.name!r} needs {missing}, which no earlier task is")
        seen.add(t.name)


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}".rstrip(": ")


def run_graph(tasks: Sequence[Task], *, backend: str = "local", options: GraphOptions | None = None,
              log: Callable[[str], None] = print) -> GraphReport:
    """Run ``tasks`` (each after the tasks it names in ``deps``, which come earlier in the
    list); see the module docstring for what each backend promises."""
    if backend not in GRAPH_BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(GRAPH_BACKENDS)}, got {backend!r}")
    _check(tasks)
    opts = options or GraphOptions()
    if backend == "ray":
        return _run_ray(tasks, opts, log)
    start, rep = time.perf_counter(), GraphReport()
    for t in tasks:
        rep.results[t.name] = t.fn(*t.args, *(rep.results[d] for d in t.deps))
    rep.wall_s = time.perf_counter() - start
    return rep


# ------------------------------------------------------------------------------------ Ray
def _task(fn: Callable[..., Any], args: tuple, name: str, starts: str, registry: Any,
          shared: str | None, *deps: Any) -> Any:
    """A graph task inside its Ray worker: check the shared directory, log its start (one line
    per try, so the driver sees a retry as a second start), register the driver's user towns
    and methods, run."""
    host = socket.gethostname()
    if shared is not None and not Path(shared).is_dir():
        raise FileNotFoundError(f"{shared} is not visible on {host}: backend=ray needs out_dir on "
                                "a filesystem every node mounts (or a single-node cluster)")
    with open(starts, "a", encoding="utf-8") as f:  # one short O_APPEND write: whole lines
        f.write(json.dumps({"task": name, "pid": os.getpid(), "host": host, "time": time.time()}) + "\n")
    registry.restore()
    return fn(*args, *deps)


def _new_starts(path: Path, offset: int) -> tuple[list[dict], int]:
    """The complete lines of the start log past ``offset``, and the offset after them."""
    with open(path, "rb") as f:
        f.seek(offset)
        data = f.read()
    end = data.rfind(b"\n") + 1
    return [json.loads(x) for x in data[:end].splitlines() if x.strip()], offset + end


def _check_resources(ray: Any, tasks: Sequence[Task]) -> None:
    have = ray.cluster_resources()
    for t in tasks:
        for key, need in (("CPU", t.num_cpus), ("GPU", t.num_gpus)):
            if need > float(have.get(key, 0)):
                raise GraphError(f"task {t.name!r} needs {need:g} {key}(s) (ray.num_{key.lower()}s_per_task); "
                                 f"the Ray cluster has {float(have.get(key, 0)):g}: it could never start")


def _run_ray(tasks: Sequence[Task], opts: GraphOptions, log: Callable[[str], None]) -> GraphReport:
    t0 = time.perf_counter()
    ray = init_ray(opts.address)
    _check_resources(ray, tasks)
    from semi_torchrl.methods import WithRegistry  # the driver's user towns and methods

    registry = WithRegistry(None)
    # the tasks' start log: where every node sees it (shared_dir), else this node's temp dir
    log_dir = Path(opts.shared_dir) / "graph" if opts.shared_dir else Path(tempfile.mkdtemp(prefix="semi-graph-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    starts_path = log_dir / f"starts-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}.jsonl"
    starts_path.touch()
    rep = GraphReport(startup_s=time.perf_counter() - t0)
    remote = ray.remote(_task)
    refs: dict[str, Any] = {}
    for t in tasks:
        refs[t.name] = remote.options(
            name=t.name, num_cpus=t.num_cpus, num_gpus=t.num_gpus, max_retries=opts.max_retries,
            retry_exceptions=False,
        ).remote(t.fn, t.args, t.name, str(starts_path), registry, opts.shared_dir, *(refs[d] for d in t.deps))
    pending = {ref: name for name, ref in refs.items()}
    starts: dict[str, int] = {}
    offset, last = 0, time.monotonic()
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=opts.poll_s, fetch_local=False)
            new, offset = _new_starts(starts_path, offset)
            for line in new:
                name, pid, host = line["task"], line["pid"], line["host"]
                starts[name] = starts.get(name, 0) + 1
                if starts[name] > 1:
                    rep.retries[name] = starts[name] - 1
                    log(f"[graph] {name}: its worker died; retry {starts[name] - 1} of {opts.max_retries} "
                        f"(pid {pid} on {host})")
            for ref in ready:
                name = pending.pop(ref)
                try:
                    rep.results[name] = ray.get(ref, timeout=max(60.0, opts.poll_s))
                except ray.exceptions.RayTaskError as err:  # raised inside the task (or its input's)
                    cause = getattr(err, "cause", None) or err
                    rep.failed[name] = _one_line(cause)
                except ray.exceptions.RayError as err:  # its worker died max_retries + 1 times
                    rep.failed[name] = f"its worker died {starts.get(name, 0)} time(s): {_one_line(err)}"
                else:
                    log(f"[graph] {name}: done ({len(rep.results)}/{len(tasks)})")
                if name in rep.failed:
                    log(f"[graph] {name}: FAILED: {rep.failed[name]}")
            if ready or new:
                last = time.monotonic()
            running = {n for n in starts if n in pending.values()}
            if not running and pending and time.monotonic() - last > opts.start_timeout_s:
                waiting = sorted(pending.values())
                raise GraphError(f"no task started or finished for {opts.start_timeout_s:g} s and none is "
                                 f"running: {waiting} cannot be scheduled (cluster resources: "
                                 f"{ray.available_resources()}); raise ray.start_timeout_s if the cluster scales up")
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
    for t in tasks:  # a task whose input failed never ran: skipped, not failed
        if t.name in rep.failed and (bad := [d for d in t.deps if d in rep.failed or d in rep.skipped]):
            del rep.failed[t.name]
            rep.skipped[t.name] = bad[0]
    rep.wall_s = time.perf_counter() - t0
    return rep
