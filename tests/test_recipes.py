"""Recipes: the smoke main job end to end, stage reuse, train_* recipes per method, config errors."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from wandb_files import SMOKE_LOGGER, offline_env, read_wandb, run_files, wandb_history

from semi_torchrl.data import collect, frames_view, load_dataset, rare_mask
from semi_torchrl.envs.towns import eval_towns
from semi_torchrl.methods import METHODS
from semi_torchrl.utils.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
TINY_VQ = ["vqvae.model.hidden_channels=8", "vqvae.model.num_res_blocks=0", "vqvae.model.num_codes=16",
           "vqvae.model.embedding_dim=4", "vqvae.train.steps=4", "vqvae.train.batch_size=8",
           "vqvae.train.val_size=16", "progress=false", "logger=none"]
TINY_POLICY = ["policy.net.compressor=[16]", "policy.net.head_hidden=[4]", "policy.cnn.channels=[4,4]",
               "policy.cnn.compressor=[8]", "policy.cnn.head_hidden=[4]", "policy.train.steps=3",
               "policy.train.batch_size=4", "policy.train.val_every=2", "policy.train.val_size=16",
               "progress=false"]


def recipe(name: str):
    """Import ``recipes/<name>.py`` (not a package) to call its ``main(argv)`` in-process."""
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# The golden smoke run (tests/golden/smoke_golden.json) was recorded on an AVX2 host, and torch's
# AVX512 kernels round floats differently (README, "Reproducing a number bit for bit"): on an
# AVX512 host the smoke VQ-VAE's weight sum differed at rel 1.7e-4. These two
# variables select the AVX2 kernels, with which that host reproduced the file to the last digit;
# on an AVX2 host they change nothing. Every main-job subprocess gets them, so the fixture's run
# and the re-runs that must reuse its stages use the same kernels.
AVX2_KERNELS = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}


def run_main_job(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """The main job on ``args`` (which name ``out_dir=``), wandb offline with its settings and
    cache beside the run dir (tests/wandb_files.py), as the session's smoke run (conftest.py)."""
    out = Path(next(a for a in args if a.startswith("out_dir=")).split("=", 1)[1])
    env = {**os.environ, "OMP_NUM_THREADS": "1", **AVX2_KERNELS, **offline_env(out.parent / "wandb_home")}
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "semi_bc.py"), *args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout)


def stage_log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "stages.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 3-episode, 32×32 dataset and a 4-step VQ-VAE trained on it by the recipe."""
    root = tmp_path_factory.mktemp("tiny")
    collect(root / "data", frames=100, seed=0, num_workers=1, progress=False, episode_len=40,
            env_options={"bev_size": 32})
    result = recipe("train_vqvae").main([f"dataset_dir={root / 'data'}", f"out_dir={root / 'vq'}",
                                         "val_fraction=0.34", *TINY_VQ])
    return root, result


# ---------------------------------------------------------------------- train_* recipes
def test_train_vqvae_recipe_writes_checkpoint_val_and_png(tiny):
    root, result = tiny
    assert Path(result["checkpoint"]).is_file() and Path(result["reconstructions"]).is_file()
    assert result["split"]["val_episodes"] == 1 and result["split"]["train_episodes"] == 2
    assert result["val"]["last_val_step"] == 4 and result["val"]["last_val_loss"] > 0


@pytest.mark.parametrize("method", METHODS)
def test_train_policy_recipe_every_method(tiny, tmp_path, method):
    root, vq = tiny
    out = tmp_path / method
    args = [f"dataset_dir={root / 'data'}", f"method={method}", f"out_dir={out}",
            "data.val_fraction=0.34", f"latents_dir={root / 'latents'}", *TINY_POLICY]
    if method != "cnn":
        args.append(f"vqvae={vq['checkpoint']}")
    res = recipe("train_policy").main(args)
    ck = torch.load(out / f"policy_{method}.pt", weights_only=True)
    assert ck["step"] == 3 and ck["config"]["method"] == method
    assert res["val"]["last_val_step"] == 3 and res["val"]["best_val_loss"] > 0
    # Undersampling (on by default) keeps every rare training frame and drops only cruising ones.
    n_rare = int(rare_mask(frames_view(load_dataset(root / "data")[0])["action"][:res["split"]["boundary"]]).sum())
    assert n_rare <= res["end_frames"] <= res["split"]["boundary"]
    if method == "cnn":
        assert res["figures"] == {}
    else:
        assert all(Path(p).is_file() for p in res["figures"].values())
        assert set(res["figures"]) == {"masked_reconstructions", "saliency"}
        assert (root / "latents" / "cache.json").is_file()  # encoded once, shared by the methods


def test_train_recipes_bad_values_fail_clearly(tiny, tmp_path):
    root, vq = tiny
    tp = recipe("train_policy").main
    data = f"dataset_dir={root / 'data'}"
    cases = [
        ([data, "method=bc"], "unknown method 'bc'; valid methods: cnn, oreo, sw, semi, dropout"),
        (["method=semi"], "dataset_dir is required"),
        (["dataset_dir=/does/not/exist"], "/does/not/exist is not a semi-torchrl dataset"),
        ([data, "vqvae=/no/vqvae.pt"], "vqvae=/no/vqvae.pt: no such file"),
        ([data, f"vqvae={root / 'data' / 'dataset.json'}"], "dataset.json is damaged or not a vqvae checkpoint"),
        ([data, f"vqvae={vq['checkpoint']}", "policy.train.steps=abc"], "policy.train.steps: Value 'abc'"),
        ([data, "policy.train.stepz=1"], "policy.train.stepz: Key 'stepz' not in 'PolicyTrainSection'; allowed: steps, batch_size"),
        (["--config-name", "nope"], "unknown preset 'nope' for train_policy; presets: default, paper"),
        (["--bogus"], "unknown option '--bogus'"),
    ]
    for argv, msg in cases:
        with pytest.raises(ConfigError, match=msg.replace("(", r"\(").replace("[", r"\[")):
            tp([*argv, f"out_dir={tmp_path}"])
    with pytest.raises(ConfigError, match="vqvae.model.num_codes: Value 'many'"):
        recipe("train_vqvae").main([data, "vqvae.model.num_codes=many", f"out_dir={tmp_path}"])


def test_cli_prints_config_errors_without_traceback():
    r = subprocess.run([sys.executable, str(ROOT / "recipes" / "semi_bc.py"), "method=bc"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("error: unknown method 'bc'")
    assert "Traceback" not in r.stderr


def test_presets_compose_table1():
    from semi_torchrl.pipeline.config import SemiBCConfig, TrainPolicyConfig, TrainVQVAEConfig
    from semi_torchrl.utils.config import compose_config

    cfg = compose_config(ROOT / "recipes" / "configs", "semi_bc", ["--config-name", "paper"],
                            schema=SemiBCConfig)
    p, v = cfg.policy.train, cfg.vqvae.model
    assert (p.lr, p.batch_size, p.num_masks, p.mask_prob, cfg.n_s) == (1e-7, 32, 4, 0.6, 4)
    assert (v.embedding_dim, v.num_codes) == (16, 128)
    assert (cfg.collect.frames, cfg.eval.num_routes, cfg.eval.max_steps) == (100_000, 10, 2500)
    default = compose_config(ROOT / "recipes" / "configs", "semi_bc", [], schema=SemiBCConfig)
    assert default.policy.train.lr == 1e-4 and default.method == "semi"
    # the recipes' K (Table 1: 128; benchmarks/results/evidence_codes.md)
    assert default.vqvae.model.num_codes == 256
    tv = compose_config(ROOT / "recipes" / "configs", "train_vqvae", ["-cn", "paper"],
                        schema=TrainVQVAEConfig)
    assert tv.vqvae.model.num_codes == 128
    tp = compose_config(ROOT / "recipes" / "configs", "train_policy", ["-cn", "paper"],
                           schema=TrainPolicyConfig)
    assert tp.policy.train.lr == 1e-7 and tp.n_s == 4


def test_main_job_checks_config_before_running(tmp_path):
    job = recipe("semi_bc").main
    with pytest.raises(ConfigError, match="eval.towns: unknown town 'nowhere'"):
        job([f"out_dir={tmp_path / 'a'}", "eval.towns=[nowhere]"])
    with pytest.raises(ConfigError, match="dataset_dir: /missing is not a semi-torchrl dataset"):
        job([f"out_dir={tmp_path / 'b'}", "dataset_dir=/missing"])
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # failed before any work


# ---------------------------------------------------------------------- main job (smoke)
@pytest.fixture(scope="module")
def smoke(smoke_run):
    return smoke_run  # conftest.py: one smoke main job per session, shared with test_run_dir_moves


@pytest.mark.slow
def test_smoke_main_job_end_to_end(smoke):
    out, r = smoke
    rep = out / "report"
    assert f"Report: {rep / 'report.md'}" in r.stdout
    data = json.loads((rep / "results.json").read_text())
    towns = set(eval_towns())
    assert set(data["aggregates"]) == {"semi", "expert", "zero", "stop"}
    for method, per_town in data["aggregates"].items():
        assert set(per_town) == towns | {"Total"}, method
        assert {"driving_score", "route_completion", "distance_m"} <= set(per_town["Total"])
    assert {(x["method"], x["town"]) for x in data["routes"]} == {
        (m, t) for m in ("semi", "expert", "zero", "stop") for t in towns}
    text = (rep / "report.md").read_text()
    assert "Average Timesteps" in text and "DAgger round 1" in text and "evaluated checkpoint" in text
    # the stage summary names the data recipe: DART noise and the (default) perturbations
    assert "(DART noise 0.1; recovery perturbations: start chance 0.01 per frame, 10 frames each" in text
    for town in towns:
        gif = rep / f"semi_{town}.gif"
        assert gif.is_file() and gif.read_bytes()[:3] == b"GIF"
    for png in ("vqvae/reconstructions.png", "policy/masked_reconstructions.png", "policy/saliency.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    assert "method: semi" in (out / "config.yaml").read_text()
    done = [e["stage"] for e in stage_log(out) if e["status"] == "done"]
    assert done == ["collect", "vqvae", "encode", "policy", "dagger1", "select", "evaluate", "report"]
    assert "**Selection** (`dagger.select=drive`): driving score on 1 validation route per training town" in text
    assert all(e["wall_s"] >= 0 for e in stage_log(out) if e["status"] == "done")
    assert "| total |" in (out / "timings.md").read_text()


def logged_scalars(history: list[dict], log_every: int) -> dict[str, list[tuple[int, float]]]:
    """What a training loop's logger gets from its checkpoint's ``history`` (the CSV files'
    names, steps and values; trainers/monitor.py): each ``log_every`` window's mean of every
    term as ``train/<term>``, validation terms ``val_<t>`` as ``val/<t>``, non-finite means dropped."""
    out: dict[str, list[tuple[int, float]]] = {}
    window: dict[str, list[float]] = {}
    for h in history:
        for k, v in h.items():
            if k != "step" and not k.startswith("val_"):
                window.setdefault(k, []).append(float(v))
        if h["step"] % log_every == 0:
            for k, vs in window.items():
                if torch.isfinite(torch.tensor(sum(vs) / len(vs))):
                    out.setdefault(f"train/{k}", []).append((h["step"], sum(vs) / len(vs)))
            window = {}
        for k, v in h.items():
            if k.startswith("val_"):
                out.setdefault("val/" + k.removeprefix("val_"), []).append((h["step"], float(v)))
    return out


@pytest.mark.slow
def test_smoke_run_logs_its_scalars_and_videos_to_wandb_offline(smoke):
    """The smoke job runs with ``logger=wandb`` offline (conftest.py): every training loop's
    first run file holds the scalars the CSV logger would have written (from the checkpoint's
    history), and the report run one MP4 per town, the very file beside the report."""
    import hashlib

    import imageio_ffmpeg
    from omegaconf import OmegaConf

    out, _ = smoke
    cfg = OmegaConf.load(out / "config.yaml")
    loops = {"vqvae": ("vqvae/vqvae.pt", cfg.vqvae.train.log_every),
             "policy": ("policy/policy_semi.pt", cfg.policy.train.log_every),
             "dagger1/policy": ("dagger1/policy/policy_semi.pt", cfg.policy.train.log_every)}
    for logs, (ckpt, every) in loops.items():
        first = run_files(out / logs / "logs")[0]  # a later rerun of the stage adds its own run
        got = read_wandb(out / logs / "logs", first)
        want = logged_scalars(torch.load(out / ckpt, weights_only=True)["history"], every)
        assert {"train/loss", "val/loss"} <= set(want), logs
        assert sorted(got) == sorted(want), logs
        for name, rows in want.items():
            assert [s for s, _ in got[name]] == [s for s, _ in rows], (logs, name)
            assert [v for _, v in got[name]] == pytest.approx([v for _, v in rows], rel=1e-6), (logs, name)
    rep = out / "report"
    run_file = run_files(rep / "logs")[0]
    logged = {k.rsplit("/", 1)[0]: row for row in wandb_history(rep / "logs", run_file)
              for k in row if k.endswith("/_type")}
    towns = eval_towns()
    steps = {r["town"]: r["timesteps"] for r in json.loads((rep / "results.json").read_text())["routes"]
             if r["method"] == "semi" and r["route"] == 0}  # the video drives route 0 again
    assert sorted(logged) == sorted(f"video/semi_{t}" for t in towns)
    for town in towns:
        mp4, row = rep / f"semi_{town}.mp4", logged[f"video/semi_{town}"]
        frames, _ = imageio_ffmpeg.count_frames_and_secs(str(mp4))
        assert frames == min(steps[town], cfg.report.video_max_steps) + 1, town  # reset frame + one per step
        assert row[f"video/semi_{town}/_type"] == "video-file"
        media = run_file.parent / "files" / row[f"video/semi_{town}/path"]
        assert media.read_bytes() == mp4.read_bytes(), town
        assert row[f"video/semi_{town}/sha256"] == hashlib.sha256(mp4.read_bytes()).hexdigest()


@pytest.mark.slow
def test_smoke_run_matches_the_golden_summary(smoke):
    """Same seed, same dataset bits, same trained weights, same routes as the recorded run
    (tests/golden/smoke_golden.json: recorded before the package's layering moved every module,
    re-recorded deliberately for the town suite, for the driving resistance, which changes the
    expert's data, for the conv-stem net and the DAgger round, which change the policy and its
    routes (the dataset and VQ-VAE hashes did not change), for the recipes' clamp heads, and for
    the recipes' mask rate 0.3 (the policy only; dataset, VQ-VAE and routes as recorded; at
    `policy.train.mask_prob=0.6` that run matched the clamp-heads file); procedure in
    smoke_summary.py)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("smoke_summary", GOLDEN / "smoke_summary.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    got = json.loads(json.dumps(mod.summarize(smoke[0])))  # tuples -> lists, as in the file
    want = json.loads((GOLDEN / "smoke_golden.json").read_text())
    assert got["dataset"] == want["dataset"]
    for part in ("vqvae", "policy"):
        assert got[part]["step"] == want[part]["step"]
        assert got[part]["params"] == pytest.approx(want[part]["params"], rel=1e-6), part
    assert got["vqvae"]["last_recon_loss"] == pytest.approx(want["vqvae"]["last_recon_loss"], rel=1e-6)
    assert got["policy"]["last_loss"] == pytest.approx(want["policy"]["last_loss"], rel=1e-6)
    recorded = {r[0] for r in want["routes"]}  # rows added after a recording are not compared
    assert [r for r in got["routes"] if r[0] in recorded] == want["routes"]


@pytest.mark.slow
def test_smoke_rerun_reuses_every_stage_and_refuses_other_settings(smoke):
    out, _ = smoke
    before = len(stage_log(out))
    r = run_main_job("--config-name", "smoke", f"out_dir={out}", *SMOKE_LOGGER)
    assert r.returncode == 0, r.stderr[-3000:]
    new = stage_log(out)[before:]
    assert [(e["stage"], e["status"]) for e in new] == [
        (s, "reused") for s in ("collect", "vqvae", "encode", "policy", "dagger1", "select", "evaluate", "report")]
    r = run_main_job("--config-name", "smoke", f"out_dir={out}", *SMOKE_LOGGER, "policy.train.lr=0.5")
    assert r.returncode == 2
    assert "stage 'policy'" in r.stderr and "policy.train.lr: 0.0001 -> 0.5" in r.stderr
    assert len(stage_log(out)) == before + len(new)  # refused before running anything


@pytest.mark.slow
def test_smoke_interrupted_stages_restart_from_their_checkpoints(smoke):
    """As if killed after the policy checkpoint was written: the policy stage resumes from
    it (no step retrained), the DAgger round from its dataset and checkpoint (nothing re-driven
    or retrained), the selection and the evaluation from their routes.jsonl (no route re-driven)."""
    out, _ = smoke
    dagger_data = (out / "dagger1" / "dataset" / "dataset.json").read_text()
    selected = (out / "select" / "routes.jsonl").read_text()
    for name in ("policy", "dagger1", "select", "evaluate", "report"):
        (out / "stages" / f"{name}.json").unlink()
    routes = (out / "eval" / "routes.jsonl").read_text()
    before = len(stage_log(out))
    r = run_main_job("--config-name", "smoke", f"out_dir={out}", *SMOKE_LOGGER)
    assert r.returncode == 0, r.stderr[-3000:]
    new = [(e["stage"], e["status"]) for e in stage_log(out)[before:] if e["status"] != "started"]
    assert new == [("collect", "reused"), ("vqvae", "reused"), ("encode", "reused"),
                   ("policy", "done"), ("dagger1", "done"), ("select", "done"), ("evaluate", "done"),
                   ("report", "done")]
    assert (out / "eval" / "routes.jsonl").read_text() == routes
    assert (out / "select" / "routes.jsonl").read_text() == selected  # no validation route re-driven
    assert (out / "dagger1" / "dataset" / "dataset.json").read_text() == dagger_data
    ck = torch.load(out / "dagger1" / "policy" / "policy_semi.pt", weights_only=True)
    assert ck["step"] == len(ck["history"]) == 40
    ck = torch.load(out / "policy" / "policy_semi.pt", weights_only=True)
    assert ck["step"] == len(ck["history"]) == 40


@pytest.mark.slow
def test_smoke_retrained_candidates_join_the_selection(smoke, tmp_path):
    """dagger.select_seeds (docs/DESIGN.md, "Which policy is evaluated"): the last round's policy
    is trained again on that round's dataset with each seed, and each joins the selection; the
    smoke run's dataset and VQ-VAE are reused."""
    src, _ = smoke
    out = tmp_path / "run"
    r = run_main_job("--config-name", "smoke", f"out_dir={out}", f"dataset_dir={src / 'dataset'}",
                     f"vqvae_checkpoint={src / 'vqvae' / 'vqvae.pt'}", "dagger.select_seeds=[7]",
                     "eval.towns=[central]", "report.video=false")
    assert r.returncode == 0, r.stderr[-3000:]
    done = [e["stage"] for e in stage_log(out) if e["status"] == "done"]
    assert done == ["collect", "vqvae", "encode", "policy", "dagger1", "retrain_seed7", "select", "evaluate",
                    "report"]
    marker = json.loads((out / "stages" / "retrain_seed7.json").read_text())["result"]
    assert marker["dataset_dir"] == "dagger1/dataset" and marker["retrain"]  # run-relative == {"round": 1, "seed": 7}
    sel = json.loads((out / "stages" / "select.json").read_text())["result"]
    assert list(sel["candidates"]) == ["policy", "dagger1", "retrain_seed7"]
    a = torch.load(out / "dagger1" / "policy" / "policy_semi.pt", weights_only=True)["model"]
    b = torch.load(out / "dagger1" / "retrain_seed7" / "policy_semi.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and not all(torch.equal(a[k], b[k]) for k in a)  # same data, another seed
    text = (out / "report" / "report.md").read_text()
    assert "**Retrained** (`dagger.select_seeds`): round 1's data again with training seed 7" in text
    assert "retrain_seed7 " in text.split("**Selection**")[1]

def test_encoded_latents_are_cached_per_vqvae(tiny, tmp_path):
    from semi_torchrl.trainers.latents import encode_cached

    root, vq = tiny
    lat = encode_cached(root / "data", vq["checkpoint"], tmp_path / "lat")
    stamp = (tmp_path / "lat" / "cache.json").stat().st_mtime_ns
    again = encode_cached(root / "data", vq["checkpoint"], tmp_path / "lat")
    assert (tmp_path / "lat" / "cache.json").stat().st_mtime_ns == stamp  # reused, not re-encoded
    assert torch.equal(lat["latent"], again["latent"]) and lat.shape[0] == 120
    other = tmp_path / "vq2"
    recipe("train_vqvae").main([f"dataset_dir={root / 'data'}", f"out_dir={other}", "seed=1", *TINY_VQ])
    changed = encode_cached(root / "data", other / "vqvae.pt", tmp_path / "lat")
    assert not torch.equal(changed["latent"], lat["latent"])  # a new VQ-VAE re-encodes
    assert not (tmp_path / "lat.tmp").exists()
