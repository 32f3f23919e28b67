"""Damaged datasets never pass silently, and nothing that reads a dataset ever writes to it.

Each commit records the committed bytes and block hashes of every column file; a reader checks
them (``verify`` cheap / full / none). Every read attempt below is wrapped in a snapshot of the
whole dataset directory (names, sizes, bytes), before and after: a read leaves it as it was,
whether it succeeds or fails.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from semi_torchrl import data as ds
from semi_torchrl.data import storage
from semi_torchrl.data.sequences import frames_view
from semi_torchrl.pipeline.training import open_dataset
from semi_torchrl.utils import hashing
from semi_torchrl.utils.config import ConfigError

CFG = {"towns": ["central"], "frames": 60, "seed": 0, "noise": 0.0, "env_options": {}}
EP_LEN = 20
BLOCK = 4096  # small blocks, so a 60-frame dataset has many (pixels: 45) and a cheap check samples 16


def episode(e: int, n: int = EP_LEN) -> TensorDict:
    """``n`` synthetic frames of episode ``e`` with every key of the format (and expert_state)."""
    g = torch.Generator().manual_seed(e)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[-1] = True
    cols = {
        "pixels": torch.randint(0, 256, (n, 3, 32, 32), dtype=torch.uint8, generator=g),
        "speed": torch.rand(n, 1, generator=g), "action": torch.rand(n, 3, generator=g),
        "episode": torch.full((n,), e), "step": torch.arange(n), "done": done,
        "terminated": torch.zeros(n, 1, dtype=torch.bool), "truncated": done.clone(),
        "collision": torch.zeros(n, 1, dtype=torch.bool), "route_heading_error": torch.rand(n, 1, generator=g),
        "route_lateral_offset": torch.rand(n, 1, generator=g), "town": torch.zeros(n, dtype=torch.long),
        "expert_state": torch.rand(n, 9, generator=g),
    }  # fmt: skip
    return TensorDict(cols, [n])


@pytest.fixture
def dataset(tmp_path, monkeypatch) -> Path:
    """A committed 60-frame dataset (3 episodes, the last after a writer reopen) in 4 kB blocks."""
    monkeypatch.setattr(storage, "BLOCK_BYTES", BLOCK)
    path = tmp_path / "dataset"
    w = ds.DatasetWriter(path, CFG, max_episode_len=EP_LEN)
    for e in range(2):
        w.commit_episode(episode(e), episode_seed=e)
    ds.DatasetWriter(path, CFG, max_episode_len=EP_LEN).commit_episode(episode(2), episode_seed=2)
    return path


def snapshot(root: Path) -> dict[str, tuple[int, str]]:
    """Every entry under ``root``: its size and the hash of its bytes (directories: marked)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        out[rel] = (-1, "dir") if p.is_dir() else (p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def read_changes_nothing(root: Path, read, *, raises: type[Exception] | None = None, match: str = ""):
    """Run ``read()`` (expecting ``raises`` matching ``match``), check the directory is unchanged;
    return the result or the one-line error message."""
    before = snapshot(root)
    try:
        if raises is None:
            return read()
        with pytest.raises(raises, match=match) as err:
            read()
        msg = str(err.value)
        assert "\n" not in msg, msg
        return msg
    finally:
        assert snapshot(root) == before, "a read changed the dataset directory"


def column(path: Path, key: str) -> Path:
    return path / ds.STORAGE_DIR / f"{key}.memmap"


def write_at(file: Path, offset: int, data: bytes) -> None:
    with open(file, "r+b") as f:
        f.seek(offset)
        f.write(data)


def record(path: Path, key: str) -> dict:
    return ds.read_metadata(path)["integrity"]["columns"][f"{key}.memmap"]


def test_commits_record_hashes_that_equal_hashing_everything_again(dataset):
    meta = ds.read_metadata(dataset)
    integ = meta["integrity"]
    assert integ["algorithm"] == hashing.ALGORITHM and integ["block_bytes"] == BLOCK
    assert sorted(integ["columns"]) == sorted(f"{k}.memmap" for k in (*ds.FRAME_KEYS, "expert_state"))
    for name, rec in integ["columns"].items():  # incremental hashing (3 commits, a reopen) = from scratch
        assert rec == hashing.file_record(dataset / ds.STORAGE_DIR / name, rec["bytes"], BLOCK), name
    assert record(dataset, "pixels")["bytes"] == 60 * 3 * 32 * 32 and len(record(dataset, "pixels")["blocks"]) == 45
    for verify in ("cheap", "full", "none"):
        rb, info = read_changes_nothing(dataset, lambda v=verify: ds.load_dataset(dataset, verify=v))
        f = frames_view(rb)
        assert len(rb) == info.frames == 60
        assert torch.equal(f["pixels"], torch.cat([episode(e)["pixels"] for e in range(3)]))
    with pytest.raises(ValueError, match="verify must be one of 'cheap', 'full', 'none', got 'quick'"):
        ds.load_dataset(dataset, verify="quick")


def test_a_read_never_writes_the_files_even_through_the_tensors(dataset):
    def read_and_scribble():
        rb, _ = ds.load_dataset(dataset)
        f = frames_view(rb)
        f["pixels"][0].fill_(7)  # copy-on-write mapping: the process sees it, the file does not
        f["action"][:5] = float("nan")
        assert int(f["pixels"][0, 0, 0, 0]) == 7

    read_changes_nothing(dataset, read_and_scribble)
    ds.load_dataset(dataset, verify="full")  # still what the commits recorded


def test_a_truncated_pixels_file_is_one_line_and_is_not_re_extended(dataset):
    file = column(dataset, "pixels")
    os.truncate(file, 60 * 3072 // 2)  # cut to half of the committed frames
    pattern = (r"dataset .*dataset: storage/pixels.memmap is truncated: 92.2 kB, the committed 60 frames "
               r"need 184.3 kB: restore the file or re-run the stage that wrote it, e\.g\. collect \(delete ")
    for verify in ("none", "cheap", "full"):
        read_changes_nothing(dataset, lambda v=verify: ds.load_dataset(dataset, verify=v),
                             raises=ds.DamagedDatasetError, match=pattern)
    read_changes_nothing(dataset, lambda: ds.summarize(dataset), raises=ds.DamagedDatasetError, match=pattern)
    read_changes_nothing(dataset, lambda: open_dataset(dataset), raises=ds.DamagedDatasetError,  # exit code 4
                         match="dataset_dir: " + pattern)
    # the writer refuses too, before its writable open would extend the file with zeros
    read_changes_nothing(dataset, lambda: ds.DatasetWriter(dataset, CFG, max_episode_len=EP_LEN),
                         raises=ds.DamagedDatasetError, match=pattern)
    assert file.stat().st_size == 60 * 3072 // 2


def test_random_bytes_in_a_sampled_block_fail_the_cheap_check(dataset):
    n = len(record(dataset, "pixels")["blocks"])
    sampled = hashing.sample_blocks(n)
    assert len(sampled) == 16 and sampled[0] == 0 and sampled[-1] == n - 1
    b = sampled[7]
    write_at(column(dataset, "pixels"), b * BLOCK + 100, os.urandom(2000))
    msg = read_changes_nothing(dataset, lambda: ds.load_dataset(dataset), raises=ds.DamagedDatasetError,
                               match=rf"storage/pixels.memmap is damaged \(block {b + 1} of {n}, bytes "
                                     rf"{b * BLOCK}-{(b + 1) * BLOCK - 1}, differs from its hash at commit\): restore")
    assert msg.startswith(f"dataset {dataset}: ")


def test_only_the_full_check_catches_a_block_the_sample_skips(dataset):
    n = len(record(dataset, "pixels")["blocks"])
    skipped = next(b for b in range(n) if b not in hashing.sample_blocks(n))
    write_at(column(dataset, "pixels"), skipped * BLOCK + 5, b"\x00\x01\x02")
    read_changes_nothing(dataset, lambda: ds.load_dataset(dataset, verify="cheap"))  # not sampled: passes
    read_changes_nothing(dataset, lambda: ds.load_dataset(dataset, verify="full"), raises=ds.DamagedDatasetError,
                         match=rf"pixels.memmap is damaged \(block {skipped + 1} of {n}")
    # summarize verifies every block by default
    read_changes_nothing(dataset, lambda: ds.summarize(dataset), raises=ds.DamagedDatasetError,
                         match="pixels.memmap is damaged")
    assert "frames" in read_changes_nothing(dataset, lambda: ds.summarize(dataset, verify="cheap"))


def test_a_flipped_byte_in_each_column_file_is_caught_by_the_full_check(dataset):
    meta = ds.read_metadata(dataset)
    for name, rec in meta["integrity"]["columns"].items():
        file = dataset / ds.STORAGE_DIR / name
        at = rec["bytes"] * 2 // 3  # inside the committed rows
        old = file.read_bytes()[at]
        write_at(file, at, bytes([old ^ 0x10]))
        read_changes_nothing(dataset, lambda: ds.load_dataset(dataset, verify="full"),
                             raises=ds.DamagedDatasetError, match=rf"storage/{name} is damaged \(block ")
        write_at(file, at, bytes([old]))
    # the storage layout file and a missing column too
    layout = dataset / ds.STORAGE_DIR / "meta.json"
    good = layout.read_bytes()
    layout.write_bytes(good.replace(b'"shape":[79,1]', b'"shape":[79,2]', 1))
    read_changes_nothing(dataset, lambda: ds.load_dataset(dataset, verify="none"), raises=ds.DamagedDatasetError,
                         match=r"storage/meta.json is damaged \(it differs from its hash at commit\)")
    layout.write_bytes(good)
    column(dataset, "town").rename(dataset / "town.bak")
    read_changes_nothing(dataset, lambda: ds.load_dataset(dataset), raises=ds.DamagedDatasetError,
                         match="storage/town.memmap is missing: restore the file")
    (dataset / "town.bak").rename(column(dataset, "town"))
    ds.load_dataset(dataset, verify="full")  # all restored: clean again


def test_nan_in_action_is_named_before_training_and_reported_by_summarize(tmp_path):
    path = tmp_path / "d"
    w = ds.DatasetWriter(path, CFG, max_episode_len=EP_LEN)
    bad = episode(1)
    bad["action"][[3, 4, 11]] = torch.tensor([float("nan"), float("inf"), float("nan")])
    for e, rows in enumerate((episode(0), bad)):  # the recorder wrote them: the hashes agree
        w.commit_episode(rows, episode_seed=e)
    rb, _ = read_changes_nothing(path, lambda: ds.load_dataset(path, verify="full"))
    frames = frames_view(rb)
    assert list(ds.nonfinite_frames(frames)) == ["action"]
    assert ds.nonfinite_frames(frames)["action"].tolist() == [23, 24, 31]
    with pytest.raises(ds.DamagedDatasetError, match=r"^dataset x: NaN or inf in the column action at 3 frames "
                                                      r"\(first 23, 24, 31\): the recording or its file "
                                                      r"\(storage/action.memmap\) is damaged; re-collect the "
                                                      r"dataset \(delete x\)$"):
        ds.check_finite_columns(frames, path="x")
    ds.check_finite_columns(frames, ["speed", "expert_state"])  # the other columns are finite
    read_changes_nothing(path, lambda: open_dataset(path), raises=ds.DamagedDatasetError,
                         match=r"dataset_dir: dataset .*d: NaN or inf in the column action at 3 frames")
    assert issubclass(ds.DamagedDatasetError, ConfigError)  # run_recipe prints it as one line
    s = read_changes_nothing(path, lambda: ds.summarize(path))
    assert s["unusable_frames"] == {"frames": 3, "columns": {"action": {"frames": 3, "first": [23, 24, 31]}}}
    for name, h in s["action_histograms"].items():  # the 37 usable frames, none silently dropped
        assert sum(h["counts"]) + h["outside"] == 37, name
    assert "UNUSABLE: 3 frames left out of the means and histograms" in ds.format_summary(s)
    assert all(map(lambda x: x == x, (s["mean_speed"], s["mean_abs_lateral_offset"])))  # no NaN mean


def test_nan_bytes_written_into_action_after_commit_fail_the_check(dataset):
    write_at(column(dataset, "action"), 12 * 10, b"\xff" * 400)  # 100 float32 NaNs from frame 10 on
    read_changes_nothing(dataset, lambda: ds.load_dataset(dataset), raises=ds.DamagedDatasetError,
                         match=r"storage/action.memmap is damaged \(block 1 of 1")
    rb, _ = ds.load_dataset(dataset, verify="none")  # looked at anyway: the data check names the frames
    with pytest.raises(ValueError, match=r"column action at 34 frames \(first 10, 11, 12, 13, 14, \.\.\.\)"):
        ds.check_finite_columns(frames_view(rb), path=dataset)


def test_a_dataset_without_hashes_loads_with_one_warning_and_gains_them_at_its_next_commit(tmp_path):
    path = tmp_path / "old"
    w = ds.DatasetWriter(path, {**CFG, "frames": 80}, max_episode_len=EP_LEN)
    for e in range(2):
        w.commit_episode(episode(e), episode_seed=e)
    meta = ds.read_metadata(path)
    del meta["integrity"]  # as the writer before hashes left it
    (path / ds.METADATA_FILE).write_text(json.dumps(meta))
    storage._UNVERIFIABLE_WARNED.discard(str(path.resolve()))
    with pytest.warns(UserWarning, match=r"old was written before content hashes were recorded: it cannot be "
                                         r"verified"):
        rb, info = read_changes_nothing(path, lambda: ds.load_dataset(path, verify="full"))
    assert len(rb) == info.frames == 40
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process, not at every read
        ds.load_dataset(path)
    os.truncate(column(path, "speed"), 10)  # sizes are still checked
    read_changes_nothing(path, lambda: ds.load_dataset(path), raises=ds.DamagedDatasetError,
                         match="speed.memmap is truncated: 10 bytes, the committed 40 frames need 160 bytes")
    os.truncate(column(path, "speed"), 0)
    write_at(column(path, "speed"), 0, episode(0)["speed"].numpy().tobytes() + episode(1)["speed"].numpy().tobytes())
    info = ds.DatasetWriter(path, {**CFG, "frames": 80}, max_episode_len=EP_LEN).commit_episode(episode(2), episode_seed=2)
    rec = info.metadata["integrity"]["columns"]["pixels.memmap"]
    assert rec == hashing.file_record(column(path, "pixels"), 60 * 3072, storage.BLOCK_BYTES)
    ds.load_dataset(path, verify="full")


def test_an_empty_dataset_loads_and_nothing_is_created(tmp_path):
    path = tmp_path / "empty"
    ds.DatasetWriter(path, CFG, max_episode_len=EP_LEN)  # opened, nothing committed: no storage yet
    rb, info = read_changes_nothing(path, lambda: ds.load_dataset(path, verify="full"))
    assert len(rb) == info.frames == 0 and not (path / ds.STORAGE_DIR).exists()
    assert read_changes_nothing(path, lambda: ds.summarize(path))["frames"] == 0
