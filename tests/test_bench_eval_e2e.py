"""benchmarks/bench_eval_e2e.py at a tiny size, and the recipe's early forkserver start."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_eval_e2e  # noqa: E402


def _recipe():
    spec = importlib.util.spec_from_file_location("bench_e2e_evaluate_recipe", ROOT / "recipes" / "evaluate.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_the_recipes_early_forkserver_is_the_one_the_pool_would_start():
    """Why: the recipe starts the forkserver before it can import evaluation.workers, from its
    own copy of the preload and the one-thread environment; a copy that drifted would give the
    workers other imports or an OpenBLAS thread pool per worker (workers.py's docstring)."""
    from semi_torchrl.evaluation import workers

    rec = _recipe()
    assert rec.FORKSERVER_PRELOAD == workers._PRELOAD
    assert rec.ONE_THREAD_ENV == workers._ONE_THREAD_ENV


@pytest.mark.parametrize(("argv", "pool"), [
    (["parallel=true"], True), (["parallel=True", "num_workers=2"], True), (["++parallel=true"], True),
    (["parallel=false", "num_workers=2"], False), (["parallel=true", "num_workers=1"], False),
    (["parallel=true", "backend=ray"], False), (["parallel=true", "parallel=false"], False), ([], False),
])
def test_the_recipe_reads_a_pool_request_off_the_command_line(argv, pool):
    assert _recipe().wants_worker_pool(argv) is pool


def test_phases_cut_the_wall_time_at_the_stamps_and_sum_to_it():
    stamps = {"start": 1.0, "imports": 5.0, "drive_start": 5.5, "workers_ready": 6.0, "drive_end": 20.0,
              "report": 21.0, "end": 21.5}
    ph = bench_eval_e2e.phases(0.9, 22.0, stamps)
    assert list(ph) == list(bench_eval_e2e.PHASES)
    assert ph["startup"] == pytest.approx(0.5) and ph["rollout"] == pytest.approx(14.0)
    assert ph["report"] == pytest.approx(1.5) and ph["exit"] == pytest.approx(0.5)
    assert sum(ph.values()) == pytest.approx(22.0 - 0.9)
    serial = bench_eval_e2e.phases(0.9, 22.0, {k: v for k, v in stamps.items() if k != "workers_ready"})
    assert serial["startup"] == 0.0 and serial["rollout"] == pytest.approx(14.5)


def test_tiny_run_writes_both_files_and_both_variants_drive_the_same_routes(tmp_path):
    """Why: the benchmark's claim is a ratio of two runs of the same evaluation; both variants'
    routes.jsonl must hold the same results (finishing order aside)."""
    out, keep = tmp_path / "results", tmp_path / "runs"
    bench_eval_e2e.main(["routes=2", "max_steps=10", "repeats=1", "warmup=false", f"out={out}", f"keep={keep}"])
    data = json.loads((out / "bench_eval_e2e.json").read_text())
    assert data["routes_identical"] and data["routes_per_run"] == 2
    assert set(data["median"]) == {"1 worker", "2 workers", "2 interpreters"} and data["ratio"] > 0
    assert data["ceiling_ratio"] > 0 and len(data["pair_ratios"]) == 1
    assert set(data["imports_by_package"]) >= {"torch", "other", "total"}
    assert data["meta"]["command"].startswith("python benchmarks/bench_eval_e2e.py")
    assert "parallel" not in data["meta"]["timed_command"] and "num_routes=2" in data["meta"]["timed_command"]
    md = (out / "bench_eval_e2e.md").read_text()
    assert "end to end" in md and "| 2 workers |" in md
    one, two = (sorted((keep / f"{v}_0" / "routes.jsonl").read_text().splitlines()) for v in ("1_worker", "2_workers"))
    assert one == two and len(one) == 2
    parts = [(keep / f"2_interpreters_0_part{j}" / "routes.jsonl").read_text().splitlines() for j in (0, 1)]
    assert [len(p) for p in parts] == [1, 1] and sorted(parts[0] + parts[1]) == one  # route 0, then route 1
    stamps = json.loads((keep / "2_workers_0.timings.json").read_text())  # the recipe's own
    assert stamps["start"] < stamps["forkserver_started"] < stamps["imports"] < stamps["workers_ready"]
    assert "forkserver_started" not in json.loads((keep / "1_worker_0.timings.json").read_text())
    for run in data["runs"].values():
        assert set(run[0]["phases_s"]) == set(bench_eval_e2e.PHASES)
        assert sum(run[0]["phases_s"].values()) == pytest.approx(run[0]["wall_s"], abs=1e-6)


def test_bad_sizes_are_one_line_errors():
    from semi_torchrl.utils.config import ConfigError

    with pytest.raises(ConfigError, match=r"repeats=0 is out of range: allowed >= 1"):
        bench_eval_e2e.main(["repeats=0"])
    with pytest.raises(ConfigError, match=r"workers=1 is out of range"):
        bench_eval_e2e.main(["workers=1"])
