"""The expert's privileged state: recorded by the env and in datasets, and the policy's
optional auxiliary head that learns to predict it (``policy.train.aux_weight``)."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from semi_torchrl.data.sequences import SequenceSampler
from semi_torchrl.data.storage import DatasetWriter
from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.expert import EXPERT_STATE, EXPERT_STATE_DIM, privileged_features
from semi_torchrl.methods import make_policy
from semi_torchrl.modules.policy import AUX_KEY
from semi_torchrl.objectives.bc import SEMIBCLoss
from semi_torchrl.trainers import load_policy, train_policy
from semi_torchrl.trainers.bc import PolicyTrainConfig, _policy_val

LAT = (4, 4, 4)
POLICY = dict(latent_shape=LAT, compressor=(16,), head_hidden=(8,))


def test_privileged_features_scale_and_flags():
    assert EXPERT_STATE_DIM == len(EXPERT_STATE) == 9
    assert not privileged_features(()).any()  # before the first command
    f = privileged_features((7.0, 35.0, 5.0, None, 10.0, 14.0))  # a leader 35 m ahead, no yield
    d = dict(zip(EXPERT_STATE, f.tolist(), strict=True))
    assert d["speed"] == pytest.approx(0.5) and d["leader_gap"] == pytest.approx(0.5)
    assert d["closing_speed"] == pytest.approx(2.0 / 14) and d["no_leader"] == 0.0
    assert d["yield_gap"] == 1.0 and d["no_yield"] == 1.0
    free = dict(zip(EXPERT_STATE, privileged_features((7.0, None, 0.0, 12.0, 10.0, 14.0)).tolist(), strict=True))
    assert free["no_leader"] == 1.0 and free["closing_speed"] == 0.0 and free["leader_gap"] == 1.0
    assert f.dtype == np.float32


def test_env_writes_the_expert_state_it_acted_on():
    env = DrivingEnv("central", expert=True, max_steps=20, bev_size=16)
    obs, _ = env.reset(seed=9001)
    assert env.observation_space["expert_state"].shape == (EXPERT_STATE_DIM,)
    for _ in range(10):
        assert np.array_equal(obs["expert_state"], env.expert.state())
        assert obs["expert_state"][0] == pytest.approx(obs["speed"][0] / 14, rel=1e-5)
        obs, *_ = env.step(obs["expert_action"])
    assert "expert_state" not in DrivingEnv("central", bev_size=16).observation_space.spaces


def _rows(n, state=True):
    td = {"pixels": torch.zeros(n, 3, 4, 4, dtype=torch.uint8), "speed": torch.zeros(n, 1),
          "action": torch.zeros(n, 3), "episode": torch.zeros(n, dtype=torch.long), "step": torch.arange(n),
          **{k: torch.zeros(n, 1, dtype=torch.bool) for k in ("done", "terminated", "truncated", "collision")},
          "route_heading_error": torch.zeros(n, 1), "route_lateral_offset": torch.zeros(n, 1),
          "town": torch.zeros(n, dtype=torch.long)}
    if state:
        td["expert_state"] = torch.ones(n, EXPERT_STATE_DIM)
    return TensorDict(td, [n])


def test_writer_takes_the_optional_state_but_one_layout_per_dataset(tmp_path):
    cfg = {"towns": ["central"], "frames": 20, "seed": 0, "noise": 0.0, "episode_len": 5, "env_options": {}}
    w = DatasetWriter(tmp_path / "a", cfg, max_episode_len=5)
    w.commit_episode(_rows(5), episode_seed=1)
    with pytest.raises(ValueError, match="this dataset's frames hold"):
        w.commit_episode(_rows(5, state=False), episode_seed=2)
    plain = DatasetWriter(tmp_path / "b", cfg, max_episode_len=5)  # manual driving records none
    plain.commit_episode(_rows(5, state=False), episode_seed=1)
    bad = _rows(5).set("extra", torch.zeros(5))
    with pytest.raises(ValueError, match="optionally"):
        plain.commit_episode(bad, episode_seed=2)


def _batch(n=6, masks=None):
    g = torch.Generator().manual_seed(0)
    lead = (n,) if masks is None else (n, masks)
    return TensorDict({"masked_latent": torch.randn(*lead, 4, *LAT, generator=g),
                       "speed": torch.rand(*lead, 1, generator=g), "action": torch.rand(*lead, 3, generator=g),
                       "expert_state": torch.rand(*lead, EXPERT_STATE_DIM, generator=g)}, list(lead))


def test_aux_loss_adds_the_weighted_state_mse():
    torch.manual_seed(0)
    policy = make_policy("semi", n_s=4, aux_dim=EXPERT_STATE_DIM, **POLICY)
    assert policy.out_keys == ["action", AUX_KEY]
    batch = _batch(masks=2)  # a masked batch: every entry carries the num_masks dim
    out = SEMIBCLoss(policy, aux_weight=0.5)(batch.clone()).detach()
    with torch.no_grad():
        pred = policy(batch.clone())
    aux = ((pred[AUX_KEY] - batch["expert_state"]) ** 2).mean()
    eq2 = ((pred["action"] - batch["action"]) ** 2).reshape(-1, 3).mean(0).sum()
    assert float(out["loss_aux"]) == pytest.approx(float(aux), rel=1e-5)
    assert float(out["loss"]) == pytest.approx(float(eq2 + 0.5 * aux), rel=1e-5)
    off = SEMIBCLoss(policy)(batch.clone()).detach()  # weight 0: Eq. 2 alone, no aux entry
    assert "loss_aux" not in off.keys() and float(off["loss"]) == pytest.approx(float(eq2), rel=1e-5)


def test_aux_misconfigurations_fail_clearly():
    plain = make_policy("semi", n_s=4, **POLICY)
    with pytest.raises(ValueError, match="auxiliary state head"):
        SEMIBCLoss(plain, aux_weight=1.0)
    with pytest.raises(ValueError, match="aux_weight must be"):
        SEMIBCLoss(plain, aux_weight=-1.0)
    headed = make_policy("semi", n_s=4, aux_dim=EXPERT_STATE_DIM, **POLICY)
    with pytest.raises(KeyError, match="expert_state"):
        SEMIBCLoss(headed, aux_weight=1.0)(_batch().exclude("expert_state"))
    with pytest.raises(ValueError, match="aux_weight must be"):
        PolicyTrainConfig(aux_weight=float("nan"))
    with pytest.raises(ValueError, match="latent policy"):
        PolicyTrainConfig(method="cnn", aux_weight=1.0)
    with pytest.raises(ValueError, match="aux_dim"):
        make_policy("semi", n_s=4, aux_dim=-2, **POLICY)


def _sampler(ends=None):
    g = torch.Generator().manual_seed(0)
    n = 40
    td = TensorDict({"latent": torch.randn(n, *LAT, generator=g), "codes": torch.randint(0, 8, (n, 4, 4), generator=g),
                     "speed": torch.rand(n, 1, generator=g), "action": torch.rand(n, 3, generator=g),
                     "expert_state": torch.rand(n, EXPERT_STATE_DIM, generator=g),
                     "episode": torch.arange(n) // 10, "step": torch.arange(n) % 10}, [n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
    rb.extend(td)
    return SequenceSampler(rb, 4, end_indices=ends, seq_keys=("latent", "codes"),
                           last_keys=("speed", "action", "expert_state"))


def test_training_with_the_aux_head_logs_it_reloads_it_and_validates_on_eq2(tmp_path):
    cfg = dict(method="semi", steps=4, batch_size=4, lr=1e-3, num_codes=8, ckpt_every=2, val_every=2,
               policy=POLICY, aux_weight=1.0)
    val = _sampler(torch.arange(20, 40))
    policy, hist = train_policy(_sampler(), cfg, tmp_path, val_source=val, logger=None)
    assert all(h["loss_aux"] > 0 for h in hist)
    assert all(h["loss"] > h["loss_throttle"] + h["loss_brake"] + h["loss_steer"] for h in hist)
    loaded = load_policy(tmp_path / "policy_semi.pt", "semi", which="last")
    assert loaded.out_keys == ["action", AUX_KEY] and loaded.module.aux_dim == EXPERT_STATE_DIM
    rec = _policy_val(SEMIBCLoss(policy, aux_weight=1.0), policy, val, torch.arange(20, 40), "semi")
    heads = rec["val_loss_throttle"] + rec["val_loss_brake"] + rec["val_loss_steer"]
    assert rec["val_loss"] == pytest.approx(heads, rel=1e-5) and rec["val_loss_aux"] > 0  # Eq. 2 picks
    # evaluation reads `latent` and writes the action (the aux output rides along, unread)
    td = val.gather(torch.arange(30, 32))
    out = loaded.with_latent_key("latent")(td)
    assert out["action"].shape == (2, 3) and out[AUX_KEY].shape == (2, EXPERT_STATE_DIM)


def test_the_pipeline_joins_the_state_row_for_row_or_says_to_recollect():
    from semi_torchrl.pipeline.training import _join_expert_state
    from semi_torchrl.utils.config import ConfigError

    frames = _rows(5)
    latents = TensorDict({"latent": torch.randn(5, *LAT), "episode": frames["episode"], "step": frames["step"]}, [5])
    joined = _join_expert_state(frames, latents)
    assert joined["expert_state"] is frames["expert_state"] and "latent" in joined.keys()  # views, no copy
    with pytest.raises(ConfigError, match="re-collect"):
        _join_expert_state(_rows(5, state=False), latents)
    with pytest.raises(ConfigError, match="row-aligned"):
        _join_expert_state(_rows(5), latents[:4])
