"""Pipeline building blocks: episode split, undersampled end frames, configs from YAML sections."""

import pytest
import torch
from tensordict import TensorDict

from semi_torchrl.data import splits
from semi_torchrl.data.splits import end_frames, ratio_summary, split_episodes
from semi_torchrl.evaluation.figures import save_reconstructions
from semi_torchrl.modules.vqvae import VQVAE
from semi_torchrl.pipeline.training import (
    make_sampler,
    policy_train_config,
    vqvae_train_config,
)
from semi_torchrl.utils.config import ConfigError


def frames(lengths=(5, 3, 4, 6), h=16):
    ep = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    st = torch.cat([torch.arange(n) for n in lengths])
    n = ep.numel()
    return TensorDict({"episode": ep, "step": st, "pixels": torch.zeros(n, 3, h, h, dtype=torch.uint8),
                       "latent": torch.randn(n, 4, 4, 4), "codes": torch.zeros(n, 4, 4, dtype=torch.long),
                       "speed": torch.rand(n, 1), "action": torch.rand(n, 3)}, [n])


def test_split_holds_out_the_last_episodes():
    f = frames()
    s = split_episodes(f, 0.25)
    assert (s.boundary, s.n, s.train_episodes, s.val_episodes) == (12, 18, 3, 1)
    assert torch.equal(s.val_rows, torch.arange(12, 18))
    assert split_episodes(f, 0.5).boundary == 8  # two episodes held out
    assert split_episodes(f, 0.01).val_episodes == 1  # at least one
    assert split_episodes(f, 0.0).val_episodes == 0
    one = split_episodes(frames((7,)), 0.1)
    assert (one.boundary, one.val_episodes) == (7, 0)  # a single episode stays for training
    with pytest.raises(ConfigError, match=r"val_fraction must be in \[0, 1\)"):
        split_episodes(f, 1.0)


def test_ratio_summary_reports_rare_to_abundant_before_and_after_undersampling():
    f = frames((10, 10, 10, 10))
    a = torch.zeros(40, 3)
    a[:30:5, 1] = 1.0  # 6 braking frames among the 30 training rows: 1 : 4
    f.set("action", a)
    s = split_episodes(f, 0.25)
    und = {"abundant_per_rare": 3.0}
    r = ratio_summary(f, s, end_frames(f, s, und), und)
    assert r["candidates"] == 30 and r["kept"] == 6 + 18 and r["target"] == 3.0
    assert r["abundant_per_rare_before"] == 4.0 and r["abundant_per_rare_after"] == 3.0
    off = ratio_summary(f, s, end_frames(f, s, None), None)
    assert off["abundant_per_rare_after"] == off["abundant_per_rare_before"] and off["target"] is None


def test_end_frames_undersampled_and_restricted_to_training_rows(monkeypatch):
    f = frames()
    s = split_episodes(f, 0.25)
    assert torch.equal(end_frames(f, s, None), torch.arange(12))
    seen = {}

    def fake_undersample(fr, candidates, **kw):
        seen.update(kw, candidates=candidates)
        return torch.arange(0, fr.shape[0], 2)  # every other frame, train and val

    monkeypatch.setattr(splits, "undersample_indices", fake_undersample, raising=False)
    got = end_frames(f, s, {"keep": 0.5})
    assert torch.equal(got, torch.arange(0, 12, 2))
    assert seen["keep"] == 0.5 and torch.equal(seen["candidates"], torch.arange(12))
    monkeypatch.setattr(splits, "undersample_indices", lambda fr, candidates, **kw: torch.tensor([13, 15]), raising=False)
    with pytest.raises(ConfigError, match="kept no training frame"):
        end_frames(f, s, {"keep": 0.0})
    monkeypatch.undo()
    real = end_frames(f, s, {"abundant_per_rare": 1.0})  # the dataset's own undersampler
    assert real.numel() <= 12 and int(real.max()) < 12
    with pytest.raises(ConfigError, match="data.undersample: .*unexpected keyword"):
        end_frames(f, s, {"bogus": 1})


@pytest.mark.parametrize("method,n_s,key", [("semi", 4, "latent"), ("oreo", 1, "pixels"), ("cnn", 1, "pixels")])
def test_make_sampler_per_method(method, n_s, key):
    smp = make_sampler(frames(), method, 4, torch.arange(10))
    b = smp.sample(3)
    assert smp.n_s == n_s and b.get(key).shape[1] == n_s and "action" in b.keys()


def test_configs_from_sections():
    vq = vqvae_train_config({"model": {"num_codes": 8, "embedding_dim": 4}, "train": {"steps": 3}}, seed=7)
    assert (vq.steps, vq.seed, vq.vqvae["num_codes"], vq.vqvae["hidden_channels"]) == (3, 7, 8, 64)
    model = VQVAE(num_codes=8, embedding_dim=4, hidden_channels=8, num_res_blocks=0)
    node = {"net": {"compressor": [16]}, "cnn": {"channels": [4]}, "train": {"steps": 2, "lr": 1e-3}}
    semi = policy_train_config(node, method="semi", n_s=3, seed=1, vqvae=model, image_size=(32, 32))
    assert semi.policy == {"compressor": [16], "latent_shape": [4, 8, 8], "n_s": 3}
    assert (semi.num_codes, semi.method, semi.steps) == (8, "semi", 2)
    oreo = policy_train_config(node, method="oreo", n_s=3, seed=1, vqvae=model, image_size=(32, 32))
    assert "n_s" not in oreo.policy
    cnn = policy_train_config(node, method="cnn", n_s=3, seed=1, vqvae=None, image_size=(32, 32))
    assert cnn.policy == {"channels": [4], "image_size": [32, 32]}
    with pytest.raises(ConfigError, match="needs|reads VQ-VAE latents"):
        policy_train_config(node, method="sw", n_s=4, seed=1, vqvae=None, image_size=(32, 32))
    with pytest.raises(ConfigError, match="vqvae.train.stepz"):
        vqvae_train_config({"model": {}, "train": {"stepz": 3}}, seed=0)
    with pytest.raises(ConfigError, match="n_s must be an int >= 1"):
        policy_train_config(node, method="semi", n_s=0, seed=1, vqvae=model, image_size=(32, 32))


def test_save_reconstructions_png(tmp_path):
    model = VQVAE(num_codes=8, embedding_dim=4, hidden_channels=8, num_res_blocks=0)
    p = save_reconstructions(model, torch.randint(0, 256, (3, 3, 16, 16), dtype=torch.uint8), tmp_path / "r.png")
    assert p.read_bytes()[:4] == b"\x89PNG"


def test_release_standstill_brake_zeroes_only_standstill_brakes():
    from semi_torchrl.data.labels import STANDSTILL_SPEED, release_standstill_brake, with_labels

    action = torch.tensor([[0.0, 0.8, 0.1],   # stopped, braking: released
                           [0.0, 0.8, 0.1],   # moving, braking: kept
                           [0.3, 0.0, -0.2],  # stopped, starting off: untouched
                           [0.0, 0.2, 0.0]])  # just below the threshold: released
    speed = torch.tensor([[0.0], [3.0], [0.0], [STANDSTILL_SPEED * 0.99]])
    out = release_standstill_brake(action, speed)
    assert torch.equal(out[:, 1], torch.tensor([0.0, 0.8, 0.0, 0.0]))
    assert torch.equal(out[:, [0, 2]], action[:, [0, 2]]) and action[0, 1] == 0.8  # a copy
    td = TensorDict({"action": action, "speed": speed, "step": torch.arange(4)}, [4])
    assert with_labels(td, "keep") is td
    rel = with_labels(td, "release")
    assert torch.equal(rel["action"], out) and rel["step"] is td["step"] and td["action"][0, 1] == 0.8
    with pytest.raises(ValueError, match="standstill_brake must be one of"):
        with_labels(td, "zero")
    with pytest.raises(ValueError, match=r"action must be \[N, 3\]"):
        release_standstill_brake(action[:, :2], speed)


def test_smooth_pedals_averages_the_next_frames_of_the_same_episode_only():
    from semi_torchrl.data.labels import smooth_pedals, with_labels

    # two episodes of 3 and 2 frames, rows shuffled: the order must not matter
    episode = torch.tensor([1, 0, 0, 1, 0])
    step = torch.tensor([1, 2, 0, 0, 1])
    brake = {(0, 0): 0.0, (0, 1): 0.0, (0, 2): 0.9, (1, 0): 0.6, (1, 1): 0.0}
    action = torch.tensor([[0.3, brake[(int(e), int(s))], -0.5] for e, s in zip(episode, step, strict=True)])
    out = smooth_pedals(action, episode, step, 2)
    want = {(0, 0): 0.0, (0, 1): 0.45, (0, 2): 0.9, (1, 0): 0.3, (1, 1): 0.0}  # ends: fewer frames
    assert torch.allclose(out[:, 1], torch.tensor([want[(int(e), int(s))] for e, s in zip(episode, step, strict=True)]))
    assert torch.allclose(out[:, 0], action[:, 0]) and torch.equal(out[:, 2], action[:, 2])  # steer kept
    assert torch.equal(smooth_pedals(action, episode, step, 1), action)
    td = TensorDict({"action": action, "speed": torch.ones(5, 1), "episode": episode, "step": step}, [5])
    assert with_labels(td) is td
    assert torch.equal(with_labels(td, pedal_horizon=2)["action"], out) and td["action"][1, 1] == 0.9
    with pytest.raises(ValueError, match="pedal_horizon must be an int >= 1"):
        with_labels(td, pedal_horizon=0)


def test_stage_identity_leaves_out_options_at_their_neutral_value():
    """Options added after runs existed (recovery perturbations, standstill brake labels, the
    brake balance) change no stage key while off, so finished runs are still reused; set, they
    are part of the key of the stages they change."""
    from pathlib import Path

    from semi_torchrl.pipeline.config import SemiBCConfig
    from semi_torchrl.pipeline.stages import stage_configs
    from semi_torchrl.utils.config import compose_config

    configs = Path(__file__).resolve().parents[1] / "recipes" / "configs"
    off = stage_configs(compose_config(configs, "semi_bc", ["collect.perturb.prob=0"], schema=SemiBCConfig))
    assert "perturb" not in off["collect"]["collect"]
    assert "standstill_brake" not in off["policy"] and "brake_abundant_per_rare" not in off["policy"]["undersample"]
    assert "pedal_horizon" not in off["policy"]
    on = stage_configs(compose_config(configs, "semi_bc", [
        "collect.perturb.prob=0.02", "data.standstill_brake=release", "data.pedal_horizon=5",
        "data.undersample.brake_abundant_per_rare=3"], schema=SemiBCConfig))
    assert on["collect"]["collect"]["perturb"]["prob"] == 0.02
    assert "brake" not in on["collect"]["collect"]["perturb"]  # no hold-backs: the key from before them
    held = stage_configs(compose_config(configs, "semi_bc", ["collect.perturb.brake=1.0"], schema=SemiBCConfig))
    assert held["collect"]["collect"]["perturb"]["brake"] == 1.0
    assert on["vqvae"]["collect"]["perturb"]["prob"] == 0.02  # downstream stages follow their data
    assert on["policy"]["standstill_brake"] == "release" and on["policy"]["pedal_horizon"] == 5
    assert on["policy"]["undersample"]["brake_abundant_per_rare"] == 3
    assert "standstill_brake" not in on["vqvae"]  # a label option does not retrain the VQ-VAE
    ones = stage_configs(compose_config(configs, "semi_bc", ["vqvae.model.class_weight_scale.route=1.0"],
                                        schema=SemiBCConfig))
    assert "class_weight_scale" not in ones["vqvae"]["vqvae"]["model"]  # all factors 1: the key from before
    route = stage_configs(compose_config(configs, "semi_bc", ["vqvae.model.class_weight_scale.route=1.5"],
                                         schema=SemiBCConfig))
    assert route["vqvae"]["vqvae"]["model"]["class_weight_scale"]["route"] == 1.5
    assert route["policy"]["vqvae"]["model"]["class_weight_scale"]["route"] == 1.5  # downstream follows


def test_main_job_refuses_a_bad_perturbation_before_any_stage_runs():
    from pathlib import Path

    from semi_torchrl.pipeline.config import SemiBCConfig
    from semi_torchrl.pipeline.stages import validate
    from semi_torchrl.utils.config import compose_config

    configs = Path(__file__).resolve().parents[1] / "recipes" / "configs"
    # the range table refuses them as the config is composed (pipeline/ranges.py) ...
    with pytest.raises(ConfigError, match=r"collect\.perturb\.prob=1\.5 is out of range: allowed in \[0, 1\]"):
        compose_config(configs, "semi_bc", ["collect.perturb.prob=1.5"], schema=SemiBCConfig)
    with pytest.raises(ConfigError, match=r"data\.pedal_horizon=0 is out of range: allowed >= 1"):
        compose_config(configs, "semi_bc", ["data.pedal_horizon=0"], schema=SemiBCConfig)
    # ... and validate, for a config built in code (table2's runs), checks them again
    cfg = compose_config(configs, "semi_bc", [], schema=SemiBCConfig)
    cfg.collect.perturb.prob = 1.5
    with pytest.raises(ConfigError, match=r"collect\.perturb\.prob=1\.5 is out of range"):
        validate(cfg)
