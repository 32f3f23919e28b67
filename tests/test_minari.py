"""Minari export and import (``semi_torchrl.data.minari_io``, ``recipes/export.py``): the export
as Minari and TorchRL read it, the round trip, refused spaces and bad arguments."""

import importlib.util
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from semi_torchrl.data.minari_io import (
    META_KEY,
    action_space,
    export_minari,
    load_minari,
    observation_space,
)
from semi_torchrl.data.sequences import frames_view
from semi_torchrl.data.storage import FRAME_KEYS, DatasetWriter, load_dataset, read_metadata

minari = pytest.importorskip("minari")
ROOT = Path(__file__).resolve().parents[1]
LENGTHS = (5, 3, 6)  # three episodes: truncated, ended by a collision, truncated
BEV = 8
ID = "semi/tiny-v0"


def _episode(ep: int, n: int, crash: bool, g: torch.Generator) -> TensorDict:
    end = torch.zeros(n, 1, dtype=torch.bool)
    end[-1] = True
    none = torch.zeros_like(end)
    return TensorDict({
        "pixels": torch.randint(0, 256, (n, 3, BEV, BEV), dtype=torch.uint8, generator=g),
        "speed": 10 * torch.rand(n, 1, generator=g), "action": torch.rand(n, 3, generator=g),
        "episode": torch.full((n,), ep), "step": torch.arange(n), "done": end,
        "terminated": end if crash else none, "truncated": none if crash else end, "collision": end if crash else none,
        "route_heading_error": torch.randn(n, 1, generator=g), "route_lateral_offset": torch.randn(n, 1, generator=g),
        "town": torch.full((n,), ep % 2), "expert_state": torch.randn(n, 9, generator=g)}, [n])


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    """A hand-made 3-episode, 8-px dataset in two towns, and the Minari root (the env var)."""
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    cfg = {"towns": ["central", "grid"], "frames": sum(LENGTHS), "seed": 3, "noise": 0.1, "episode_len": 6,
           "env_options": {"bev_size": BEV}, "perturb": {"prob": 0.05}}
    writer = DatasetWriter(tmp_path / "src", cfg, max_episode_len=max(LENGTHS))
    g = torch.Generator().manual_seed(0)
    for e, n in enumerate(LENGTHS):
        writer.commit_episode(_episode(e, n, crash=e == 1, g=g), episode_seed=100 + e)
    return tmp_path / "src", root


def _frames(path) -> TensorDict:
    return frames_view(load_dataset(path)[0]).to_tensordict()


def test_export_is_a_minari_dataset_with_frames_spaces_and_metadata(tiny):
    src, root = tiny
    path = export_minari(src, root, dataset_id=ID)
    assert path == root / ID and (path / "data" / "main_data.hdf5").is_file()
    ds = minari.load_dataset(ID)
    assert (ds.total_episodes, ds.total_steps) == (len(LENGTHS), sum(LENGTHS))
    assert ds.observation_space == observation_space(BEV) and ds.action_space == action_space()
    f, eps = _frames(src), list(ds.iterate_episodes())
    starts = np.cumsum((0, *LENGTHS))
    for e, ep in enumerate(eps):
        a, b = starts[e], starts[e + 1]
        np.testing.assert_array_equal(ep.observations["pixels"][:-1], f["pixels"][a:b].numpy())
        np.testing.assert_array_equal(ep.observations["pixels"][-1], f["pixels"][b - 1].numpy())  # repeated
        np.testing.assert_array_equal(ep.actions, f["action"][a:b].numpy())
        np.testing.assert_array_equal(ep.terminations, f["terminated"][a:b, 0].numpy())
        assert ep.truncations[-1] != ep.terminations[-1] and not ep.truncations[:-1].any()
        assert ep.infos["town"].tolist() == [e % 2] * (b - a + 1) and ep.infos["collision"][-1] == (e == 1)
    meta = ds.storage.metadata
    record = meta[META_KEY]
    assert record["towns"] == ["central", "grid"] and record["seed"] == 3 and record["noise"] == 0.1
    assert record["perturb"] == {"prob": 0.05} and "DART noise std 0.1" in record["expert"]
    assert meta["algorithm_name"] == record["expert"] and "central, grid" in meta["description"]
    assert [m["seed"] for m in ds.storage.get_episode_metadata(range(3))] == [100, 101, 102]


def test_the_env_var_is_restored_and_an_existing_id_is_refused(tiny, tmp_path):
    src, root = tiny
    other = tmp_path / "other"
    export_minari(src, other, dataset_id=ID)  # an explicit root, not the env var's
    assert os.environ["MINARI_DATASETS_PATH"] == str(root) and not (root / ID).exists()
    before = (other / ID / "data" / "metadata.json").read_bytes()
    with pytest.raises(ValueError, match=r"^Minari dataset 'semi/tiny-v0' already exists in .*other; choose another "
                                         r"dataset_id or pass overwrite=true$"):
        export_minari(src, other, dataset_id=ID)
    assert (other / ID / "data" / "metadata.json").read_bytes() == before
    export_minari(src, other, dataset_id=ID, overwrite=True, author="me")
    assert minari.MinariDataset(other / ID / "data").storage.metadata["author"] == {"me"}
    assert sorted(p.name for p in other.iterdir()) == ["semi"]  # no temporary folder left behind


def _torchrl(root_tmp):
    from torchrl.data.datasets import MinariExperienceReplay

    return MinariExperienceReplay(ID, batch_size=4, root=root_tmp, load_from_local_minari=True)


def _assert_torchrl_matches(td: TensorDict, f: TensorDict) -> None:
    ends = f["done"].reshape(-1)
    assert torch.equal(td["observation", "pixels"], f["pixels"]) and torch.equal(td["action"], f["action"])
    assert torch.equal(td["next", "done"].reshape(-1), ends)
    assert torch.equal(td["episode"], torch.repeat_interleave(torch.arange(len(LENGTHS)), torch.tensor(LENGTHS)))
    inner = ~ends[:-1]  # within an episode the next observation is the next frame
    assert torch.equal(td["next", "observation", "pixels"][:-1][inner], f["pixels"][1:][inner])
    assert torch.equal(td["next", "info", "collision"], f["collision"].reshape(-1))


def test_torchrl_reads_the_export_layout(tiny, tmp_path):
    src, _ = tiny
    export_minari(src, dataset_id=ID)  # the env var's root: where TorchRL looks
    rb = _torchrl(tmp_path / "torchrl")
    td = rb.storage[:]
    assert len(rb) == sum(LENGTHS) and td["observation", "pixels"].shape == (sum(LENGTHS), 3, BEV, BEV)
    assert td["observation", "pixels"].dtype == torch.uint8 and td["action"].shape == (sum(LENGTHS), 3)
    assert set(td["observation"].keys()) == set(observation_space(BEV).spaces)
    assert tuple(rb.metadata["observation_space"]["pixels"].shape) == (3, BEV, BEV)


def test_torchrl_reads_the_same_frames_actions_and_episode_ends(tiny, tmp_path, monkeypatch):
    """TorchRL's own conversion (its key names, next-observation shift, done flags) on our export:
    with its last step keeping the data it filled in (see the next test)."""
    src, _ = tiny
    export_minari(src, dataset_id=ID)
    monkeypatch.setattr(TensorDict, "memmap_like", lambda self, prefix=None, **kw: self.memmap(prefix))
    _assert_torchrl_matches(_torchrl(tmp_path / "torchrl").storage[:], _frames(src))


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "torchrl 0.14.1 MinariExperienceReplay(load_from_local_minari=True) fills an in-memory "
    "TensorDict, then returns td_data.memmap_like(root): a contentless copy, all zeros"))
def test_torchrl_as_installed_reads_the_same_frames(tiny, tmp_path):
    src, _ = tiny
    export_minari(src, dataset_id=ID)
    _assert_torchrl_matches(_torchrl(tmp_path / "torchrl").storage[:], _frames(src))


def test_round_trip_export_import_gives_the_same_dataset(tiny, tmp_path):
    src, root = tiny
    export_minari(src, dataset_id=ID)
    rb, info = load_minari(ID, tmp_path / "back")
    a, b = _frames(src), frames_view(rb)
    assert set(a.keys()) == set(b.keys()) == {*FRAME_KEYS, "expert_state"}
    for k in a.keys():
        assert torch.equal(a[k], b[k]), k
    ma, mb = read_metadata(src), read_metadata(tmp_path / "back")
    assert (mb["towns"], mb["seed"], mb["episode_seeds"], mb["complete"]) == (ma["towns"], 3, [100, 101, 102], True)
    assert {k: v for k, v in mb["config"].items() if k != "imported"} == ma["config"]
    assert mb["config"]["imported"]["dataset_id"] == ID and info.frames == sum(LENGTHS)
    from semi_torchrl.pipeline.training import open_dataset

    open_dataset(tmp_path / "back")  # what train_vqvae and train_policy check before training
    load_minari(root / ID, tmp_path / "by_path")  # a dataset folder instead of an id
    assert torch.equal(_frames(tmp_path / "by_path")["pixels"], a["pixels"])


def _foreign(dataset_id: str, obs_space, act_space, obs: dict, n: int = 4):
    from minari.data_collector import EpisodeBuffer

    buf = EpisodeBuffer(id=0, observations=obs, actions=np.stack([act_space.sample() for _ in range(n)]),
                        rewards=np.zeros(n), terminations=np.zeros(n, bool), truncations=np.eye(n, dtype=bool)[-1])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(dataset_id, [buf], observation_space=obs_space, action_space=act_space,
                                           jpeg_encoding=False)


def test_another_layout_is_refused_naming_the_key_and_a_matching_one_imports(tiny, tmp_path):
    from gymnasium import spaces

    n, px = 4, spaces.Box(0, 255, (BEV, BEV, 3), np.uint8)
    speed = spaces.Box(0.0, 40.0, (1,), np.float32)
    _foreign("other/hwc-v0", spaces.Dict({"pixels": px, "speed": speed}), action_space(),
             {"pixels": np.zeros((n + 1, BEV, BEV, 3), np.uint8), "speed": np.zeros((n + 1, 1), np.float32)})
    with pytest.raises(ValueError, match=r"^observation 'pixels': expected Box\(0, 255, shape=\(3, H, H\), dtype=uint8\) "
                                         r"\(the BEV, channels first\), got Box\(shape=\(8, 8, 3\), dtype=uint8\)$"):
        load_minari("other/hwc-v0", tmp_path / "x")
    good = observation_space(BEV, expert_state=False)
    _foreign("other/discrete-v0", good, spaces.Discrete(5),
             {k: np.zeros((n + 1, *s.shape), s.dtype) for k, s in good.spaces.items()})
    with pytest.raises(ValueError, match=r"^action space: expected Box\(low \[0.0, 0.0, -1.0\], .*got Discrete$"):
        load_minari("other/discrete-v0", tmp_path / "x")
    assert not (tmp_path / "x").exists()
    # only the required keys, plus one that is not the project's: imported with defaults, a warning
    extra = spaces.Dict({"pixels": good["pixels"], "speed": speed, "lidar": spaces.Box(0, 1, (2,), np.float32)})
    _foreign("other/plain-v0", extra, action_space(),
             {k: np.ones((n + 1, *s.shape), s.dtype) for k, s in extra.spaces.items()})
    with pytest.warns(UserWarning, match=r"observation keys \['lidar'\] are not the project's"):
        rb, info = load_minari("other/plain-v0", tmp_path / "plain")
    f = frames_view(rb)
    assert info.towns == ("unknown",) and info.frames == n and f["step"].tolist() == list(range(n))
    assert not f["collision"].any() and f["done"].reshape(-1).tolist() == [False] * (n - 1) + [True]


def test_bad_arguments_are_one_line_errors(tiny, tmp_path):
    src, root = tiny
    cases = [
        (lambda: export_minari(src, dataset_id="tiny"), r"dataset_id='tiny' is not a Minari id: write "
                                                        r"\(namespace/\)name-v<version>, e\.g\. semi/central-expert-v0"),
        (lambda: export_minari(tmp_path / "nope", dataset_id=ID), r"nope is not a semi-torchrl dataset"),
        (lambda: export_minari(src, dataset_id=ID, verify="some"), r"verify must be one of"),
        (lambda: load_minari("semi/absent-v0", tmp_path / "o"), r"no Minari dataset 'semi/absent-v0' in .*minari"),
        (lambda: load_minari(src, tmp_path / "o"), r"src is not a Minari dataset folder: it holds no data/metadata\.json"),
    ]
    for call, msg in cases:
        with pytest.raises(ValueError, match=msg) as err:
            call()
        assert "\n" not in str(err.value)
    export_minari(src, dataset_id=ID)
    with pytest.raises(ValueError, match=r"^out_dir .*src exists; refusing to write into it \(overwrite=true"):
        load_minari(ID, src)
    assert _frames(src)["pixels"].shape[0] == sum(LENGTHS)  # untouched


def _recipe():
    spec = importlib.util.spec_from_file_location("recipe_export", ROOT / "recipes" / "export.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_export_recipe_both_directions_and_its_errors(tiny, tmp_path, capsys):
    from semi_torchrl.utils.config import run_recipe

    src, root = tiny
    main = _recipe().main
    out = main([f"dataset_dir={src}", f"dataset_id={ID}", f"root={tmp_path / 'r'}"])
    assert out["path"] == str(tmp_path / "r" / ID)
    back = main(["direction=import", f"dataset_id={ID}", f"root={tmp_path / 'r'}", f"out_dir={tmp_path / 'back'}"])
    assert back["frames"] == sum(LENGTHS) and back["towns"] == ["central", "grid"]
    assert torch.equal(_frames(tmp_path / "back")["action"], _frames(src)["action"])
    capsys.readouterr()
    for argv, line in [
        (["direction=sideways", f"dataset_id={ID}"], "error: direction=sideways: unknown; allowed: export, import"),
        ([f"dataset_id={ID}"], "error: dataset_dir is required: add dataset_dir=... to the command line"),
        (["direction=import", f"dataset_id={ID}"], "error: out_dir is required: add out_dir=... to the command line"),
        ([f"dataset_dir={src}", f"dataset_id={ID}", f"root={tmp_path / 'r'}"],
         f"error: Minari dataset '{ID}' already exists in {tmp_path / 'r'}; choose another dataset_id or pass "
         "overwrite=true"),
    ]:
        with pytest.raises(SystemExit) as exc:
            run_recipe(main, argv)
        err = capsys.readouterr().err.strip()
        assert exc.value.code == 2 and err == line, err
