"""The town suite and the TorchRL env: registry, seeds, action mapping, specs, routes, infractions."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from semi_torchrl import TOWNS, eval_route_seeds, eval_towns, make_env, train_towns
from semi_torchrl.envs.action import (
    ACCEL_MAX,
    BRAKE_MAX,
    DRAG,
    ROLLING,
    STEER_MAX,
    action_to_controls,
    controls_to_action,
    resistance,
)
from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.towns import EVAL_SEED_BASE, check_collection_seed, get_town


def test_registry_has_train_and_five_eval_towns_with_descriptions():
    assert len(train_towns()) >= 1
    assert len(eval_towns()) >= 5
    for name, town in TOWNS.items():
        assert town.name == name and town.description.strip()
        assert isinstance(town.train, bool) and isinstance(town.eval, bool)
    assert train_towns() == ["central"]  # the richest town, like the paper's Town03
    assert "central" in eval_towns()  # evaluated on its own routes too


def test_unknown_town_lists_valid_towns():
    with pytest.raises(ValueError, match="central") as e:
        get_town("town03")
    assert "town03" in str(e.value)
    with pytest.raises(ValueError, match="valid towns"):
        make_env("nowhere", seed=0)


def test_eval_routes_are_fixed_and_refused_for_collection():
    for town in eval_towns():
        seeds = eval_route_seeds(town)
        assert len(seeds) >= 10 and seeds == eval_route_seeds(town)
        for s in seeds:
            with pytest.raises(ValueError, match="reserved for evaluation"):
                check_collection_seed(s)
    assert check_collection_seed(0) == 0
    with pytest.raises(ValueError, match="reserved"):
        make_env("central", seed=EVAL_SEED_BASE + 3, split="collect")
    with pytest.raises(ValueError, match="evaluation route seed"):
        make_env("central", seed=5, split="eval")


def test_action_mapping_and_inverse():
    assert action_to_controls(np.array([1.0, 0.0, 0.0])) == (ACCEL_MAX, 0.0)
    assert action_to_controls(np.array([0.0, 1.0, 0.0])) == (-BRAKE_MAX, 0.0)
    acc, steer = action_to_controls(np.array([0.5, 0.25, -1.0]))
    assert acc == pytest.approx(0.5 * ACCEL_MAX - 0.25 * BRAKE_MAX) and steer == pytest.approx(-STEER_MAX)
    np.testing.assert_allclose(controls_to_action(2.0, STEER_MAX / 2), [2.0 / ACCEL_MAX, 0.0, 0.5])
    np.testing.assert_allclose(controls_to_action(-4.0, 0.0), [0.0, 0.5, 0.0])
    np.testing.assert_allclose(controls_to_action(100.0, -10.0), [1.0, 0.0, -1.0])  # clipped


def test_driving_resistance_bounds_a_small_throttle_and_the_expert_compensates():
    """A held throttle (the learned policies over-throttled at cruise) must settle, not run away."""
    assert resistance(0.0) == 0.0 and resistance(-1.0) == 0.0
    assert resistance(0.5) < resistance(1.0) < resistance(10.0)
    # The expert's pedals give the planned net acceleration at any speed.
    for speed, acc in ((8.0, 0.0), (8.0, 1.0), (12.0, -2.0)):
        thr, brk, _ = controls_to_action(acc, 0.0, speed=speed)
        net, _ = action_to_controls(np.array([thr, brk, 0.0]))
        assert net - resistance(speed) == pytest.approx(acc, abs=1e-5)
    env = DrivingEnv("rural", bev_size=32, density=0.0)
    env.reset(seed=1)
    ego = env.ego  # the vehicle model alone: 90 s of a held 0.2 throttle, no road to leave
    ego.action = {"acceleration": action_to_controls(np.array([0.2, 0.0, 0.0]))[0], "steering": 0.0}
    for _ in range(90 * 15):
        ego.step(1 / 15)
    assert ego.speed == pytest.approx((0.2 * ACCEL_MAX - ROLLING) / DRAG, rel=0.02)  # 6.9 m/s
    env.reset(seed=1)
    env.ego.speed = v0 = 10.0
    for _ in range(10):  # coasting for 2 s slows the car down
        env.step([0.0, 0.0, 0.0])
    assert env.ego.speed < v0 - 1.0


def test_out_of_range_actions_are_clipped_and_counted_nan_raises():
    env = DrivingEnv("rural", bev_size=32)
    env.reset(seed=1)
    obs, *_ = env.step([2.0, -1.0, 0.0])
    assert env.num_clipped_actions == 1 and bool(obs["action_clipped"][0])
    obs, *_ = env.step([0.5, 0.0, 0.0])
    assert env.num_clipped_actions == 1 and not bool(obs["action_clipped"][0])
    with pytest.raises(ValueError, match="finite"):
        env.step([np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="3 entries"):
        env.step([0.0, 0.0])


def test_braking_never_drives_backwards():
    env = DrivingEnv("rural", bev_size=32)
    obs, _ = env.reset(seed=2)
    for _ in range(40):
        obs, _, term, trunc, _ = env.step([0.0, 1.0, 0.0])
        assert obs["speed"][0] >= 0.0
    assert obs["speed"][0] == 0.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"bev_size": 8}, "bev size"),
        ({"bev_size": 64.5}, "bev size"),
        ({"policy_frequency": 4}, "multiple of"),
        ({"policy_frequency": 0}, "positive int"),
        ({"max_steps": 0}, "max_steps"),
        ({"density": -1.0}, "density"),
        ({"density": 5.0}, "density"),
        ({"blocked_after_s": 0}, "blocked_after_s"),
        ({"meters_per_pixel": 0.0}, "meters_per_pixel"),
    ],
)
def test_bad_options_raise_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DrivingEnv("central", **kwargs)


@pytest.mark.parametrize("seed", [-1, 2**31, "3", 1.5])
def test_bad_seeds_raise(seed):
    with pytest.raises(ValueError, match="seed"):
        make_env("central", seed=seed)


@pytest.mark.parametrize("town", sorted(TOWNS))
def test_check_env_specs_and_route_for_every_town(town):
    env = make_env(town, seed=7, bev_size=32, expert=True)
    check_env_specs(env)
    base = env.env
    assert base.route and base.ego.lane_index[:2] in [r[:2] for r in base.route]
    assert base.route_length > 200.0  # a chain of destinations, extended as the ego advances
    td = env.rollout(15, break_when_any_done=False)
    for key in ("collision", "crashed", "offroad", "blocked", "speed", "route_heading_error",
                "route_lateral_offset", "route_distance", "speed_limit", "traffic_speed"):
        assert key in td.keys() and ("next", key) in td.keys(True)
    assert td["next", "collision"].dtype == torch.bool
    assert td["pixels"].dtype == torch.uint8 and td["pixels"].shape[-3:] == (3, 32, 32)
    assert float(td["route_distance"][0]) == 0.0
    # DictObsEnv reads entries without spec encoding: every one must already match its
    # spec's dtype and shape, and a later step must not overwrite an earlier step's tensors
    spec = env.full_observation_spec
    for key in spec.keys(True, True):
        assert td["next", key].dtype == spec[key].dtype and td["next", key].shape[1:] == spec[key].shape, key
    first = env.rand_step(env.reset())["next"]
    kept = first.clone()
    env.rand_step(first.clone())
    assert (first == kept).all()


@pytest.mark.parametrize("town", sorted(TOWNS))
def test_expert_follows_the_route_in_every_town(town):
    env = DrivingEnv(town, bev_size=32, expert=True, max_steps=80)
    obs, _ = env.reset(seed=11)
    limits = set()
    for _ in range(80):
        obs, _, term, trunc, _ = env.step(obs["expert_action"])
        assert abs(obs["route_lateral_offset"][0]) < 3.0
        limits.add(round(float(obs["speed_limit"][0]), 2))
        if term or trunc:
            break
    assert not term, f"expert collided in {town}"
    assert obs["route_distance"][0] > 30.0  # 16 s from rest, junctions included
    assert max(limits) <= 13.9  # one urban regime: ≤ 50 km/h everywhere


def test_route_is_extended_so_a_test_never_runs_out_of_road(monkeypatch):
    import semi_torchrl.envs.route as de

    monkeypatch.setattr(de, "ROUTE_LOOKAHEAD", 60.0)  # extend often within a short test
    env = DrivingEnv("village", bev_size=32, expert=True, max_steps=400)
    obs, _ = env.reset(seed=EVAL_SEED_BASE + 1)
    first_length = env.route_length
    for _ in range(400):
        obs, _, term, trunc, _ = env.step(obs["expert_action"])
        assert env.route_length - env._distance_along() - env._dist0 >= 60.0
        if term or trunc:
            break
    assert trunc and not term  # the cap ends the test, not the route
    assert env.route_length >= first_length
    monkeypatch.setattr(de, "ROUTE_LOOKAHEAD", 3000.0)  # a chain of several random destinations
    env.reset(seed=EVAL_SEED_BASE + 1)
    assert env.route_length >= 3000.0 and len({r[:2] for r in env.route}) > 10


def test_standing_still_on_a_free_road_ends_the_test_as_agent_blocked():
    env = DrivingEnv("rural", bev_size=32, density=0.0, blocked_after_s=4.0)
    obs, _ = env.reset(seed=3)
    frames = 0
    for _ in range(40):
        obs, _, term, trunc, info = env.step([0.0, 1.0, 0.0])
        frames += 1
        if term:
            break
    assert term and info["blocked"] and bool(obs["blocked"][0]) and not bool(obs["collision"][0])
    assert frames == 20  # 4 s at 5 Hz
    assert float(obs["route_distance"][0]) == 0.0


def test_leaving_the_road_is_an_offroad_collision():
    env = DrivingEnv("rural", bev_size=32, density=0.0)
    obs, _ = env.reset(seed=4)
    for _ in range(100):
        obs, _, term, trunc, info = env.step([1.0, 0.0, 1.0])  # full throttle, full right
        if term:
            break
    assert term and info["offroad"] and bool(obs["offroad"][0]) and bool(obs["collision"][0])
    assert not info["crashed"]


def test_same_seed_same_traffic_different_seed_differs():
    def run(seed):
        env = make_env("central", seed=seed, bev_size=32)

        def policy(td):
            return td.set("action", torch.tensor([0.3, 0.0, 0.0]))

        return env.rollout(10, policy, break_when_any_done=False)["next", "pixels"]

    a, b, c = run(3), run(3), run(4)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_seeded_first_episode_is_reproduced_by_rollout_reset():
    env = make_env("village", seed=EVAL_SEED_BASE, bev_size=32)
    first = env.rollout(3, break_when_any_done=False)["pixels"][0]
    again = make_env("village", seed=EVAL_SEED_BASE, bev_size=32).reset()["pixels"]
    assert torch.equal(first, again)


def test_episode_cap_truncates():
    env = DrivingEnv("rural", bev_size=32, max_steps=5, expert=True)
    obs, _ = env.reset(seed=0)
    flags = []
    for _ in range(5):
        obs, _, term, trunc, _ = env.step(obs["expert_action"])
        flags.append((term, trunc))
    assert flags[-1] == (False, True) and not any(t or u for t, u in flags[:-1])


def test_traffic_density_option_keeps_a_count_around_the_ego():
    dense = DrivingEnv("grid", bev_size=32, density=1.0)
    sparse = DrivingEnv("grid", bev_size=32, density=0.3)
    dense.reset(seed=0)
    sparse.reset(seed=0)
    assert len(sparse.sim.road.vehicles) < len(dense.sim.road.vehicles) <= 1 + get_town("grid").traffic
    thin = DrivingEnv("central", bev_size=32, density=0.0)
    thin.reset(seed=0)
    assert len(thin.sim.road.vehicles) == 1  # only the ego
    for _ in range(30):  # traffic is topped up as vehicles leave the radius
        dense.step([0.5, 0.0, 0.0])
    assert len(dense.sim.road.vehicles) == 1 + dense.traffic_count


def _rollout_and_collect(env_of, town: str) -> None:
    """Two seeds' expert rollouts of ``town`` differ, on ``env_of(fns)`` (a batched env of the
    two seeds), and a Collector of the town yields its frames."""
    from functools import partial

    from torchrl.collectors import Collector

    from semi_torchrl.envs.expert import make_expert

    benv = env_of([partial(make_env, town, seed=s, bev_size=32, expert=True) for s in (0, 1)])
    try:
        td = benv.rollout(5, make_expert(benv), break_when_any_done=False)
        assert td.batch_size == (2, 5)
        assert not torch.equal(td["pixels"][0], td["pixels"][1])
    finally:
        benv.close()
    env = make_env(town, seed=0, bev_size=32, expert=True)
    coll = Collector(env, make_expert(env), frames_per_batch=8, total_frames=16)
    n = sum(b.numel() for b in coll)
    coll.shutdown()
    assert n == 16


@pytest.mark.slow
def test_parallel_env_and_collector():
    """On worker processes: one town, as each town's env is built in the worker from its name
    alike; every town runs the same rollout serially below."""
    from torchrl.envs import ParallelEnv

    _rollout_and_collect(lambda fns: ParallelEnv(2, fns), "central")


@pytest.mark.parametrize("town", sorted(TOWNS))
def test_serial_env_and_collector(town):
    from torchrl.envs import SerialEnv

    _rollout_and_collect(lambda fns: SerialEnv(2, fns), town)


def test_expert_lane_change_target_belongs_to_its_road():
    """A lane change's target is a full lane index: on the next road it is dropped, not applied.

    (A bare lane number outlived its road and steered the ego into a car beside it, unchecked:
    3 of the expert's 4 crashes in grid on 2500-frame routes.)"""
    env = DrivingEnv("grid", bev_size=32, expert=True, max_steps=400)
    obs, _ = env.reset(seed=EVAL_SEED_BASE + 2)
    net = env.sim.road.network
    for _ in range(400):
        a, b, cur = env.ego.lane_index
        if ">" in a and len(net.graph[a][b]) >= 2 and env.expert.target_lane is None:
            break
        obs, _, term, trunc, _ = env.step(obs["expert_action"])
        assert not (term or trunc)
    ex, other = env.expert, 1 - min(cur, 1)
    here = ex._path()[0]
    ex.target_lane = ("not", "this road", other)  # left over from an earlier road
    assert np.allclose(ex._path()[0], here)  # ignored by the path
    ex._change_lane()
    assert ex.target_lane is None or ex.target_lane[:2] == (a, b)  # and dropped
    ex.target_lane = (a, b, other)  # a change on this road steers towards that lane
    p = ex._path()[8]  # past the bridge from the ego to the other lane
    assert abs(net.get_lane((a, b, other)).local_coordinates(p)[1]) < 0.5
    assert abs(net.get_lane((a, b, cur)).local_coordinates(here)[1]) < 0.5


def test_dict_obs_env_equals_gymwrapper_with_stepcounter():
    """DictObsEnv replaces TransformedEnv(GymWrapper(env), StepCounter()) for speed
    (docs/DESIGN.md, "Towns and environment"):
    the same specs, key for key, and the same seeded rollout, value for value, so no dataset or
    evaluation changes."""
    from tensordict.nn import TensorDictModule
    from torchrl.envs import GymWrapper, StepCounter, TransformedEnv

    from semi_torchrl.envs.torchrl_env import DictObsEnv

    ref = TransformedEnv(GymWrapper(DrivingEnv("village", bev_size=32, expert=True)), StepCounter())
    new = DictObsEnv(DrivingEnv("village", bev_size=32, expert=True))
    for key in ref.observation_spec.keys(True, True):
        assert new.observation_spec[key] == ref.observation_spec[key], key
    assert set(new.observation_spec.keys(True, True)) == set(ref.observation_spec.keys(True, True))
    assert new.full_action_spec == ref.full_action_spec and new.full_reward_spec == ref.full_reward_spec
    assert new.full_done_spec == ref.full_done_spec
    expert = TensorDictModule(lambda a: a, in_keys=["expert_action"], out_keys=["action"])
    ref.set_seed(EVAL_SEED_BASE + 1)
    new.set_seed(EVAL_SEED_BASE + 1)
    a = ref.rollout(40, expert, break_when_any_done=False)
    b = new.rollout(40, expert, break_when_any_done=False)
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    assert int(b["next", "step_count"][-1]) == 40
    with pytest.raises(TypeError, match="gymnasium Dict"):
        DictObsEnv(gym.make("CartPole-v1"))


def test_dict_obs_env_skips_a_post_step_pass_that_would_change_nothing():
    """DictObsEnv skips EnvBase's post-step pass (reward reshape, missing done keys) for speed:
    on every step, the capped last one included, that pass returns the same keys, shapes, dtypes
    and values; with ``run_type_checks`` on, the pass runs."""
    from torchrl.envs import EnvBase

    env = make_env("village", seed=EVAL_SEED_BASE + 2, max_steps=3)
    td = env.reset()
    for _ in range(3):
        out = env._step(td.set("action", torch.zeros(3)))
        ref = EnvBase._step_proc_data(env, out.clone())
        assert env._step_proc_data(out) is out
        assert set(ref.keys(True, True)) == set(out.keys(True, True))
        for key in ref.keys(True, True):
            assert ref[key].dtype == out[key].dtype and torch.equal(ref[key], out[key]), key
        td = out
    assert bool(out["truncated"]) and bool(out["done"]) and not bool(out["terminated"])
    env.run_type_checks = True
    fixed = env._step_proc_data(out.set("reward", torch.tensor(0.5)))  # EnvBase's pass reshapes it
    assert fixed["reward"].shape == (1,) and float(fixed["reward"]) == 0.5
