"""Run directories that move and stage outputs that are verified before a reuse.

Stage markers hold run-relative paths, so a copied run resumes from its own files; a finished
stage whose output files are missing or damaged is redone (with every finished stage after it),
never reported as reused."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from wandb_files import SMOKE_LOGGER, offline_env

from semi_torchrl.trainers.checkpoint import verify_checkpoint
from semi_torchrl.utils import stages as stages_mod
from semi_torchrl.utils.config import DamagedFileError
from semi_torchrl.utils.stages import Stages

ROOT = Path(__file__).resolve().parents[1]
# as tests/test_recipes.py runs the main job: the kernels its golden smoke run was recorded with
AVX2_KERNELS = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}


def log(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "stages.jsonl").read_text().splitlines()]


def statuses(run: Path, since: int = 0) -> list[tuple[str, str]]:
    return [(e["stage"], e["status"]) for e in log(run)[since:] if e["status"] != "started"]


def writer(run: Path, rel: str, data: bytes, calls: list[str]):
    def fn() -> dict:
        calls.append(rel)
        p = run / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
        return {"file": str(p), "outside": "/not/in/the/run", "n": 3}
    return fn


def test_markers_hold_run_relative_paths_and_a_copy_reads_its_own(tmp_path):
    run, calls = tmp_path / "x", []
    res = Stages(run, echo=False).run("a", writer(run, "a/out.bin", b"abc", calls), config={})
    assert res["file"] == str(run / "a" / "out.bin")
    marker = json.loads((run / "stages" / "a.json").read_text())
    assert marker["result"] == {"file": "a/out.bin", "outside": "/not/in/the/run", "n": 3}
    assert marker["paths"] == [["file"]] and marker["files"]["a/out.bin"]["size"] == 3
    copy = tmp_path / "y"
    shutil.copytree(run, copy, symlinks=True)
    again = Stages(copy, echo=False)
    assert again.run("a", writer(copy, "a/out.bin", b"abc", calls), config={})["file"] == str(copy / "a" / "out.bin")
    assert calls == ["a/out.bin"]  # reused in the copy
    assert again.results()["a"]["file"] == str(copy / "a" / "out.bin")


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete"])
def test_a_damaged_output_redoes_its_stage_and_the_later_ones(tmp_path, damage, capsys):
    run, calls = tmp_path / "x", []
    s = Stages(run, echo=False)
    s.run("a", writer(run, "a/out.bin", b"first", calls), config={})
    s.run("b", writer(run, "b/out.bin", b"second", calls), config={})
    s.run("c", writer(run, "c/out.bin", b"third", calls), config={})
    p = run / "b" / "out.bin"
    if damage == "truncate":
        p.write_bytes(b"sec")
    elif damage == "flip":
        p.write_bytes(b"secOnd")
    else:
        p.unlink()
    before = len(log(run))
    again = Stages(run)
    for name, data in (("a", b"first"), ("b", b"second"), ("c", b"third")):
        again.run(name, writer(run, f"{name}/out.bin", data, calls), config={})
    assert statuses(run, before) == [("a", "reused"), ("b", "redo"), ("b", "done"), ("c", "redo"), ("c", "done")]
    out = capsys.readouterr().out
    why = {"truncate": "b/out.bin damaged (size 3 B, 6 B when the stage finished)",
           "flip": "b/out.bin damaged (sha256 differs from when the stage finished)",
           "delete": "b/out.bin missing"}[damage]
    assert f"[stage] b: redo: {why}" in out and "[stage] c: redo: b was redone before it" in out
    assert calls[-2:] == ["b/out.bin", "c/out.bin"] and p.read_bytes() == b"second"
    # the old outputs are set aside, never resumed from
    assert (run / "stages" / "replaced" / "c" / "c" / "out.bin").read_bytes() == b"third"
    if damage != "delete":
        assert (run / "stages" / "replaced" / "b" / "b" / "out.bin").exists()
    final = Stages(run, echo=False)  # and the next invocation reuses all three
    for name in "abc":
        final.run(name, lambda: pytest.fail("reused stages do not run"), config={})


def test_an_output_an_earlier_stage_owns_is_not_set_aside(tmp_path):
    """A retrained candidate names its round's dataset: redoing it must not move that away."""
    run, calls = tmp_path / "x", []
    s = Stages(run, echo=False)
    s.run("round", writer(run, "round/data.bin", b"data", calls), config={})

    def candidate() -> dict:
        (run / "cand").mkdir(exist_ok=True)
        (run / "cand" / "ck.pt").write_bytes(b"weights")
        return {"checkpoint": str(run / "cand" / "ck.pt"), "dataset_dir": str(run / "round" / "data.bin")}

    s.run("cand", candidate, config={})
    (run / "cand" / "ck.pt").write_bytes(b"weigh")
    again = Stages(run, echo=False)
    again.run("round", writer(run, "round/data.bin", b"data", calls), config={})
    again.run("cand", candidate, config={})
    assert (run / "round" / "data.bin").read_bytes() == b"data"
    assert statuses(run)[-3:] == [("round", "reused"), ("cand", "redo"), ("cand", "done")]


def test_a_directory_output_is_also_checked_by_its_own_reader(tmp_path, monkeypatch):
    """A dataset's memmaps are checked by size only here; its reader's own check (registered by
    the pipeline: the commits' block hashes) finds the rest, and a damaged one redoes the stage."""
    broken: list[Path] = []

    def check(d: Path) -> None:
        if broken:
            raise DamagedFileError(f"dataset {d}: storage/x.memmap differs from its commit")

    monkeypatch.setitem(stages_mod._DIR_CHECKS, "meta.fake", check)
    run, calls = tmp_path / "x", []

    def collect() -> dict:
        calls.append(1)
        (run / "data").mkdir(parents=True, exist_ok=True)
        (run / "data" / "meta.fake").write_text("{}")
        return {"dataset_dir": str(run / "data")}

    Stages(run, echo=False).run("collect", collect, config={})
    Stages(run, echo=False).run("collect", collect, config={})
    broken.append(run / "data")
    Stages(run, echo=False).run("collect", collect, config={})
    assert len(calls) == 2 and statuses(run)[-2][1] == "redo"
    assert "storage/x.memmap differs from its commit" in log(run)[-3]["reason"]


def test_outputs_deleted_on_purpose_are_forgotten_not_redone(tmp_path):
    """table2 prunes a finished run's DAgger round data: a re-run still reuses the round."""
    run, calls = tmp_path / "x", []
    Stages(run, echo=False).run("dagger1", writer(run, "dagger1/dataset/rows.bin", b"rows", calls), config={})
    Stages(run, echo=False).forget_outputs([run / "dagger1" / "dataset"])
    shutil.rmtree(run / "dagger1" / "dataset")
    Stages(run, echo=False).run("dagger1", lambda: pytest.fail("reused"), config={})
    assert statuses(run)[-1] == ("dagger1", "reused")


def test_an_older_marker_with_absolute_paths_is_read_as_recorded(tmp_path):
    run = tmp_path / "x"
    (run / "stages").mkdir(parents=True)
    (run / "p.pt").write_bytes(b"w")
    (run / "stages" / "policy.json").write_text(json.dumps(
        {"stage": "policy", "config": {}, "result": {"checkpoint": str(run / "p.pt")}, "wall_s": 1.0}))
    res = Stages(run, echo=False).run("policy", lambda: pytest.fail("reused"), config={})
    assert res == {"checkpoint": str(run / "p.pt")}
    marker = json.loads((run / "stages" / "policy.json").read_text())  # upgraded on that reuse
    assert marker["format"] == 2 and marker["result"] == {"checkpoint": "p.pt"} and "p.pt" in marker["files"]
    assert marker["wall_s"] == 1.0


# ------------------------------------------------------------------ the main job, copied
def run_main_job(out: Path) -> subprocess.CompletedProcess:
    """The smoke main job in ``out`` with the session's logger (conftest.py): wandb offline, its
    settings and cache beside ``out``; the copy's stage logs hold the original's wandb runs."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", **AVX2_KERNELS, **offline_env(out.parent / "wandb_home")}
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "semi_bc.py"), "--config-name", "smoke",
                           f"out_dir={out}", *SMOKE_LOGGER], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=900)


def tree_digest(root: Path) -> dict[str, str]:
    """The run's own files. Links are left out: wandb's ``debug-core.log`` links to the wandb
    service's log outside the run (its cache dir), which every later wandb run appends to."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


@pytest.fixture(scope="module")
def copied(tmp_path_factory, smoke_run):
    """The session's smoke main job (conftest.py), copied with ``cp -a``, and the copy re-run."""
    orig, copy = smoke_run[0], tmp_path_factory.mktemp("moves") / "copy"
    subprocess.run(["cp", "-a", str(orig), str(copy)], check=True)
    digest = tree_digest(orig)
    before = len(log(copy))
    again = run_main_job(copy)
    assert again.returncode == 0, again.stderr[-3000:]
    return orig, copy, digest, before, again


@pytest.mark.slow
def test_a_copied_run_reuses_its_own_stages_and_reports_its_own_path(copied):
    orig, copy, digest, before, again = copied
    new = statuses(copy, before)
    assert new and all(status == "reused" for _, status in new), new
    assert f"Report: {copy / 'report' / 'report.md'}" in again.stdout
    assert str(orig) not in again.stdout
    for marker in (copy / "stages").glob("*.json"):
        assert str(orig) not in marker.read_text(), marker
    assert tree_digest(orig) == digest


@pytest.mark.slow
def test_a_damaged_final_policy_in_the_copy_is_redone_there(copied):
    orig, copy, digest, _, _ = copied
    stages = Stages(copy, echo=False)
    final = stages.result("select")["chosen"]  # the evaluated policy's stage (smoke: dagger.select=drive)
    ckpt = Path(stages.result(final)["checkpoint"])
    assert ckpt.is_relative_to(copy)
    with open(ckpt, "r+b") as f:
        f.truncate(ckpt.stat().st_size // 2)
    before = len(log(copy))
    r = run_main_job(copy)
    assert r.returncode == 0, r.stderr[-3000:]
    new = statuses(copy, before)
    names = [n for n, _ in new]
    order = [n for i, n in enumerate(names) if n not in names[:i]]
    first = order.index(final)
    assert all(new[names.index(n)][1] == "reused" for n in order[:first]), new
    for n in order[first:]:  # the damaged stage and every one after it: redone, then done
        assert [s for m, s in new if m == n] == ["redo", "done"], new
    assert f"[stage] {final}: redo: {ckpt.relative_to(copy).as_posix()} damaged" in r.stdout
    assert f"Report: {copy / 'report' / 'report.md'}" in r.stdout
    assert tree_digest(orig) == digest  # the original run is untouched
    assert stages.result(final)["checkpoint"] == str(ckpt)
    assert verify_checkpoint(ckpt, "policy")  # retrained in the copy, with a sidecar that matches
