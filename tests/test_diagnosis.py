"""benchmarks/brake_diagnosis.py (the expert's reason per frame, burst statistics) and
benchmarks/crash_diagnosis.py (crash classes): the files they write."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _module(name: str = "brake_diagnosis"):
    """A benchmark script loaded as a module (benchmarks/ is no package)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # a dataclass looks its module up there
    spec.loader.exec_module(mod)
    return mod


def test_bursts_count_runs_of_moving_hard_braking_per_route():
    mod = _module()
    brake = np.array([0.0, 0.9, 0.9, 0.0, 0.5, 0.0, 0.8, 0.8])
    speed = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 0.0, 5.0])  # frame 6 stands still
    route = np.array([0, 0, 0, 0, 0, 0, 1, 1])
    b = mod._bursts(brake, speed, route)
    assert b["hard_moving_frames"] == 4 and b["bursts"] == 3  # [1, 2], [4], [7]
    assert b["single_frame_share"] == 2 / 3 and b["mean_burst_frames"] == 4 / 3
    assert b["from_no_brake_share"] == 2 / 4  # frames 1 and 4 follow a frame without brake


def test_expert_only_run_writes_rows_that_cover_every_frame(tmp_path):
    mod = _module()
    out = mod.main(["checkpoint=null", "routes=1", "max_steps=30", "privileged_episodes=2", f"out={tmp_path}"])
    data = json.loads((tmp_path / "brake_diagnosis.json").read_text())
    assert sum(r["frames"] for r in data["rows"]) == data["summary"]["frames"] == out["summary"]["frames"] > 0
    assert {r["reason"] for r in data["rows"]} <= {"free", "leader", "yield"}
    assert "policy_brake" not in data["rows"][0]  # no policy given
    assert "expert's reason" in (tmp_path / "brake_diagnosis.md").read_text()
    fit = data["summary"]["privileged_fit"]
    assert fit["frames"] > fit["train_frames"] > 0 and len(fit["held_out"]["mse_throttle_brake"]) == 2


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
