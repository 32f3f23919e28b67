"""Stages: markers make finished stages reusable, configs must match, failures leave no marker."""

import json

import pytest

from semi_torchrl.utils.config import ConfigError
from semi_torchrl.utils.stages import StageConfigError, Stages, write_json_atomic


def log(tmp_path):
    return [json.loads(x) for x in (tmp_path / "stages.jsonl").read_text().splitlines()]


def test_finished_stage_is_reused_without_running(tmp_path):
    calls = []

    def work():
        calls.append(1)
        return {"answer": 42, "path": str(tmp_path / "x")}

    s = Stages(tmp_path, echo=False)
    assert s.run("a", work, config={"k": 1, "nested": {"x": [1, 2]}}) == {"answer": 42, "path": str(tmp_path / "x")}
    again = Stages(tmp_path, echo=False)
    assert again.run("a", work, config={"k": 1, "nested": {"x": (1, 2)}})["answer"] == 42  # tuple == list
    assert calls == [1]
    assert [(e["stage"], e["status"]) for e in log(tmp_path)] == [("a", "started"), ("a", "done"), ("a", "reused")]
    marker = json.loads((tmp_path / "stages" / "a.json").read_text())
    assert marker["config"] == {"k": 1, "nested": {"x": [1, 2]}} and marker["wall_s"] >= 0
    assert "| a | reused | 0.0 |" in again.timing_table()


def test_other_config_is_refused_with_the_differing_keys(tmp_path):
    s = Stages(tmp_path, echo=False)
    s.run("train", lambda: 1, config={"lr": 1e-4, "steps": 10, "net": {"w": 8}})
    with pytest.raises(StageConfigError, match=r"net\.w: 8 -> 16; steps: 10 -> 20") as e:
        s.run("train", lambda: 2, config={"lr": 1e-4, "steps": 20, "net": {"w": 16}})
    assert isinstance(e.value, ConfigError) and "delete" in str(e.value)
    assert s.check("other", {"a": 1}) is None  # unfinished: nothing to compare


def test_failed_or_interrupted_stage_runs_again(tmp_path):
    s = Stages(tmp_path, echo=False)

    def boom():
        raise RuntimeError("disk full")

    def interrupt():
        raise KeyboardInterrupt

    with pytest.raises(RuntimeError):
        s.run("a", boom, config={})
    with pytest.raises(KeyboardInterrupt):
        s.run("b", interrupt, config={})
    assert not (tmp_path / "stages").exists()  # no marker for an unfinished stage
    assert s.run("a", lambda: "ok", config={}) == "ok"
    statuses = [(e["stage"], e["status"]) for e in log(tmp_path) if e["status"] != "started"]
    assert statuses == [("a", "failed"), ("b", "interrupted"), ("a", "done")]
    assert "disk full" in log(tmp_path)[1]["error"]


def test_write_json_atomic_leaves_no_temporary(tmp_path):
    p = write_json_atomic(tmp_path / "d" / "m.json", {"a": [1, 2]})
    assert json.loads(p.read_text()) == {"a": [1, 2]}
    assert [x.name for x in p.parent.iterdir()] == ["m.json"]
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "n.json", {"a": float("nan")})  # strict JSON
    assert not (tmp_path / "n.json").exists()
