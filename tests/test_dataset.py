"""Demonstration datasets: content, nothing lost on interruption, determinism, undersampling."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from semi_torchrl import data as ds
from semi_torchrl.data import storage
from semi_torchrl.data.dart import Perturbation, _CollectAction
from semi_torchrl.data.sequences import frames_view, sequence_indices
from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.towns import EVAL_SEED_BASE, is_eval_seed

OPTS = {"bev_size": 32, "max_steps": 8}  # the env's options for an 8-frame collection episode
COLLECT_OPTS = {"bev_size": 32}


def tiny(path, frames=30, seed=3, **kw):
    kw.setdefault("env_options", COLLECT_OPTS)
    kw.setdefault("episode_len", 8)
    kw.setdefault("frames_per_batch", 16)  # tiny episodes: poll often, step little past the end
    return ds.collect(path, frames=frames, seed=seed, progress=False, **kw)


def rows(path) -> TensorDict:
    rb, _ = ds.load_dataset(path)
    f = frames_view(rb)
    return f.select(*ds.FRAME_KEYS, *(k for k in ds.OPTIONAL_FRAME_KEYS if k in f.keys())).to_tensordict()


def assert_same(a, b):
    ta, tb = rows(a), rows(b)
    assert ta.shape == tb.shape and set(ta.keys()) == set(tb.keys())
    for k in ta.keys():
        assert torch.equal(ta[k], tb[k]), k
    ma, mb = ds.read_metadata(a), ds.read_metadata(b)
    for k in ("frames", "episodes", "episode_seeds", "complete"):
        assert ma[k] == mb[k], k


def test_round_trip_content_matches_a_direct_rollout(tmp_path):
    info = tiny(tmp_path / "d", frames=20)
    assert info.complete and info.frames >= 20 and info.episodes == 3  # 8-step episodes, never cut
    rb, info2 = ds.load_dataset(tmp_path / "d")
    assert len(rb) == info.frames == info2.frames
    f = frames_view(rb)
    assert f["pixels"].dtype == torch.uint8 and f["pixels"].shape[1:] == (3, 32, 32)
    assert f["episode"].dtype == torch.int64 and f["episode"].shape == (info.frames,)
    assert f["done"].shape == (info.frames, 1) and f["town"].dtype == torch.int64
    assert f["episode"].tolist() == sum([[e] * 8 for e in range(3)], [])
    assert f["step"].tolist() == list(range(8)) * 3
    done = f["done"].reshape(-1)
    assert done.tolist() == ([False] * 7 + [True]) * 3
    sequence_indices(f["episode"], f["step"])  # the layout the SEMI sequences need
    # Episode 1 replayed outside TorchRL with its recorded seed: same frames, same labels.
    meta = ds.read_metadata(tmp_path / "d")
    assert meta["episode_seeds"][1] == ds.episode_seed(3, 1)
    env = DrivingEnv("central", expert=True, **OPTS)
    obs, _ = env.reset(seed=meta["episode_seeds"][1])
    for t in range(8):
        row = f[8 + t]
        assert np.array_equal(row["pixels"].numpy(), obs["pixels"])
        assert np.array_equal(row["action"].numpy(), obs["expert_action"])
        assert np.array_equal(row["expert_state"].numpy(), obs["expert_state"])  # what it acted on
        assert row["speed"].item() == pytest.approx(float(obs["speed"][0]))
        obs, _, term, trunc, _ = env.step(obs["expert_action"])
        assert row["collision"].item() == bool(obs["collision"][0])
    assert trunc or term
    batch = rb.sample(5)
    assert batch.shape == (5,) and "action" in batch.keys()


def test_same_seed_same_bits_other_seed_differs(tmp_path):
    tiny(tmp_path / "a")
    tiny(tmp_path / "b")
    assert_same(tmp_path / "a", tmp_path / "b")
    tiny(tmp_path / "c", seed=4)
    assert not torch.equal(rows(tmp_path / "a")["pixels"], rows(tmp_path / "c")["pixels"][: rows(tmp_path / "a").shape[0]])


def test_resume_after_interruption_drops_half_written_episode(tmp_path):
    tiny(tmp_path / "full", frames=40)

    class Stop(Exception):
        pass

    def stop_after_two(info):
        if info.episodes == 2:
            raise Stop

    with pytest.raises(Stop):
        tiny(tmp_path / "cut", frames=40, on_episode=stop_after_two)
    meta = ds.read_metadata(tmp_path / "cut")
    assert (meta["episodes"], meta["frames"], meta["complete"]) == (2, 16, False)
    # A kill in the middle of the next write leaves rows past the committed count: garbage.
    data = TensorDict.load_memmap(tmp_path / "cut" / ds.STORAGE_DIR)
    data[16:21].apply_(lambda t: t.fill_(1))
    rb, info = ds.load_dataset(tmp_path / "cut")  # an interrupted dataset loads: whole episodes only
    assert len(rb) == 16 and not info.complete
    info = tiny(tmp_path / "cut", frames=40)
    assert info.complete
    assert_same(tmp_path / "full", tmp_path / "cut")
    # Rerunning a finished collection is a no-op.
    assert tiny(tmp_path / "cut", frames=40).frames == info.frames


def test_resume_refuses_changed_code(tmp_path, monkeypatch):
    def stop(info):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tiny(tmp_path / "d", on_episode=stop)
    monkeypatch.setattr(storage, "code_fingerprint", lambda: "0000")
    with pytest.raises(ValueError, match="different config of the code.*mix two experts"):
        tiny(tmp_path / "d")


_CHILD = """
import sys
from semi_torchrl.data import collect
collect(sys.argv[1], frames=240, seed=3, episode_len=8, env_options={"bev_size": 32}, progress=False,
        frames_per_batch=16)
"""


@pytest.mark.slow
def test_resume_after_sigkill_equals_uninterrupted_run(tmp_path):
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(cut)], env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                if json.loads((cut / ds.METADATA_FILE).read_text())["episodes"] >= 2:
                    break
            except (FileNotFoundError, json.JSONDecodeError, KeyError):
                pass
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    meta = ds.read_metadata(cut)
    assert 2 <= meta["episodes"] < 30 and not meta["complete"]  # killed mid-collection
    tiny(cut, frames=240)
    tiny(tmp_path / "full", frames=240)
    assert_same(tmp_path / "full", cut)


def test_refuses_different_config_and_foreign_dirs(tmp_path):
    tiny(tmp_path / "d")
    with pytest.raises(ValueError, match="different config.*seed"):
        tiny(tmp_path / "d", seed=5)
    with pytest.raises(ValueError, match="different config.*env_options"):
        tiny(tmp_path / "d", env_options={"bev_size": 64})
    with pytest.raises(ValueError, match="different config.*episode_len"):
        tiny(tmp_path / "d", episode_len=9)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a dataset"):
        tiny(tmp_path / "foreign")
    with pytest.raises(ValueError, match="'expert'"):
        tiny(tmp_path / "e", env_options={"expert": False})
    with pytest.raises(ValueError, match="'max_steps'.*episode_len"):  # one knob for the length
        tiny(tmp_path / "e", env_options={"bev_size": 32, "max_steps": 8})
    with pytest.raises(ValueError, match="episode_len must be"):
        tiny(tmp_path / "e", episode_len=0)


def test_bad_dataset_paths_fail_clearly(tmp_path):
    with pytest.raises(ValueError, match=r"missing is not a semi-torchrl dataset: it does not exist"):
        ds.load_dataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty is not a semi-torchrl dataset: it has no dataset.json"):
        ds.load_dataset(tmp_path / "empty")
    tiny(tmp_path / "d", frames=5)
    meta_file = tmp_path / "d" / ds.METADATA_FILE
    meta = json.loads(meta_file.read_text())
    meta_file.write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(ValueError, match=r"d was written with dataset format version 99.*reads version 1"):
        ds.load_dataset(tmp_path / "d")
    meta_file.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        ds.load_dataset(tmp_path / "d")


def test_eval_seeds_are_refused_and_never_derived(tmp_path):
    with pytest.raises(ValueError, match="reserved for evaluation"):
        tiny(tmp_path / "a", seed=EVAL_SEED_BASE)
    with pytest.raises(ValueError, match="reserved for evaluation"):  # worker 1's seed
        tiny(tmp_path / "b", seed=EVAL_SEED_BASE - 1, num_workers=2)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    seeds = [ds.episode_seed(s, e) for s in (0, 1, 7) for e in range(2000)]
    assert not any(is_eval_seed(s) for s in seeds)
    assert len(set(seeds)) == len(seeds)  # datasets of neighbouring seeds share no route


# ---------------------------------------------------------------- DatasetWriter, no env
WCFG = {"towns": ["central"], "frames": 10, "seed": 0, "noise": 0.0, "env_options": {}}


def episode_rows(episode: int, n: int) -> TensorDict:
    """``n`` synthetic frames of one episode, every key of the format."""
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[-1] = True
    cols = {
        "pixels": torch.full((n, 3, 4, 4), episode + 1, dtype=torch.uint8), "speed": torch.rand(n, 1),
        "action": torch.rand(n, 3), "episode": torch.full((n,), episode), "step": torch.arange(n),
        "done": done, "terminated": torch.zeros(n, 1, dtype=torch.bool), "truncated": done.clone(),
        "collision": torch.zeros(n, 1, dtype=torch.bool), "route_heading_error": torch.zeros(n, 1),
        "route_lateral_offset": torch.zeros(n, 1), "town": torch.zeros(n, dtype=torch.long),
    }  # fmt: skip
    return TensorDict(cols, [n])


def test_writer_opens_commits_and_loads(tmp_path):
    w = ds.DatasetWriter(tmp_path / "w", WCFG, max_episode_len=4, resume={"how": "test"})
    meta = ds.read_metadata(tmp_path / "w")
    assert (meta["frames"], meta["episodes"], meta["capacity"], meta["complete"]) == (0, 0, 13, False)
    assert meta["resume"] == {"next_episode": 0, "how": "test"} and meta["code"] == ds.code_fingerprint()
    eps = [episode_rows(0, 4), episode_rows(1, 3), episode_rows(2, 4)]
    for g, ep in enumerate(eps):
        info = w.commit_episode(ep, episode_seed=100 + g, num_workers=1)
    assert (info.frames, info.episodes, info.complete, w.next_episode) == (11, 3, True, 3)
    meta = ds.read_metadata(tmp_path / "w")
    assert meta["episode_seeds"] == [100, 101, 102] and meta["num_workers"] == 1
    rb, info2 = ds.load_dataset(tmp_path / "w")
    assert len(rb) == 11 == info2.frames
    f = frames_view(rb)
    assert torch.equal(f["pixels"], torch.cat([e["pixels"] for e in eps]))
    assert isinstance(f["pixels"], type(TensorDict.load_memmap(tmp_path / "w" / ds.STORAGE_DIR)["pixels"]))
    assert [x.name for x in (tmp_path / "w").iterdir() if x.name.endswith(".tmp")] == []
    with pytest.raises(ValueError, match="1..2 rows"):  # the capacity never cuts an episode
        w.commit_episode(episode_rows(3, 4), episode_seed=0)
    with pytest.raises(ValueError, match="keys"):
        ds.DatasetWriter(tmp_path / "x", WCFG, max_episode_len=4).commit_episode(
            episode_rows(0, 2).exclude("town"), episode_seed=0)


def test_writer_resume_truncates_uncommitted_rows(tmp_path):
    w = ds.DatasetWriter(tmp_path / "w", WCFG, max_episode_len=4)
    w.commit_episode(episode_rows(0, 4), episode_seed=7)
    # A crash in the middle of the next commit: rows written, metadata not replaced.
    data = TensorDict.load_memmap(tmp_path / "w" / ds.STORAGE_DIR)
    data[4:7].update_(episode_rows(1, 3))
    del data
    w = ds.DatasetWriter(tmp_path / "w", WCFG, max_episode_len=4)
    assert (w.frames, w.episodes, w.next_episode) == (4, 1, 1)
    raw = TensorDict.load_memmap(tmp_path / "w" / ds.STORAGE_DIR)
    assert not raw["pixels"][4:8].any() and raw["pixels"][:4].all()  # garbage zeroed, commit kept
    assert len(ds.load_dataset(tmp_path / "w")[0]) == 4
    w.set_next_episode(3)  # e.g. two teleop episodes discarded
    assert ds.read_metadata(tmp_path / "w")["resume"]["next_episode"] == 3
    info = w.commit_episode(episode_rows(1, 3), episode_seed=8, next_episode=4)
    assert (info.frames, info.episodes, info.metadata["resume"]["next_episode"]) == (7, 2, 4)


def test_a_full_disk_is_a_clear_error_before_the_memmap_write_and_keeps_the_commits(tmp_path, monkeypatch, disk_free):
    """A memmap write on a full disk would SIGBUS the process; the writer refuses first, names
    the episode and the space, and the episodes already committed stay loadable."""
    w = ds.DatasetWriter(tmp_path / "w", WCFG, max_episode_len=4)
    w.commit_episode(episode_rows(0, 4), episode_seed=7)
    disk_free(10 << 20)
    with pytest.raises(OSError, match=r"no space left for episode 1 \(3 frames\) of the dataset") as e:
        w.commit_episode(episode_rows(1, 3), episode_seed=8)
    assert e.value.errno == errno.ENOSPC and "10.0 MiB are free" in str(e.value)
    assert (ds.read_metadata(tmp_path / "w")["frames"], len(ds.load_dataset(tmp_path / "w")[0])) == (4, 4)
    monkeypatch.undo()  # space freed: the same writer goes on
    assert w.commit_episode(episode_rows(1, 3), episode_seed=8).frames == 7


def test_writer_refuses_other_config_code_and_foreign_dirs(tmp_path, monkeypatch):
    w = ds.DatasetWriter(tmp_path / "w", WCFG, max_episode_len=4)
    w.commit_episode(episode_rows(0, 4), episode_seed=7)
    with pytest.raises(ValueError, match=r"different config.*'seed': \(0, 1\)"):
        ds.DatasetWriter(tmp_path / "w", {**WCFG, "seed": 1}, max_episode_len=4)
    monkeypatch.setattr(storage, "code_fingerprint", lambda: "0000")
    with pytest.raises(ValueError, match="different config of the code.*mix two experts"):
        ds.DatasetWriter(tmp_path / "w", WCFG, max_episode_len=4)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a dataset"):
        ds.DatasetWriter(tmp_path / "foreign", WCFG, max_episode_len=4)
    with pytest.raises(ValueError, match="needs the keys"):
        ds.DatasetWriter(tmp_path / "y", {"towns": ["central"]}, max_episode_len=4)


def test_datasets_of_the_old_writer_load_unchanged(tmp_path):
    """The storage is the TensorDict memmap layout TorchRL's LazyMemmapStorage wrote before."""
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers.writers import RoundRobinWriter

    eps = [episode_rows(0, 4), episode_rows(1, 3)]
    w = ds.DatasetWriter(tmp_path / "new", WCFG, max_episode_len=4)
    for g, ep in enumerate(eps):
        w.commit_episode(ep, episode_seed=g)
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(13, scratch_dir=tmp_path / "old", existsok=True),
                                writer=RoundRobinWriter())  # as the old collect did
    for ep in eps:
        rb.extend(ep)
    new, old = tmp_path / "new" / ds.STORAGE_DIR, tmp_path / "old"
    assert sorted(p.name for p in new.iterdir()) == sorted(p.name for p in old.iterdir())
    for p in old.iterdir():
        assert p.read_bytes() == (new / p.name).read_bytes(), p.name


def synthetic_actions(n_rare=1000, n_abundant=9000, seed=0):
    g = torch.Generator().manual_seed(seed)
    ab = torch.stack([torch.rand(n_abundant, generator=g), torch.zeros(n_abundant),
                      (torch.rand(n_abundant, generator=g) - 0.5) * 0.19], -1)  # fmt: skip
    brake = torch.stack([torch.zeros(n_rare // 2), 0.2 + 0.8 * torch.rand(n_rare // 2, generator=g),
                         torch.zeros(n_rare // 2)], -1)  # fmt: skip
    steer = torch.stack([torch.rand(n_rare // 2, generator=g), torch.zeros(n_rare // 2),
                         torch.where(torch.rand(n_rare // 2, generator=g) < 0.5, -0.5, 0.5)], -1)  # fmt: skip
    a = torch.cat([ab, brake, steer])
    return a[torch.randperm(a.shape[0], generator=g)]


def test_undersampler_keeps_all_rare_and_hits_the_ratio():
    a = synthetic_actions()
    rare = ds.rare_mask(a)
    assert int(rare.sum()) == 1000
    assert ds.achieved_ratio(a) == pytest.approx(9.0)
    idx = ds.undersample_indices(a, generator=1)
    assert torch.equal(idx, idx.unique())  # sorted, no duplicates
    assert rare[idx].sum() == 1000  # every rare frame kept
    assert ds.achieved_ratio(a, idx) == pytest.approx(3.0, abs=0.01)
    assert ds.achieved_ratio(a, ds.undersample_indices(a, abundant_per_rare=1.5)) == pytest.approx(1.5, abs=0.01)
    assert torch.equal(idx, ds.undersample_indices(a, generator=1))  # reproducible
    assert not torch.equal(idx, ds.undersample_indices(a, generator=2))
    # Few abundant frames: all kept, the ratio is what the data allows.
    few = torch.cat([a[rare][:100], a[~rare][:50]])
    assert ds.undersample_indices(few).numel() == 150
    # Thresholds are configurable: nothing counts as rare above every value.
    with pytest.warns(UserWarning, match="no rare"):
        assert ds.undersample_indices(a, brake_threshold=2.0, steer_threshold=2.0).numel() == a.shape[0]


def test_undersampler_respects_candidates_and_accepts_frames():
    a = synthetic_actions()
    cand = torch.arange(0, a.shape[0], 2)
    idx = ds.undersample_indices(TensorDict(action=a, batch_size=[a.shape[0]]), candidates=cand)
    assert torch.isin(idx, cand).all()
    rare = ds.rare_mask(a)
    assert rare[idx].sum() == rare[cand].sum()
    assert ds.achieved_ratio(a, idx) == pytest.approx(3.0, abs=0.02)
    with pytest.raises(ValueError, match="candidates must lie"):
        ds.undersample_indices(a, candidates=torch.tensor([a.shape[0]]))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        ds.undersample_indices(a[:, :2])


def test_index_sampler_draws_only_kept_rows(tmp_path):
    tiny(tmp_path / "d", frames=20)
    keep = torch.tensor([1, 5, 17])
    rb, _ = ds.load_dataset(tmp_path / "d", sampler=ds.IndexSampler(keep), batch_size=64)
    batch = rb.sample()
    assert batch.shape == (64,) and torch.isin(batch["index"], keep).all()
    assert set(batch["index"].tolist()) == set(keep.tolist())
    assert torch.equal(batch["action"], frames_view(rb)["action"][batch["index"]])


def test_summary_and_contact_sheet(tmp_path):
    info = tiny(tmp_path / "d", frames=20)
    s = ds.summarize(tmp_path / "d")
    for key in ("frames", "episodes", "towns", "frames_per_town", "collision_frames", "collision_rate",
                "action_histograms", "rare", "mean_speed"):  # fmt: skip
        assert key in s, key
    assert s["frames"] == info.frames and sum(s["frames_per_town"].values()) == info.frames
    for name, h in s["action_histograms"].items():
        assert sum(h["counts"]) == info.frames, name
        assert len(h["edges"]) == len(h["counts"]) + 1
    assert s["rare"]["rare_frames"] == int(ds.rare_mask(rows(tmp_path / "d")["action"]).sum())
    assert "frames per town" in ds.format_summary(s)
    png = ds.contact_sheet(tmp_path / "d", tmp_path / "d" / "sheet.png", n=6, seed=1)
    import imageio.v3 as iio

    img = iio.imread(png)
    assert img.ndim == 3 and img.shape[0] > 100 and img.std() > 0


def test_dart_noise_changes_the_executed_action_not_the_label(tmp_path):
    pol = _CollectAction(0.3, 0, Perturbation())
    clean = torch.tensor([[0.5, 0.0, 0.0], [0.0, 1.0, -1.0]])
    ep, st = torch.tensor([[4], [4]]), torch.tensor([[0], [1]])
    noisy = pol(clean, ep, st)
    assert not torch.equal(noisy, clean)
    assert (noisy >= torch.tensor([0.0, 0.0, -1.0])).all() and (noisy <= 1).all()
    assert torch.equal(noisy, pol(clean, ep, st))  # a function of (seed, episode, step) only
    tiny(tmp_path / "clean", frames=8)
    tiny(tmp_path / "dart", frames=8, noise=0.3)
    tiny(tmp_path / "dart2", frames=8, noise=0.3)
    assert_same(tmp_path / "dart", tmp_path / "dart2")
    c, d = rows(tmp_path / "clean"), rows(tmp_path / "dart")
    assert torch.equal(c["pixels"][0], d["pixels"][0])  # same start ...
    assert not torch.equal(c["pixels"], d["pixels"])  # ... then the noise moves the car
    # The label is the expert's clean action for the state reached, replayed here.
    env = DrivingEnv("central", expert=True, **OPTS)
    obs, _ = env.reset(seed=ds.episode_seed(3, 0))
    for t in range(8):
        assert np.array_equal(d["action"][t].numpy(), obs["expert_action"])
        executed = _CollectAction(0.3, 3, Perturbation())(torch.as_tensor(obs["expert_action"])[None], torch.tensor([[0]]), torch.tensor([[t]]))
        obs, *_ = env.step(executed[0].numpy())


@pytest.mark.slow
def test_two_workers_give_the_one_worker_dataset(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tiny(tmp_path / "one", frames=40)
        n = torch.get_num_threads()
        torch.set_num_threads(2)
        try:
            tiny(tmp_path / "two", frames=40, num_workers=2)
            # TorchRL's multi-process collector lowers the parent's torch threads; the run's are kept
            assert torch.get_num_threads() == 2
        finally:
            torch.set_num_threads(n)
    assert_same(tmp_path / "one", tmp_path / "two")
    assert ds.read_metadata(tmp_path / "two")["num_workers"] == 2


def test_undersampler_balances_braking_on_its_own_when_asked():
    a = synthetic_actions()  # 500 braking, 500 steering, 9000 cruising frames
    brake = a[:, 1] > 0.1  # the default brake threshold
    base = ds.undersample_indices(a, generator=1)
    idx = ds.undersample_indices(a, generator=1, brake_abundant_per_rare=1.0)
    n_ab = int((~ds.rare_mask(a)[base]).sum())  # 3000 cruising frames kept either way
    assert int((~ds.rare_mask(a)[idx]).sum()) == n_ab
    assert torch.equal(idx.unique(), base)  # the same frames, the braking ones repeated
    n_brake = int(brake[idx].sum())
    assert n_brake == 6 * int(brake[base].sum()) and n_ab / n_brake <= 1.0  # ceil(3000 / 500) = 6
    assert int((brake[idx] == 0).sum()) == int((brake[base] == 0).sum())  # others once each
    with pytest.raises(ValueError, match="brake_abundant_per_rare must be a number > 0"):
        ds.undersample_indices(a, brake_abundant_per_rare=0)


_START_FAILS = """
import sys
import torchrl._utils
from semi_torchrl import data as ds

def start(self):
    raise RuntimeError("worker failed to start (test)")

torchrl._utils._ProcessNoWarnMixin.start = start
ds.collect(sys.argv[1], frames=30, seed=3, progress=False, env_options={"bev_size": 32}, episode_len=8,
           frames_per_batch=16, num_workers=2)  # raises, uncaught: the traceback lives to exit
"""


def test_a_worker_that_fails_to_start_is_reported_and_the_process_exits(tmp_path):
    # TorchRL 0.14 leaves a half-built collector's weight-sync schemes to a __del__ that hangs
    # at interpreter exit (a parent once waited 35 min); the process must exit with the error instead.
    try:
        proc = subprocess.run([sys.executable, "-c", _START_FAILS, str(tmp_path / "d")], capture_output=True,
                              text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    except subprocess.TimeoutExpired:
        pytest.fail("the process hung after a worker failed to start")
    assert proc.returncode == 1 and "worker failed to start (test)" in proc.stderr
