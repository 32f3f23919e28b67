"""DAgger rounds: policy-driven, expert-labelled episodes, then the source's episodes; resumable;
the main job's stage identity and config errors."""

import pytest
import torch
from omegaconf import OmegaConf

from semi_torchrl import data as ds
from semi_torchrl.data.sequences import frames_view
from semi_torchrl.methods import make_policy
from semi_torchrl.pipeline import stages as st
from semi_torchrl.pipeline.config import SemiBCConfig
from semi_torchrl.pipeline.dagger import drive_and_label
from semi_torchrl.utils.config import ConfigError, compose_config

BEV = {"bev_size": 32}


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    path = tmp_path_factory.mktemp("src") / "d"
    ds.collect(path, frames=24, seed=3, env_options=BEV, episode_len=8, frames_per_batch=16, progress=False)
    return path


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    torch.manual_seed(0)
    p = make_policy("cnn", image_size=(32, 32), channels=[4, 4], compressor=[8], head_hidden=[4])
    ck = tmp_path_factory.mktemp("ck") / "policy_cnn.pt"
    torch.save({"model": p.state_dict()}, ck)
    return p, ck


def label(source, out, policy, **kw):
    p, ck = policy
    args = dict(method="cnn", policy_checkpoint=ck, vqvae=None, frames=10, seed=5, episode_len=6,
                env_options=BEV, progress=False) | kw
    return drive_and_label(source, out, p, **args)


def rows(path):
    f = frames_view(ds.load_dataset(path)[0])
    return f.select(*ds.FRAME_KEYS, "expert_state").to_tensordict()


def test_policy_episodes_first_then_the_source_unchanged(tmp_path, source, policy):
    info = label(source, tmp_path / "d", policy)
    meta, src = ds.read_metadata(tmp_path / "d"), rows(source)
    new = rows(tmp_path / "d")
    n_pol = meta["policy_frames"]
    assert n_pol >= 10 and meta["policy_episodes"] == 2 and info.frames == n_pol + src.shape[0]
    assert info.episodes == meta["policy_episodes"] + 3  # the source's 3 episodes, all of them
    for k in ("pixels", "action", "speed", "expert_state", "step", "done"):  # copied bit for bit
        assert torch.equal(new[k][n_pol:], src[k]), k
    assert new["episode"].tolist() == sorted(new["episode"].tolist())  # renumbered in order
    assert meta["episode_seeds"][2:] == ds.read_metadata(source)["episode_seeds"]
    # the policy's episodes: its own driving, each frame labelled by the expert
    pol = new[:n_pol]
    assert pol["step"][:6].tolist() == list(range(6)) and pol["done"][5].item()
    assert (pol["expert_state"][:, 0] * 14 - pol["speed"][:, 0]).abs().max() < 1e-4
    assert ((pol["action"] >= torch.tensor([0, 0, -1])) & (pol["action"] <= 1)).all()
    # the held-out split (last episodes) is still the source's last expert episode
    assert torch.equal(new["pixels"][-8:], src["pixels"][-8:])


def test_rerun_resumes_and_other_settings_are_refused(tmp_path, source, policy):
    a = label(source, tmp_path / "d", policy)
    again = label(source, tmp_path / "d", policy)  # finished: nothing is driven again
    assert again.frames == a.frames and again.episodes == a.episodes
    with pytest.raises(ValueError, match="different config"):
        label(source, tmp_path / "d", policy, frames=20)
    with pytest.raises(ValueError, match="dagger frames"):
        label(source, tmp_path / "e", policy, frames=0)


def test_resume_after_an_interruption_in_the_copy_phase_equals_one_run(tmp_path, source, policy, monkeypatch):
    full = label(source, tmp_path / "full", policy)
    from semi_torchrl.data import storage

    real, calls = storage.DatasetWriter.commit_episode, {"n": 0}

    def flaky(self, rows, **kw):
        calls["n"] += 1
        if calls["n"] == 4:  # 2 policy episodes, 1 source episode, then "killed"
            raise KeyboardInterrupt
        return real(self, rows, **kw)

    monkeypatch.setattr(storage.DatasetWriter, "commit_episode", flaky)
    with pytest.raises(KeyboardInterrupt):
        label(source, tmp_path / "cut", policy)
    monkeypatch.setattr(storage.DatasetWriter, "commit_episode", real)
    resumed = label(source, tmp_path / "cut", policy)
    assert resumed.frames == full.frames
    a, b = rows(tmp_path / "full"), rows(tmp_path / "cut")
    assert all(torch.equal(a[k], b[k]) for k in a.keys())


def cfg_with(*over):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "recipes" / "configs"
    return compose_config(root, "semi_bc", list(over), schema=SemiBCConfig)


def test_stage_identity_and_config_errors():
    on = st.stage_configs(cfg_with())
    assert [k for k in on if k.startswith("dagger")] == ["dagger1", "dagger2"]  # the default: 2 rounds
    assert on["evaluate"]["round"] == 2 and on["dagger1"]["dagger"]["frames"] == 10_000
    off = st.stage_configs(cfg_with("dagger.rounds=0"))
    assert not any(k.startswith("dagger") for k in off) and "dagger" not in off["evaluate"]
    assert off["evaluate"] == {**off["policy"], "eval": off["evaluate"]["eval"]}  # runs without DAgger are reused
    three = st.stage_configs(cfg_with("dagger.rounds=3"))
    assert three["dagger2"] == on["dagger2"] and three["evaluate"]["round"] == 3  # finished rounds reused
    for bad in ("dagger.rounds=-1", "dagger.frames=0", "dagger.episode_len=0"):
        with pytest.raises(ConfigError, match="dagger"):
            st.stage_configs(cfg_with(bad))
    paper = OmegaConf.to_container(cfg_with(), resolve=True)
    assert paper["policy"]["net"]["conv"] == [64, 64]  # the recipes' default net


def test_latents_of_the_copied_rows_are_reused_not_re_encoded(source):
    from semi_torchrl.modules.vqvae import VQVAE
    from semi_torchrl.trainers.latents import encode_frames_once

    torch.manual_seed(0)
    vq = VQVAE(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4).eval()
    frames = frames_view(ds.load_dataset(source)[0])
    full = encode_frames_once(frames, vq)[:]
    tail = encode_frames_once(frames[8:], vq)[:]  # "the previous dataset": rows 8.. of this one
    got = encode_frames_once(frames, vq, reuse=(tail, 8))[:]
    assert torch.equal(got["codes"], full["codes"]) and torch.allclose(got["latent"], full["latent"], atol=1e-6)
    assert torch.equal(got["episode"], frames["episode"]) and torch.equal(got["action"], frames["action"])
    with pytest.raises(ValueError, match="do not line up"):
        encode_frames_once(frames, vq, reuse=(tail, 4))


def test_latents_on_a_full_disk_are_a_clear_error_not_a_sigbus(source, tmp_path, disk_free):
    from semi_torchrl.modules.vqvae import VQVAE
    from semi_torchrl.trainers.latents import encode_frames_once

    vq = VQVAE(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4).eval()
    frames = frames_view(ds.load_dataset(source)[0])
    disk_free(1 << 20)
    with pytest.raises(OSError, match=r"no space left for 24 encoded frames in .*lat"):
        encode_frames_once(frames, vq, path=str(tmp_path / "lat"))
    assert len(encode_frames_once(frames, vq)) == 24  # in memory: no disk to check


def test_two_workers_give_the_one_worker_dataset(tmp_path, source, policy):
    one = label(source, tmp_path / "one", policy)
    n = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        two = label(source, tmp_path / "two", policy, num_workers=2)
        # TorchRL's multi-process collector lowers the parent's torch threads; the run's are kept
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(n)
    assert one.frames == two.frames and one.episodes == two.episodes
    a, b = rows(tmp_path / "one"), rows(tmp_path / "two")
    assert all(torch.equal(a[k], b[k]) for k in a.keys())


def test_select_stage_identity_and_config_errors():
    on = st.stage_configs(cfg_with())  # the default: dagger.select=drive
    assert list(on)[-4:] == ["dagger2", "select", "evaluate", "report"]
    assert on["evaluate"]["select"] == {"select_routes": 10, "select_seed": 2000, "max_steps": 300,
                                        "env_options": {}, "batch_invariant": True}
    last = st.stage_configs(cfg_with("dagger.select=last"))
    assert "select" not in last and "select" not in last["evaluate"]
    # the rounds do not depend on how the evaluated policy is picked: switching reuses them
    assert last["dagger2"] == on["dagger2"] == st.stage_configs(cfg_with("dagger.select_routes=3"))["dagger2"]
    assert st.stage_configs(cfg_with("eval.num_workers=1"))["select"] == on["select"]  # where it runs: not what
    assert "select" not in st.stage_configs(cfg_with("dagger.rounds=0"))  # nothing to choose from
    # batch_invariant changes what select and evaluate compute (full-size floats), not the
    # rounds; at false (batched, as every run before it was the default) the identity is the one of runs
    # made before the key, so they are still reused with eval.batch_invariant=false
    batched = st.stage_configs(cfg_with("eval.batch_invariant=false"))
    assert batched["dagger2"] == on["dagger2"]
    assert batched["select"] != on["select"] and batched["evaluate"] != on["evaluate"]
    assert "batch_invariant" not in str(batched)
    with pytest.raises(ConfigError, match="dagger.select must be one of last, drive, got 'best'"):
        st.stage_configs(cfg_with("dagger.select=best"))
    with pytest.raises(ConfigError, match="select_seed=1002 is the collection seed of dagger round 2"):
        st.stage_configs(cfg_with("dagger.select_seed=1002"))
    with pytest.raises(ConfigError, match="select_routes"):
        st.stage_configs(cfg_with("dagger.select_routes=0"))


def test_select_by_driving_scores_validation_routes_like_the_evaluation(tmp_path):
    from semi_torchrl.envs.towns import is_eval_seed
    from semi_torchrl.evaluation.baselines import constant_policy
    from semi_torchrl.evaluation.evaluate import evaluate_policy
    from semi_torchrl.evaluation.report import load_results
    from semi_torchrl.pipeline import select
    from semi_torchrl.pipeline.summary import summarize

    go = constant_policy([0.6, 0.0, 0.0])
    cands = {"stop": (constant_policy([0.0, 1.0, 0.0]), None), "go": (go, None), "go_again": (go, None)}
    kw = dict(towns=["central"], method="cnn", n_s=1, num_routes=2, seed=7, max_steps=20, env_options=BEV,
              parallel=False)
    jsonl = tmp_path / "routes.jsonl"
    got = select.select_by_driving(cands, jsonl, **kw)
    recs = got["candidates"]
    assert recs["go"]["driving_score"] > recs["stop"]["driving_score"] and recs["go"] == recs["go_again"]
    assert got["chosen"] == "go_again"  # a tie goes to the later round
    assert got["expert"]["driving_score"] == 100.0  # the expert is each route's completion denominator
    seeds = select.validation_route_seeds(7, 2)
    rows = load_results(jsonl)
    assert {r.route_seed for r in rows} == set(seeds) and not any(is_eval_seed(s) for s in seeds)
    assert {r.method for r in rows} == {"expert", "stop", "go", "go_again"} and len(rows) == 8
    # the same routes through evaluate_policy give the same scores (validation routes = eval machinery)
    alone = evaluate_policy(go, method="cnn", label="go", towns=["central"], num_routes=2, max_steps=20,
                            env_options=BEV, route_seeds=seeds)
    ref = evaluate_policy(None, method="expert", towns=["central"], num_routes=2, max_steps=20,
                          env_options=BEV, route_seeds=seeds)
    assert summarize(ref + alone)["go"] == recs["go"]
    assert select.select_by_driving(cands, jsonl, **kw) == got  # resumed from the JSONL
    with pytest.raises(ValueError, match="reserved for evaluation routes"):
        evaluate_policy(go, method="cnn", towns=["central"], num_routes=1, route_seeds=[1_000_005])
    with pytest.raises(ValueError, match="select_routes must be a positive int, got 0"):
        select.select_by_driving(cands, jsonl, **(kw | {"num_routes": 0}))


def test_retrained_candidates_stage_identity_and_config_errors():
    """dagger.select_seeds: one retrain stage per seed after the last round, each a candidate of
    the selection; the rounds are unchanged by it, so adding seeds to a new run reuses nothing
    it should not, and a seed that cannot add a candidate is refused."""
    on = st.stage_configs(cfg_with())
    more = st.stage_configs(cfg_with("dagger.select_seeds=[11,12]"))
    assert list(more)[-6:] == ["dagger2", "retrain_seed11", "retrain_seed12", "select", "evaluate", "report"]
    assert more["dagger2"] == on["dagger2"]  # same rounds
    assert more["retrain_seed11"] == {**on["dagger2"], "retrain_seed": 11}
    assert more["select"]["select"]["retrain_seeds"] == [11, 12] and "retrain_seeds" not in on["select"]["select"]
    with pytest.raises(ConfigError, match=r"select_seeds \[0\] holds the run's own seed 0"):
        st.stage_configs(cfg_with("dagger.select_seeds=[0]"))
    with pytest.raises(ConfigError, match="distinct ints >= 0, got \\[3, 3\\]"):
        st.stage_configs(cfg_with("dagger.select_seeds=[3,3]"))
    with pytest.raises(ConfigError, match="needs dagger.select=drive and dagger.rounds >= 1"):
        st.stage_configs(cfg_with("dagger.select_seeds=[3]", "dagger.select=last"))
    with pytest.raises(ConfigError, match="needs dagger.select=drive"):
        st.stage_configs(cfg_with("dagger.select_seeds=[3]", "dagger.rounds=0"))


@pytest.mark.parametrize("overrides", [(), ("dagger.select=last",), ("dagger.rounds=0",),
                                       ("dagger.select_seeds=[11,12]",)])
def test_post_bc_stages_are_the_configured_stages_between_policy_and_evaluate(overrides):
    """Both entry points run ``post_bc_stages``: its names, in order, are exactly the stage
    configs that ``validate`` puts between ``policy`` and ``evaluate`` (so no stage is built
    one way in the recipe and another in table2, and none is configured but never run)."""
    cfg = cfg_with(*overrides)
    names = list(st.stage_configs(cfg))
    between = names[names.index("policy") + 1: names.index("evaluate")]
    stages = st.post_bc_stages(cfg)
    assert [n for n, _ in stages] == between
    assert all(callable(fn) for _, fn in stages)


def test_prune_round_data_frees_a_finished_runs_round_datasets_and_keeps_its_policies(tmp_path):
    """table2 (keep_round_data=false) calls this after each run's report: the rounds' copied
    datasets and latents go, the checkpoints the table and a re-run need stay."""
    from semi_torchrl.pipeline.rounds import prune_round_data

    run = tmp_path / "semi_s0"
    for r in (1, 2):
        for sub, size in (("dataset/storage/pixels.memmap", 3000), ("latents/storage/latent.memmap", 500),
                          ("policy/policy_semi.pt", 7)):
            f = run / f"dagger{r}" / sub
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_bytes(b"x" * size)
    with pytest.raises(ValueError, match="not a finished run"):  # a later round may still need them
        prune_round_data(run)
    assert (run / "dagger1" / "dataset").is_dir()
    (run / "stages").mkdir()
    (run / "stages" / "report.json").write_text("{}")
    assert prune_round_data(run) == 2 * 3500
    assert sorted(p.relative_to(run).as_posix() for p in run.rglob("*") if p.is_file()) == [
        "dagger1/policy/policy_semi.pt", "dagger2/policy/policy_semi.pt", "stages/report.json"]
    assert prune_round_data(run) == 0  # nothing left to free; a BC-only run has no rounds
