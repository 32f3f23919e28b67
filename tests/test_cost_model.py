"""table2's dry run (semi_torchrl/pipeline/cost_model.py): list scheduling on hand-made graphs,
the graph of a composed preset, estimates scaled from a hand-made results file, and that
``dry_run=true`` runs and writes nothing."""

import json
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from semi_torchrl.pipeline import cost_model as cm

ROOT = Path(__file__).resolve().parents[1]


def _task(name: str, seconds: float, *deps: str) -> cm.Task:
    return cm.Task(name, "clean", "policy", None, None, f"clean/{name}/policy", deps, seconds=seconds)


def test_list_schedule_known_example():
    # A(3) -> C(2) -> D(1) <- B(2): critical path A-C-D = 6, total 8
    tasks = [_task("A", 3), _task("B", 2), _task("C", 2, "A"), _task("D", 1, "B", "C")]
    assert cm.critical_path(tasks) == 6
    assert cm.schedule(tasks, 1)[0] == 8
    span, start = cm.schedule(tasks, 2)
    assert span == 6 and start == {"A": 0, "B": 0, "C": 3, "D": 5}
    assert cm.schedule(tasks, 32)[0] == 6  # no more workers beat the critical path


def test_list_schedule_takes_the_longest_path_first():
    # graph order would start S1, S2 first and leave the long chain L1 -> L2 for later (makespan 7)
    tasks = [_task("S1", 2), _task("S2", 2), _task("L1", 1), _task("L2", 4, "L1")]
    span, start = cm.schedule(tasks, 2)
    assert start["L1"] == 0 and span == 5  # = max(critical path 5, total 9 / 2)


@pytest.mark.parametrize("tasks, match", [
    ([_task("A", 1, "B"), _task("B", 1, "A")], "cycle"),
    ([_task("A", 1, "nope")], "unknown dependencies"),
    ([_task("A", 1), _task("A", 2)], "duplicate"),
])
def test_bad_graphs_are_refused(tasks, match):
    with pytest.raises(ValueError, match=match):
        cm.schedule(tasks, 2)


def test_bad_worker_count_is_refused():
    with pytest.raises(ValueError, match="workers must be an int >= 1, got 0"):
        cm.schedule([_task("A", 1)], 0)


def _table2():
    import importlib.util

    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("table2", ROOT / "benchmarks" / "table2.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def table2():
    return _table2()


def _compose(table2, *argv: str):
    from semi_torchrl.pipeline.recipe_configs import Table2Config
    from semi_torchrl.utils.config import compose_config

    return compose_config(table2.CONFIGS, "table2", ["--config-name", "smoke", *argv], default="reduced",
                          schema=Table2Config)


def test_graph_of_dagger_rounds_and_per_seed_data(table2):
    cfg = _compose(table2, "data_per_seed=true", "job.dagger.rounds=2", "job.dagger.select=drive",
                   "methods=[cnn,semi]", "suites=[clean]")
    tasks = cm.build_graph(cfg, {"clean": table2._rows_of(cfg, "clean")})
    by = {t.name: t for t in tasks}
    assert by["clean/data_s1/vqvae"].deps == ("clean/data_s1/collect",)
    assert by["clean/semi_s1/policy"].deps == ("clean/data_s1/encode",)
    assert by["clean/cnn_s1/policy"].deps == ("clean/data_s1/collect",)  # a pixel method needs no VQ-VAE
    assert by["clean/semi_s0/dagger2"].deps == ("clean/semi_s0/dagger1",)
    assert set(by["clean/semi_s0/select"].deps) == {f"clean/semi_s0/{s}" for s in ("policy", "dagger1", "dagger2")}
    assert by["clean/semi_s0/evaluate"].deps == ("clean/semi_s0/select",)
    assert {"clean/baseline_expert", "clean/baseline_zero", "clean/baseline_stop"} <= set(by)
    assert "clean/collect" not in by  # every seed collects its own


def _results_file(path: Path, cfg, seconds: dict[str, float]) -> None:
    config = OmegaConf.to_container(cfg, resolve=True)
    path.write_text(json.dumps({"meta": {"config": config, "stage_seconds": seconds, "machine": "test box"}}))


def test_dry_run_prints_the_graph_and_runs_nothing(table2, tmp_path, capsys):
    res, out = tmp_path / "results", tmp_path / "runs"
    res.mkdir()
    argv = ["suites=[clean]", "methods=[semi]", f"results={res}", f"out_dir={out}"]
    measured = _compose(table2, *argv)
    _results_file(res / "table2_smoke.json", measured, {"clean/shared/collect": 12.0, "clean/semi/policy": 6.0})
    double = _compose(table2, *argv, "job.collect.frames=600", "job.policy.train.steps=20", "preset=other")
    _results_file(res / "table2_other.json", double, {"clean/shared/vqvae": 40.0, "clean/semi/evaluate": 8.0})
    before = sorted(p.name for p in res.iterdir())

    payload = table2.main(["--config-name", "smoke", *argv, "dry_run=true", "dry_run_workers=[1,4]",
                           "job.vqvae.train.steps=40"])
    printed = capsys.readouterr().out
    assert not out.exists() and sorted(p.name for p in res.iterdir()) == before
    assert "clean/semi_s1/policy" in printed and "| 4 |" in printed
    tasks = {t["name"]: t for t in payload["tasks"]}
    assert tasks["clean/collect"]["seconds"] == 12.0 and tasks["clean/collect"]["source"].startswith("measured")
    assert tasks["clean/semi_s0/policy"]["seconds"] == 3.0  # the file's 6 s are its 2 seeds' sum
    # vqvae steps 40 against the file's 20: twice its 40 s, named by the file it came from
    assert tasks["clean/vqvae"]["seconds"] == pytest.approx(80.0)
    assert "estimated ×2 from" in tasks["clean/vqvae"]["source"] and "table2_other.json" in tasks["clean/vqvae"]["source"]
    assert tasks["clean/semi_s0/report"]["seconds"] is None  # no file measured a report
    assert [r["workers"] for r in payload["schedule"]] == [1, 4]
    assert all(r["gpu"] == cm.NO_GPU for r in payload["schedule"])
    total = sum(t["seconds"] or 0 for t in payload["tasks"])
    assert payload["schedule"][0]["wall_s"] == pytest.approx(total, abs=0.1)

    stem = tmp_path / "cost" / "table2_smoke_cost"
    stem.parent.mkdir()
    table2.main(["--config-name", "smoke", *argv, "dry_run=true", f"dry_run_out={stem}"])
    assert json.loads(stem.with_suffix(".json").read_text())["meta"]["preset"] == "smoke"
    assert stem.with_suffix(".md").read_text().startswith("# Cost of table2's smoke preset")
    with pytest.raises(ValueError, match="dry_run_workers"):  # the key's range (pipeline/ranges.py)
        table2.main(["--config-name", "smoke", *argv, "dry_run=true", "dry_run_workers=[0]"])
