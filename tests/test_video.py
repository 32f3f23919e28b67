"""Evaluation videos (semi_torchrl/evaluation/video.py, video_files.py): GIF and MP4 of the
route's own frames, collected by TorchRL's VideoRecorder, and handed to wandb / mlflow.

The frames are checked against a second rollout of the same route by the deterministic
expert: the GIF (lossless) must equal them exactly, the MP4 (H.264) must hold as many
frames, read back with imageio's ffmpeg reader, and be close to them.
"""

import importlib.util
import json

import imageio.v2 as iio2
import imageio.v3 as iio
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from semi_torchrl.envs.towns import eval_route_seeds, eval_towns
from semi_torchrl.evaluation.rollout import make_eval_env, prepare_policy
from semi_torchrl.evaluation.video import record_video, record_videos
from semi_torchrl.evaluation.video_files import check_video_formats
from semi_torchrl.utils.loggers import close_logger, make_logger, make_video_logger

ENV = dict(bev_size=32)
ROUTE0 = eval_route_seeds("central", 1)[0]
STEPS = 10


def mp4_frames(path) -> np.ndarray:
    """The MP4's frames through imageio's ffmpeg plugin, their count checked against ffmpeg's own."""
    reader = iio2.get_reader(path, "ffmpeg")
    try:
        n = reader.count_frames()
    finally:
        reader.close()
    frames = np.stack(list(iio.imiter(path, plugin="FFMPEG")))
    assert len(frames) == n
    return frames


@pytest.fixture(scope="module")
def route_frames() -> np.ndarray:
    """The expert's drive of route 0: the reset frame, then the frame after each action."""
    env = make_eval_env("central", ROUTE0, method="expert", max_steps=STEPS, **ENV)
    try:
        td = env.rollout(STEPS, prepare_policy(None, "expert", env), break_when_any_done=True)
    finally:
        env.close()
    pix = torch.cat([td["pixels"], td["next", "pixels"][-1:]]).numpy()
    return np.repeat(np.repeat(pix.transpose(0, 2, 3, 1), 4, axis=1), 4, axis=2)  # ×4 as written


def test_gif_and_mp4_hold_the_routes_own_frames(tmp_path, route_frames):
    files = record_videos(None, "central", ROUTE0, tmp_path / "expert_central", method="expert",
                          max_steps=STEPS, env_options=ENV)
    assert sorted(files) == ["gif", "mp4"] and files["mp4"].name == "expert_central.mp4"
    gif = iio.imread(files["gif"])[..., :3]
    assert np.array_equal(gif, route_frames)  # every frame, in order
    mp4 = mp4_frames(files["mp4"])
    assert mp4.shape == route_frames.shape
    assert np.abs(mp4.astype(int) - route_frames).mean() < 2  # lossy, but the same pictures
    one = record_video(None, "central", ROUTE0, tmp_path / "one.mp4", method="expert",
                       max_steps=STEPS, env_options=ENV)
    assert one == tmp_path / "one.mp4" and not (tmp_path / "one.gif").exists()
    assert len(mp4_frames(one)) == len(route_frames)
    assert gif_times(files["gif"]) == [200] * len(route_frames)  # ms per frame: real time at 5 Hz


def test_a_video_plays_at_the_env_control_rate(tmp_path):
    opts = {**ENV, "policy_frequency": 10, "simulation_frequency": 30}
    gif = record_video(None, "central", ROUTE0, tmp_path / "v.gif", method="expert", max_steps=STEPS,
                       env_options=opts)
    times = gif_times(gif)  # Pillow stores two equal frames as one, showing it for both times
    assert min(times) == 100 and sum(times) == 100 * (STEPS + 1)  # 10 Hz: 100 ms a frame


def gif_times(path) -> list[int]:
    """Each stored GIF frame's display time (ms)."""
    from PIL import Image

    with Image.open(path) as im:
        times = []
        for k in range(im.n_frames):
            im.seek(k)
            times.append(int(im.info["duration"]))
    return times


def test_bad_formats_and_a_missing_encoder_are_one_line_errors(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="unknown video format 'avi'; valid formats: gif, mp4"):
        check_video_formats(["gif", "avi"])
    with pytest.raises(ValueError, match=".gif or .mp4"):
        record_video(None, "central", ROUTE0, tmp_path / "v.avi", method="zero")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "imageio_ffmpeg" else real(n, *a))
    with pytest.raises(ValueError, match=r"pip install semi-torchrl\[video\]$"):
        record_videos(None, "central", ROUTE0, tmp_path / "v", method="zero", formats=["mp4"])
    assert check_video_formats("gif") == ("gif",)  # a GIF needs no ffmpeg
    assert not list(tmp_path.iterdir())  # refused before any drive or file


def test_the_video_goes_to_wandb_offline(tmp_path, monkeypatch, route_frames):
    for var in ("WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(var, str(tmp_path / "home" / var))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    from wandb_files import wandb_history

    logs = tmp_path / "report" / "logs"
    log = make_video_logger("wandb", logs, "report_expert")
    try:
        record_videos(None, "central", ROUTE0, tmp_path / "report" / "expert_central", method="expert",
                      logger=log, max_steps=STEPS, env_options=ENV)
    finally:
        close_logger(log)
    (row,) = [r for r in wandb_history(logs) if "video/expert_central/_type" in r]  # a wandb.Video
    assert row["video/expert_central/_type"] == "video-file" and row["video/expert_central/path"].endswith(".mp4")
    (run,) = list(logs.glob("wandb/offline-run-*"))
    (media,) = list(run.glob("files/media/videos/**/*.mp4"))  # wandb's copy of the MP4
    assert len(mp4_frames(media)) == len(route_frames)


def test_the_video_goes_to_mlflow_as_an_artifact(tmp_path, monkeypatch, route_frames):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    logs = tmp_path / "logs"
    log = make_logger("mlflow", logs, "report_expert")
    try:
        record_videos(None, "central", ROUTE0, tmp_path / "expert_central", method="expert",
                      formats=["mp4"], logger=log, max_steps=STEPS, env_options=ENV)
    finally:
        close_logger(log)
    # the run's artifact folder (TorchRL's MLFlowLogger puts it at mlruns/<run id>/artifacts)
    (art,) = list((logs / "mlruns").rglob("artifacts/videos/expert_central.mp4"))
    assert len(mp4_frames(art)) == len(route_frames)
    assert make_video_logger("csv", logs, "x") is None  # csv: the files beside the report suffice


def test_the_smoke_run_writes_an_mp4_per_town_of_the_routes_frames(smoke_run):
    """The main job's report stage (shared session fixture: no extra run in the full suite):
    each town's MP4 holds route 0's frames, the reset one and one per step up to the video's
    cap. (A GIF may hold fewer: pillow merges identical consecutive frames, e.g. while the
    car stands, into one longer frame.)"""
    run = smoke_run[0]
    cfg = OmegaConf.load(run / "config.yaml")
    cap = cfg.report.video_max_steps or cfg.eval.max_steps
    routes = [json.loads(ln) for ln in (run / "eval" / "routes.jsonl").read_text().splitlines()]
    for town in eval_towns():  # the smoke config evaluates every town
        (drive,) = [r for r in routes if (r["town"], r["route"], r["method"]) == (town, 0, "semi")]
        mp4 = run / "report" / f"semi_{town}.mp4"
        assert (run / "report" / f"semi_{town}.gif").is_file()
        assert len(mp4_frames(mp4)) == min(drive["timesteps"], cap) + 1, town
