"""benchmarks/table2_reuse.py: a preset that changes only its tests starts from another
preset's finished runs; nothing of the source is written, the big files are shared."""

import hashlib
import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import table2_reuse  # noqa: E402


def _marker(run: Path, stage: str, config: dict, files: list[str]) -> None:
    (run / "stages").mkdir(parents=True, exist_ok=True)
    (run / "stages" / f"{stage}.json").write_text(json.dumps(
        {"format": 2, "stage": stage, "config": config, "result": {"path": files[0] if files else None},
         "files": {f: {"bytes": 1} for f in files}}))


def _source(root: Path) -> Path:
    src = root / "runs" / "old"
    data, run = src / "confounded" / "data_s0", src / "confounded" / "sw_s0"
    _marker(data, "collect", {"dataset_dir": str((data / "dataset").resolve())}, [])
    (data / "dataset").mkdir()
    (data / "dataset" / "obs.memmap").write_bytes(os.urandom(table2_reuse.LINK_BYTES))
    (data / "stages.jsonl").write_text(json.dumps({"stage": "collect", "status": "done"}) + "\n")
    for stage, files in (("policy", ["policy/policy_sw.pt"]), ("evaluate", ["eval/routes.jsonl"]),
                         ("report", ["report/report.md"])):
        _marker(run, stage, {"dataset_dir": str((data / "dataset").resolve())}, files)
        (run / files[0]).parent.mkdir(parents=True, exist_ok=True)
        (run / files[0]).write_bytes(os.urandom(table2_reuse.LINK_BYTES if stage == "policy" else 10))
    (run / "stages.jsonl").write_text("".join(json.dumps({"stage": s, "status": "done"}) + "\n"
                                              for s in ("policy", "evaluate", "report")))
    (src / "confounded" / "baselines.jsonl").write_text("{}\n")
    return src


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_the_copy_keeps_training_drops_the_tests_and_leaves_the_source_as_it_was(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    src = _source(tmp_path)
    before = _digests(src)
    dst = tmp_path / "runs" / "new"
    table2_reuse.main([f"src={src.relative_to(tmp_path)}", f"dst={dst.relative_to(tmp_path)}"])
    run = dst / "confounded" / "sw_s0"
    assert sorted(p.stem for p in (run / "stages").glob("*.json")) == ["policy"]
    assert not (run / "eval" / "routes.jsonl").exists() and not (run / "report" / "report.md").exists()
    assert (run / "policy" / "policy_sw.pt").stat().st_ino == (src / "confounded" / "sw_s0" / "policy" / "policy_sw.pt").stat().st_ino
    assert (run / "stages.jsonl").stat().st_ino != (src / "confounded" / "sw_s0" / "stages.jsonl").stat().st_ino
    policy = json.loads((run / "stages" / "policy.json").read_text())
    assert policy["config"]["dataset_dir"] == str((dst / "confounded" / "data_s0" / "dataset").resolve())
    collect = json.loads((dst / "confounded" / "data_s0" / "stages" / "collect.json").read_text())
    assert collect["config"]["dataset_dir"].startswith(str(dst.resolve()))
    assert not (dst / "confounded" / "baselines.jsonl").exists()  # the reference rows follow the tests
    assert _digests(src) == before
    (run / "stages" / "evaluate.json").write_text("{}")  # dst's own work since the copy
    (src / "confounded" / "cnn_s0").mkdir()
    (src / "confounded" / "cnn_s0" / "stages").mkdir()  # a row that finished later in src
    before = _digests(src)
    assert table2_reuse.main([f"src={src}", f"dst={dst}"]) == [dst / "confounded" / "cnn_s0"]
    assert (run / "stages" / "evaluate.json").read_text() == "{}"  # a run already there is kept
    with pytest.raises(SystemExit, match="src has no suite 'clean'; it has confounded"):
        table2_reuse.main([f"src={src}", f"dst={tmp_path / 'other'}", "suites=clean"])
    assert _digests(src) == before
