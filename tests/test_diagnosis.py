"""benchmarks/brake_diagnosis.py: the expert's reason per frame, burst statistics, files written."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _module():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("brake_diagnosis", ROOT / "benchmarks" / "brake_diagnosis.py")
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
