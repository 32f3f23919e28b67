"""The Ray backend on a local instance: the local dataset bit for bit, the local routes.jsonl
byte for byte, resume, the backend switch, and dead workers reported rather than waited on."""

import os
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

ray = pytest.importorskip("ray")

from semi_torchrl import data as ds  # noqa: E402
from semi_torchrl.data.sequences import frames_view  # noqa: E402
from semi_torchrl.distributed import RayWorkerError, check_backend, collect_ray, evaluate_rows  # noqa: E402
from semi_torchrl.methods import make_policy  # noqa: E402
from semi_torchrl.modules.vqvae import VQVAE  # noqa: E402
from semi_torchrl.pipeline import stages as st  # noqa: E402
from semi_torchrl.pipeline.config import SemiBCConfig  # noqa: E402
from semi_torchrl.utils.config import ConfigError, compose_config  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "recipes" / "configs"
BEV = 32
# 200 frames in 50-frame episodes, with DART noise (the main job's default).
# perturbations on (often, so these 200 frames hold some): the Ray actors must get them too
PERTURB = {"prob": 0.05, "steps": 10, "throttle": 0.5, "steer": 0.0}
COLLECT = dict(towns=["central"], frames=200, seed=3, episode_len=50, noise=0.1, perturb=PERTURB,
               env_options={"bev_size": BEV}, progress=False)
EVAL = dict(towns=["central"], num_routes=2, max_steps=25, seeds=(0,), env_options={"bev_size": BEV})
# start_timeout_s at its default: each actor imports torch/torchrl/highway-env and builds a
# Collector, which took over 120 s on a 2-core machine while another job ran
TWO = {"num_workers": 2, "start_timeout_s": 300.0}


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_dataset(tmp_path_factory):
    return ds.collect(tmp_path_factory.mktemp("local") / "d", **COLLECT).path


def assert_same(a, b):
    keys = (*ds.FRAME_KEYS, *ds.OPTIONAL_FRAME_KEYS)  # collections record the expert's state too
    ta, tb = (frames_view(ds.load_dataset(p)[0]).select(*keys).to_tensordict() for p in (a, b))
    assert ta.shape == tb.shape
    for k in keys:
        assert torch.equal(ta[k], tb[k]), k
    ma, mb = ds.read_metadata(a), ds.read_metadata(b)
    for k in ("frames", "episodes", "episode_seeds", "complete", "config"):
        assert ma[k] == mb[k], k


@pytest.mark.slow
def test_ray_collection_gives_the_local_dataset_bit_for_bit_also_resumed_by_the_collect_stage(
        local_dataset, tmp_path):
    def stop(info):
        if info.episodes == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # interrupted after 2 of the Ray workers' episodes
        collect_ray(tmp_path / "dataset", options=TWO, on_episode=stop, frames_per_batch=64, **COLLECT)
    assert ds.read_metadata(tmp_path / "dataset")["episodes"] == 2
    c = COLLECT
    cfg = compose_config(CONFIGS, "semi_bc", [
        f"out_dir={tmp_path}", "backend=ray", "ray.num_workers=2", f"bev_size={BEV}", "progress=false",
        f"collect.frames={c['frames']}", f"collect.seed={c['seed']}",
        f"collect.episode_len={c['episode_len']}", f"collect.noise={c['noise']}",
        *(f"collect.perturb.{k}={v}" for k, v in PERTURB.items())], schema=SemiBCConfig)
    res = st.collect(cfg, tmp_path, {})  # the main job's stage resumes it, on Ray
    assert res["dataset_dir"] == str(tmp_path / "dataset") and res["bev_size"] == BEV
    assert ds.read_metadata(tmp_path / "dataset")["num_workers"] == 2
    assert_same(local_dataset, tmp_path / "dataset")


@pytest.mark.slow
def test_a_dead_collection_worker_is_reported_by_name(tmp_path):
    def kill_worker_1(info):
        if info.episodes == 1:
            (name,) = [n for n in ray.util.list_named_actors() if n.startswith("semi-collect-") and n.endswith("-w1")]
            ray.kill(ray.get_actor(name))

    with pytest.raises(RayWorkerError, match=r"collection worker 1 of 2 \(episodes 1, 3, \.\.\.\).* died"):
        collect_ray(tmp_path / "d", options=TWO, on_episode=kill_worker_1, **{**COLLECT, "frames": 300})
    assert ds.read_metadata(tmp_path / "d")["episodes"] >= 1  # what was committed stays


def _rows():
    """Baselines, a tiny random CNN policy and a tiny latent sequence policy with its VQ-VAE."""
    torch.manual_seed(0)
    vqvae = VQVAE(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4).eval()
    cnn = make_policy("cnn", image_size=(BEV, BEV), channels=(4, 4), compressor=(8,), head_hidden=(4,))
    semi = make_policy("semi", n_s=3, latent_shape=(4, 8, 8), compressor=(16,), head_hidden=(8,))
    return [dict(policy=None, method="expert", **EVAL), dict(policy=None, method="zero", **EVAL),
            dict(policy=cnn, method="cnn", **EVAL, parallel=False, num_workers=2),
            dict(policy=semi, method="semi", vqvae=vqvae, label="semi_tiny", **EVAL)]


@pytest.mark.slow
def test_ray_evaluation_writes_the_local_results_and_resumes(tmp_path):
    rows = _rows()
    local = evaluate_rows(rows, jsonl_path=tmp_path / "local.jsonl")
    on_ray = evaluate_rows(rows, backend="ray", ray=TWO, jsonl_path=tmp_path / "ray.jsonl")
    assert len(local) == 8 and not any(r.failed for r in local)
    assert [r.to_dict() for r in on_ray] == [r.to_dict() for r in local]
    expected = (tmp_path / "local.jsonl").read_bytes()
    assert (tmp_path / "ray.jsonl").read_bytes() == expected  # a task per (row, town, seed)
    # Interrupted mid-write after three routes: the torn line is dropped, the rest re-run, one
    # route per task (the same lines; within a town they may come in another order).
    lines = expected.splitlines(keepends=True)
    (tmp_path / "ray.jsonl").write_bytes(b"".join(lines[:3]) + lines[3][:20])
    again = evaluate_rows(rows, backend="ray", ray={**TWO, "route_batch": 1}, jsonl_path=tmp_path / "ray.jsonl")
    assert sorted((tmp_path / "ray.jsonl").read_bytes().splitlines()) == sorted(expected.splitlines())
    assert [r.to_dict() for r in again] == [r.to_dict() for r in local]


def test_a_dead_evaluation_worker_is_reported_by_name(tmp_path):
    driver = os.getpid()

    class Crash(nn.Module):  # defined here: Ray pickles it by value
        def forward(self, speed):
            if os.getpid() != driver:
                os._exit(1)  # the worker process dies mid-route, no exception to catch
            return torch.zeros(*speed.shape[:-1], 3)

    row = dict(policy=TensorDictModule(Crash(), in_keys=["speed"], out_keys=["action"]), method="cnn",
               label="crash", **EVAL)
    with pytest.raises(RayWorkerError, match=r"evaluation task 'crash' central seed 0 routes \[0, 1\] died"):
        evaluate_rows([row], backend="ray", ray={**TWO, "max_retries": 0}, jsonl_path=tmp_path / "r.jsonl")
    assert not (tmp_path / "r.jsonl").exists()


@pytest.mark.slow
def test_a_dagger_round_on_ray_gives_the_local_dataset(local_dataset, tmp_path):
    """The policy (a latent method: Ray ships it and the VQ-VAE to each actor) drives the same
    episodes, labelled by the same expert, whichever backend."""
    from semi_torchrl.pipeline.dagger import drive_and_label

    torch.manual_seed(0)
    vqvae = VQVAE(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4).eval()
    semi = make_policy("semi", n_s=3, latent_shape=(4, 8, 8), compressor=(16,), head_hidden=(8,))
    torch.save({"model": semi.state_dict()}, tmp_path / "policy_semi.pt")
    args = dict(method="semi", policy_checkpoint=tmp_path / "policy_semi.pt", vqvae=vqvae, frames=60,
                seed=7, episode_len=20, n_s=3, env_options={"bev_size": BEV}, progress=False)
    local = drive_and_label(local_dataset, tmp_path / "local", semi, **args)
    on_ray = drive_and_label(local_dataset, tmp_path / "ray", semi, backend="ray", ray=TWO, **args)
    assert local.frames == on_ray.frames > 200 and local.episodes == on_ray.episodes
    assert_same(tmp_path / "local", tmp_path / "ray")
    meta = ds.read_metadata(tmp_path / "ray")
    assert meta["policy_frames"] >= 60 and meta["policy_episodes"] == ds.read_metadata(tmp_path / "local")["policy_episodes"]


def test_the_backend_switch_refuses_unknown_backends(tmp_path):
    assert check_backend("ray") == "ray" and check_backend("local") == "local"
    with pytest.raises(ValueError, match="backend must be one of local, ray"):
        check_backend("spark")
    cfg = compose_config(CONFIGS, "semi_bc", [f"out_dir={tmp_path}", "backend=spark"], schema=SemiBCConfig)
    with pytest.raises(ConfigError, match="backend: backend must be one of local, ray, got 'spark'"):
        st.validate(cfg)
    with pytest.raises(ConfigError, match=r"ray.num_workers=0 is out of range: allowed >= 1"):
        compose_config(CONFIGS, "semi_bc", [f"out_dir={tmp_path}", "ray.num_workers=0"], schema=SemiBCConfig)


@pytest.mark.slow
def test_the_selection_on_ray_scores_the_local_validation_routes(tmp_path):
    from semi_torchrl.evaluation.baselines import constant_policy
    from semi_torchrl.pipeline.select import select_by_driving

    cands = {"policy": (constant_policy([0.0, 1.0, 0.0]), None), "dagger1": (constant_policy([0.6, 0.0, 0.0]), None)}
    kw = dict(towns=["central"], method="cnn", n_s=1, num_routes=2, seed=7, max_steps=15,
              env_options={"bev_size": 32}, parallel=False)
    local = select_by_driving(cands, tmp_path / "local.jsonl", **kw)
    on_ray = select_by_driving(cands, tmp_path / "ray.jsonl", backend="ray", ray=TWO, **kw)
    assert {k: v for k, v in on_ray.items() if k != "jsonl"} == {k: v for k, v in local.items() if k != "jsonl"}
    assert local["chosen"] == "dagger1"
