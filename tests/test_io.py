"""Atomic writes: the content lands, no temporary is left, a failing writer changes nothing."""

import json
import os
import stat

import pytest
import torch

from semi_torchrl.utils.io import (
    atomic_write,
    atomic_write_with,
    ensure_free_space,
    fsync_tree,
    write_json_atomic,
)


def names(d):
    return sorted(p.name for p in d.iterdir())


def test_atomic_write_bytes_and_text(tmp_path):
    p = atomic_write(tmp_path / "sub" / "a.bin", b"\x00\x01")  # parents are created
    assert p.read_bytes() == b"\x00\x01"
    atomic_write(p, "ünïcode\n")  # replaces, UTF-8, newline kept as is
    assert p.read_bytes() == "ünïcode\n".encode()
    assert names(p.parent) == ["a.bin"]
    with pytest.raises(TypeError):
        atomic_write(tmp_path / "x", 3)
    assert not (tmp_path / "x").exists()


def test_permissions_follow_the_umask_like_open(tmp_path):
    atomic_write(tmp_path / "a", "x")
    (tmp_path / "b").write_text("x")
    assert stat.S_IMODE(os.stat(tmp_path / "a").st_mode) == stat.S_IMODE(os.stat(tmp_path / "b").st_mode)


def test_writer_callback_failure_leaves_old_file_intact(tmp_path):
    p = tmp_path / "ckpt.pt"
    atomic_write_with(p, lambda f: torch.save({"w": torch.ones(3)}, f))
    assert torch.equal(torch.load(p, weights_only=True)["w"], torch.ones(3))

    def half_then_crash(f):
        f.write(b"partial garbage")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write_with(p, half_then_crash)
    assert torch.equal(torch.load(p, weights_only=True)["w"], torch.ones(3))  # old file intact
    assert names(tmp_path) == ["ckpt.pt"]  # no temporary left
    with pytest.raises(KeyboardInterrupt):  # an interrupt too
        atomic_write_with(tmp_path / "new.txt", lambda f: (_ for _ in ()).throw(KeyboardInterrupt), binary=False)
    assert names(tmp_path) == ["ckpt.pt"]


def test_write_json_atomic_is_strict_and_leaves_nothing_on_error(tmp_path):
    p = write_json_atomic(tmp_path / "m.json", {"a": [1, 2]})
    assert json.loads(p.read_text()) == {"a": [1, 2]} and p.read_text().endswith("\n")
    with pytest.raises(ValueError):
        write_json_atomic(p, {"a": float("nan")})  # strict JSON: other readers reject NaN
    assert json.loads(p.read_text()) == {"a": [1, 2]}
    assert names(tmp_path) == ["m.json"]


def test_fsync_tree_visits_nested_files(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    (tmp_path / "a" / "b" / "x.memmap").write_bytes(b"1")
    (tmp_path / "y").write_bytes(b"2")
    fsync_tree(tmp_path)  # no error on files and directories alike


def test_diagnosis_results_carry_command_and_machine_and_keep_the_old_file_on_failure(tmp_path):
    import json

    from semi_torchrl.utils.results import run_meta, write_results

    meta = run_meta("benchmarks/x.py", config={"a": 1})
    assert meta["command"].startswith("python benchmarks/x.py") and "CPUs" in meta["machine"]
    # the ISA decides the floats (docs/DESIGN.md, "Reproducibility")
    assert "torch CPU kernels" in meta["machine"]
    write_results(tmp_path, "x", {"meta": meta, "n": 1}, ["# x", "| a |"])
    assert json.loads((tmp_path / "x.json").read_text())["n"] == 1
    assert (tmp_path / "x.md").read_text() == "# x\n| a |\n"
    with pytest.raises(TypeError):  # a payload JSON cannot encode: the old results stay
        write_results(tmp_path, "x", {"n": object()}, ["new"])
    assert json.loads((tmp_path / "x.json").read_text())["n"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json", "x.md"]


def test_ensure_free_space_names_the_need_and_walks_up_to_an_existing_dir(tmp_path, disk_free):
    import errno

    seen = disk_free(100 << 20)
    ensure_free_space(tmp_path / "not" / "yet", 30 << 20, what="x")  # 30 + 64 MiB margin <= 100
    assert seen == [tmp_path]  # the nearest existing parent is probed
    with pytest.raises(OSError, match=r"no space left for the latents: it needs 40.0 MiB") as e:
        ensure_free_space(tmp_path, 40 << 20, what="the latents")
    assert e.value.errno == errno.ENOSPC and "100.0 MiB are free" in str(e.value)
    ensure_free_space(tmp_path, 40 << 20, what="x", margin=0)
