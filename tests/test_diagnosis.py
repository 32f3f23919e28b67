"""The diagnostic tools under benchmarks/diagnostics/: crash classes and the files
crash_diagnosis writes, vqvae_confusion and light_masking on a tiny run, and every tool's ``--help`` (usage and
keys, exit 0). pair_runs' statistics are tested in tests/test_paired.py."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "benchmarks" / "diagnostics"


def _module(name: str):
    """A diagnostics script loaded as a module (benchmarks/ is no package)."""
    spec = importlib.util.spec_from_file_location(f"diagnostics_{name}", TOOLS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # a dataclass looks its module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name, key", [("crash_diagnosis", "checkpoint = '???'"),
                                       ("pair_runs", "label_a = 'A'"), ("vqvae_confusion", "cls = 'route'"),
                                       ("light_masking", "mask_prob = 0.6")])
def test_every_tool_prints_its_usage_and_keys_on_help(name, key, capsys):
    with pytest.raises(SystemExit) as e:
        _module(name).main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "usage:" in out and key in out


def test_crash_classes_follow_the_other_cars_place_and_heading():
    mod = _module("crash_diagnosis")
    assert mod.classify(5.0, 0.3, 2.0) == "rear-end"
    assert mod.classify(-4.0, -0.5, 5.0) == "from behind"
    assert mod.classify(3.0, -2.6, 165.0) == "crossing"  # an oncoming car in a turn
    assert mod.classify(1.0, 2.5, 10.0) == "side-swipe"


class _RandomFrames:
    """A batch source of random 64x64 frames: enough to give a CNN policy a checkpoint."""

    def sample(self, batch_size):
        from tensordict import TensorDict

        g = torch.Generator().manual_seed(0)
        return TensorDict({"pixels": torch.randint(0, 255, (batch_size, 3, 64, 64), dtype=torch.uint8, generator=g),
                           "speed": torch.rand(batch_size, 1, generator=g),
                           "action": torch.rand(batch_size, 3, generator=g)}, batch_size=[batch_size])


def test_crash_diagnosis_drives_a_policy_and_writes_both_files(tmp_path):
    """A barely trained CNN policy on one short route: the route ends somehow, a crash carries
    its geometry and class, and both files say what ran."""
    from semi_torchrl.trainers import train_policy

    cfg = dict(method="cnn", steps=2, batch_size=2, ckpt_every=2, val_every=2,
               policy={"image_size": [64, 64], "channels": [4], "compressor": [8], "head_hidden": [4]})
    train_policy(_RandomFrames(), cfg, tmp_path / "p", progress=False, logger=None)
    mod = _module("crash_diagnosis")
    with pytest.raises(mod.ConfigError, match="checkpoint is required"):
        mod.main([])
    out = mod.main([f"checkpoint={tmp_path / 'p' / 'policy_cnn.pt'}", "method=cnn", "towns=[central]", "routes=1",
                    "max_steps=40", f"out={tmp_path}", "+env_options.confounded=true", "name=crash_confounded"])
    (row,) = out["rows"]
    assert row["outcome"] in ("crashed", "offroad", "blocked", "survived") and 0 < row["frames"] <= 40
    if row["outcome"] == "crashed":
        assert row["class"] in mod.CLASSES and {"forward", "lateral", "expert_max_brake"} <= set(row)
    data = json.loads((tmp_path / "crash_confounded.json").read_text())  # name= names the files
    assert data["summary"]["routes"] == 1 and sum(data["summary"]["outcomes"].values()) == 1
    assert data["meta"]["config"]["env_options"] == {"confounded": True}  # a confounded-suite policy's env
    assert "| crash class | crashes |" in (tmp_path / "crash_confounded.md").read_text()


def test_vqvae_confusion_and_light_masking_on_a_tiny_run(tmp_path):
    """A 3-episode 32x32 confounded dataset and a 4-step VQ-VAE laid out as a main job's out_dir:
    each input class's shares sum to 1, the route's recall splits into its boundary and inner
    parts, and an unknown class is refused naming the classes. Laid out as a per-seed table2
    suite, light_masking measures the light on its lit held-out frames."""
    from semi_torchrl.data import collect

    collect(tmp_path / "dataset", frames=100, seed=0, num_workers=1, progress=False, episode_len=40,
            env_options={"bev_size": 32, "confounded": True})
    spec = importlib.util.spec_from_file_location("recipe_train_vqvae", ROOT / "recipes" / "train_vqvae.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    vq = train.main([f"dataset_dir={tmp_path / 'dataset'}", f"out_dir={tmp_path / 'vq'}", "val_fraction=0.34",
                     "vqvae.model.hidden_channels=8", "vqvae.model.num_res_blocks=0", "vqvae.model.num_codes=16",
                     "vqvae.model.embedding_dim=4", "vqvae.train.steps=4", "vqvae.train.batch_size=8",
                     "vqvae.train.val_size=16", "progress=false", "logger=none"])
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(f"dataset_dir: {tmp_path / 'dataset'}\nvqvae_checkpoint: {vq['checkpoint']}\n"
                                     "data:\n  val_fraction: 0.34\n")
    mod = _module("vqvae_confusion")
    d = mod.main([f"run={run}", "frames=16", f"out={tmp_path}", "name=c"])
    assert d["frames"] == 16 and d["held_out"]
    for cls, shares in d["comes_back_as"].items():
        assert sum(shares.values()) == pytest.approx(1.0), cls
    b = d["route"]
    assert d["comes_back_as"]["route"]["route"] == pytest.approx(
        b["boundary_share"] * b["recall_boundary"] + (1 - b["boundary_share"]) * b["recall_inner"])
    assert json.loads((tmp_path / "c.json").read_text())["route"] == b
    assert "| route |" in (tmp_path / "c.md").read_text()
    with pytest.raises(SystemExit, match="cls='car' is not a class"):
        mod.main([f"run={run}", "cls=car", f"out={tmp_path}"])
    suite = tmp_path / "suite" / "data_s3"  # table2's data_per_seed layout
    suite.mkdir(parents=True)
    (suite / "dataset").symlink_to(tmp_path / "dataset")
    (suite / "vqvae").symlink_to(Path(vq["checkpoint"]).parent)
    (suite / "stages").mkdir()
    (suite / "stages" / "encode.json").write_text("{}")  # its data stages finished
    (suite.parent / "data_s4").mkdir()  # a seed still collecting: skipped and named
    light = _module("light_masking")
    got = light.main([f"suite={suite.parent}", "frames=8", f"out={tmp_path}", "name=light"])
    assert list(got) == ["s3"] and "Skipped (their data stages have not finished): data_s4" in (
        tmp_path / "light.md").read_text()
    got = got["s3"]
    assert 0 < got["lit_frames"] <= 8 and 0.0 <= got["recall"] <= 1.0
    assert 0.0 <= got["removal_semantic_all"] <= got["removal_semantic"] <= 1.0
    assert got["strength"]["light_follows_previous_label"] == 1.0  # the light shows the label of t-1
    assert "| s3 |" in (tmp_path / "light.md").read_text()
    with pytest.raises(SystemExit, match="holds no data_s<seed> directories"):
        light.main([f"suite={tmp_path}", f"out={tmp_path}"])
