"""Recovery perturbations of the collection's executed action (semi_torchrl/data/dart.py)."""

import numpy as np
import pytest
import torch

from semi_torchrl import data as ds
from semi_torchrl.data.dart import Perturbation, _CollectAction, make_collect_policy
from semi_torchrl.data.sequences import frames_view
from semi_torchrl.envs.driving_env import DrivingEnv


def tiny(path, frames=8, seed=3, **kw):  # as tests/test_dataset.py: 8-frame episodes, small BEV
    return ds.collect(path, frames=frames, seed=seed, progress=False, env_options={"bev_size": 32},
                      episode_len=8, frames_per_batch=16, **kw)


def rows(path):
    return frames_view(ds.load_dataset(path)[0]).select(*ds.FRAME_KEYS).to_tensordict()


def test_perturbation_windows_are_a_function_of_seed_episode_step():
    p = Perturbation(prob=0.05, steps=6, throttle=0.5, steer=0.2)
    signs = [p.sign(0, 3, s) for s in range(2000)]
    assert signs == [p.sign(0, 3, s) for s in range(2000)]  # no state: the same every call
    on = [s != 0 for s in signs]
    share = sum(on) / len(on)
    # start chance 5 %, 6 frames each: about 1 - 0.95^6 = 26 % of frames are perturbed
    assert 0.18 < share < 0.34, share
    # every window lasts at least `steps` frames (overlapping starts merge into longer runs)
    runs, cur = [], 0
    for x in on + [False]:
        if x:
            cur += 1
        elif cur:
            runs.append(cur)
            cur = 0
    assert min(runs[:-1]) >= 6
    assert {s for s in signs if s} == {-1, 1}
    assert signs != [p.sign(1, 3, s) for s in range(2000)]  # another seed, other windows
    assert all(Perturbation().sign(0, 3, s) == 0 for s in range(100))  # prob 0: off


def test_perturbed_action_releases_the_brake_and_adds_throttle():
    p = Perturbation(prob=1.0, steps=1, throttle=0.5, steer=0.3)
    pol = _CollectAction(0.0, 0, p)
    expert = torch.tensor([[0.2, 0.0, 0.1], [0.0, 1.0, -0.9]])
    ep, st = torch.tensor([[1], [1]]), torch.tensor([[5], [6]])
    out = pol(expert, ep, st)
    assert torch.allclose(out[:, 0], torch.tensor([0.7, 0.5]))
    assert torch.equal(out[:, 1], torch.zeros(2))
    signs = torch.tensor([p.sign(0, 1, 5), p.sign(0, 1, 6)], dtype=torch.float32)
    assert torch.allclose(out[:, 2], (expert[:, 2] + 0.3 * signs).clamp(-1, 1))
    # off: the expert's action unchanged (noise 0 and no perturbation is the plain expert)
    assert torch.equal(_CollectAction(0.0, 0, Perturbation())(expert, ep, st), expert)


def test_hold_backs_release_the_throttle_and_brake_for_half_the_perturbations():
    p = Perturbation(prob=0.05, steps=6, throttle=0.5, steer=0.0, brake=0.8)
    on = [s for s in range(3000) if p.sign(0, 2, s)]
    held = [s for s in on if p.holds_back(0, 2, s)]
    assert 0.3 < len(held) / len(on) < 0.7, (len(held), len(on))
    # a hold-back: throttle 0, brake at least `brake` (kept when the expert brakes harder)
    pol, expert = _CollectAction(0.0, 0, p), torch.tensor([[0.6, 0.0, 0.1], [0.1, 0.9, 0.0]])
    s = held[0]
    out = pol(expert, torch.tensor([[2], [2]]), torch.tensor([[s], [s]]))
    assert torch.allclose(out, torch.tensor([[0.0, 0.8, 0.1], [0.0, 0.9, 0.0]]))
    push = next(x for x in on if not p.holds_back(0, 2, x))
    out = pol(expert[:1], torch.tensor([[2]]), torch.tensor([[push]]))
    assert torch.allclose(out, torch.tensor([[1.0, 0.0, 0.1]]))
    # brake 0 (the default): no hold-backs, and the dataset config has no `brake` key
    assert not any(Perturbation(prob=0.05, steps=6).holds_back(0, 2, x) for x in on)
    assert "brake" not in Perturbation(prob=0.05).to_config()
    assert p.to_config()["brake"] == 0.8


@pytest.mark.parametrize("bad, match", [
    ({"prob": 1.5}, "perturb.prob"), ({"steps": 0}, "perturb.steps"), ({"throttle": -0.1}, "perturb.throttle"),
    ({"brake": 1.5}, "perturb.brake"),
    ({"rate": 0.1}, "unknown keys"),
])
def test_bad_perturbation_is_a_clear_error(bad, match):
    with pytest.raises(ValueError, match=match):
        Perturbation.from_config(bad)


def test_perturbed_dataset_keeps_clean_labels_and_records_its_config(tmp_path):
    perturb = {"prob": 0.5, "steps": 4, "throttle": 0.8, "steer": 0.0}
    info = tiny(tmp_path / "p", frames=8, perturb=perturb)
    assert info.config["perturb"] == perturb
    tiny(tmp_path / "c", frames=8)
    assert "perturb" not in ds.load_dataset(tmp_path / "c")[1].config  # off: the old config
    p, c = rows(tmp_path / "p"), rows(tmp_path / "c")
    assert torch.equal(p["pixels"][0], c["pixels"][0])
    assert not torch.equal(p["speed"], c["speed"])  # the perturbation moved the car ...
    # ... and each label is the expert's own command for the state reached, replayed here
    env = DrivingEnv("central", expert=True, bev_size=32, max_steps=8)
    obs, _ = env.reset(seed=ds.episode_seed(3, 0))
    executed_any = False
    for t in range(8):
        assert np.array_equal(p["action"][t].numpy(), obs["expert_action"])
        executed = make_collect_policy(0.0, 3, perturb).module(
            torch.as_tensor(obs["expert_action"])[None], torch.tensor([[0]]), torch.tensor([[t]]))[0]
        executed_any |= not np.allclose(executed.numpy(), obs["expert_action"])
        obs, *_ = env.step(executed.numpy())
    assert executed_any
