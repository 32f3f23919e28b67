"""The task graph (semi_torchrl/distributed/graph.py) on both backends, with standard-library
functions as tasks (a Ray worker imports them by name): results by name, inputs passed on,
a failed task named with its error while the others finish, the tasks that needed it skipped,
and what can never be scheduled an error at once or after the liveness timeout, never a hang."""

import json
import operator
import time

import pytest

from semi_torchrl.distributed.graph import GraphError, GraphOptions, Task, _task, run_graph

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


def graph():
    return [Task("a", operator.add, (1, 2)), Task("b", operator.mul, (10,), deps=("a",)),
            Task("c", operator.add, (5,), deps=("a",)), Task("d", operator.add, deps=("b", "c"))]


def test_the_local_backend_runs_in_order_and_raises_a_tasks_error_as_itself():
    rep = run_graph(graph())
    assert rep.results == {"a": 3, "b": 30, "c": 8, "d": 38}
    with pytest.raises(ValueError, match="invalid literal"):
        run_graph([Task("bad", int, ("x",))])
    with pytest.raises(ValueError, match=r"task 'b' needs \['a'\], which no earlier task is"):
        run_graph([Task("b", abs, deps=("a",))])
    with pytest.raises(ValueError, match="backend must be one of local, ray, got 'slurm'"):
        run_graph(graph(), backend="slurm")
    with pytest.raises(ValueError, match="ray.max_retries must be an int >= 0, got -1"):
        GraphOptions(max_retries=-1)


def test_ray_gives_the_local_results_and_reports_failures_by_name(local_ray, tmp_path):
    opts = GraphOptions(poll_s=1, shared_dir=str(tmp_path))
    assert run_graph(graph(), backend="ray", options=opts).results == run_graph(graph()).results
    starts = [json.loads(x) for f in (tmp_path / "graph").glob("starts-*.jsonl") for x in f.read_text().splitlines()]
    assert sorted(x["task"] for x in starts) == ["a", "b", "c", "d"]  # one try each, with pid and host
    tasks = [*graph(), Task("bad", int, ("x",)), Task("after_bad", operator.add, (1,), deps=("bad",)),
             Task("slow", time.sleep, (2,))]
    lines = []
    rep = run_graph(tasks, backend="ray", options=opts, log=lines.append)
    assert rep.results["d"] == 38 and "slow" in rep.results  # the others went on
    assert rep.failed == {"bad": "ValueError: invalid literal for int() with base 10: 'x'"}
    assert rep.skipped == {"after_bad": "bad"}
    assert any(line.startswith("[graph] bad: FAILED: ValueError") for line in lines)
    with pytest.raises(GraphError, match=r"1 task\(s\) failed, 1 skipped .*bad: ValueError.*after_bad: not run, its input bad failed"):
        rep.raise_failures()
    # a node that does not see the shared out_dir: the task fails at once, saying so (run here,
    # as a worker of such a node would run it)
    missing = tmp_path / "not_mounted"
    with pytest.raises(FileNotFoundError, match=f"{missing} is not visible on .*: backend=ray needs out_dir on a filesystem every node mounts"):
        _task(abs, (-1,), "a", str(tmp_path / "starts.jsonl"), None, str(missing))


def test_ray_refuses_what_could_never_start(local_ray):
    with pytest.raises(GraphError, match=r"task 'gpu' needs 1 GPU\(s\) \(ray.num_gpus_per_task\); the Ray cluster has 0"):
        run_graph([Task("gpu", abs, (1,), num_gpus=1)], backend="ray")
    # fits the cluster but never gets a CPU (a placement group holds both): named after the timeout
    from ray.util.placement_group import placement_group, remove_placement_group

    hold = placement_group([{"CPU": 2}])
    ray.get(hold.ready(), timeout=60)
    try:
        t0 = time.monotonic()
        with pytest.raises(GraphError, match=r"no task started or finished for 3 s and none is running: \['stuck'\]"):
            run_graph([Task("stuck", abs, (1,))], backend="ray", options=GraphOptions(poll_s=1, start_timeout_s=3))
        assert time.monotonic() - t0 < 30
    finally:
        remove_placement_group(hold)
