"""BEV geometry: ego placement, heading-up rotation, colours, route, confounder."""

import numpy as np
import pytest
from highway_env.road.lane import StraightLane

from semi_torchrl.envs.bev import (
    BRAKE_LIGHT,
    COLOURS,
    EGO,
    ROAD,
    ROUTE,
    VEHICLE,
    BEVRasteriser,
    VehicleBox,
)
from semi_torchrl.envs.driving_env import BRAKE_LIGHT_THRESHOLD, DrivingEnv

SIZE, MPP = 64, 0.75


def _lanes(heading_deg: float):
    """Two parallel 4 m lanes, 200 m long, starting at the origin, pointing ``heading_deg``."""
    h = np.deg2rad(heading_deg)
    d, lat = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    return [StraightLane(lat * 4 * i, lat * 4 * i + 200 * d, width=4.0) for i in range(2)], d, lat


@pytest.mark.parametrize("heading_deg", [0.0, 90.0, -135.0, 30.0])
def test_heading_up_ego_and_vehicle_ahead(heading_deg):
    lanes, d, lat = _lanes(heading_deg)
    bev = BEVRasteriser(lanes, size=SIZE, meters_per_pixel=MPP)
    bev.set_route([lanes[0]])
    h = np.deg2rad(heading_deg)
    ego_pos = 50 * d
    ego = VehicleBox(*ego_pos, h, 5.0, 2.0)
    ahead = VehicleBox(*(ego_pos + 15 * d), h, 5.0, 2.0)  # 15 m ahead, same lane
    right = VehicleBox(*(ego_pos + 4 * lat), h, 5.0, 2.0)  # next lane: on the ego's right
    cls = bev.classes(ego, [ahead, right])
    ego_row, mid = int(0.75 * SIZE), SIZE // 2
    # Ego at the expected pixels: centred columns, three quarters down.
    assert (cls[ego_row - 2 : ego_row + 2, mid - 1 : mid + 1] == EGO).all()
    rows, cols = np.nonzero(cls == EGO)
    assert rows.max() - rows.min() + 1 == pytest.approx(5.0 / MPP, abs=1.5)  # long axis vertical
    assert cols.max() - cols.min() + 1 == pytest.approx(2.0 / MPP, abs=1.5)
    # The vehicle ahead is straight up, 15 m / MPP pixels above the ego, whatever the heading.
    r_ahead = ego_row - int(round(15 / MPP))
    assert (cls[r_ahead - 1 : r_ahead + 1, mid - 1 : mid + 1] == VEHICLE).all()
    # highway-env's y axis points down: the lateral +4 m lane is on the ego's right.
    c_right = mid + int(round(4 / MPP))
    assert (cls[ego_row - 1 : ego_row + 1, c_right - 1 : c_right + 1] == VEHICLE).all()
    # The route (lane 0) is blue under and ahead of the ego; lane 1 is plain road.
    assert cls[10, mid] == ROUTE
    assert cls[10, c_right] == ROAD
    # Most of the view is ahead of the ego.
    assert ego_row > SIZE / 2


def test_colours_are_the_papers():
    lanes, d, _ = _lanes(0.0)
    bev = BEVRasteriser(lanes, size=SIZE, meters_per_pixel=MPP)
    bev.set_route([lanes[0]])
    ego = VehicleBox(50.0, 0.0, 0.0, 5.0, 2.0)
    img = bev.render(ego, [VehicleBox(65.0, 0.0, 0.0, 5.0, 2.0)])
    assert img.dtype == np.uint8 and img.shape == (3, SIZE, SIZE)
    ego_row, mid = int(0.75 * SIZE), SIZE // 2
    assert tuple(img[:, ego_row, mid]) == COLOURS["ego"] == (255, 0, 0)
    assert tuple(img[:, ego_row - 20, mid]) == COLOURS["vehicle"] == (0, 255, 0)
    assert tuple(img[:, 5, mid]) == COLOURS["route"] == (0, 0, 255)
    assert tuple(img[:, 0, 0]) == COLOURS["background"]


def test_brake_light_only_when_confounded_and_braking():
    lanes, _, _ = _lanes(0.0)
    bev = BEVRasteriser(lanes, size=SIZE, meters_per_pixel=MPP)
    ego = VehicleBox(50.0, 0.0, 0.0, 5.0, 2.0)
    assert not (bev.classes(ego, [], brake_light=False) == BRAKE_LIGHT).any()
    lit = bev.classes(ego, [], brake_light=True) == BRAKE_LIGHT
    rows, _ = np.nonzero(lit)
    assert lit.sum() >= 4 and rows.min() > int(0.75 * SIZE)  # behind the ego

    def brake_pixels(confounded: bool, brake: float) -> int:
        env = DrivingEnv("rural", bev_size=SIZE, confounded=confounded)
        env.reset(seed=0)
        obs, *_ = env.step([0.0, brake, 0.0])
        return int((obs["pixels"].transpose(1, 2, 0) == COLOURS["brake_light"]).all(-1).sum())

    assert brake_pixels(True, 0.8) > 0
    assert brake_pixels(True, 0.0) == 0
    assert brake_pixels(False, 0.8) == 0


def _lit(obs) -> bool:
    return bool((obs["pixels"].transpose(1, 2, 0) == COLOURS["brake_light"]).all(-1).any())


def test_expert_light_shows_the_expert_command_not_the_executed_action():
    """light_source="expert" (a confounded collection): the lamp shows the expert's label of the
    previous frame, whatever was executed, so DART noise on the brake never lights it."""
    env = DrivingEnv("central", bev_size=SIZE, confounded=True, light_source="expert", expert=True)
    obs, _ = env.reset(seed=2)  # the expert brakes from frame 21 on this route
    seen = set()
    for t in range(150):  # the expert drives, but its brakes are released and it brakes when it would not
        label = float(obs["expert_action"][1])
        action = obs["expert_action"].copy()
        action[1] = 0.0 if label > BRAKE_LIGHT_THRESHOLD else 0.3 if t % 10 == 0 else action[1]
        obs, _, term, _, _ = env.step(action)
        assert _lit(obs) == (label > BRAKE_LIGHT_THRESHOLD), t
        seen.add((_lit(obs), float(action[1]) > BRAKE_LIGHT_THRESHOLD))
        if term:
            break
    assert {(True, False), (False, True)} <= seen  # lit without an executed brake, and the reverse


def test_light_source_is_checked():
    with pytest.raises(ValueError, match="light_source must be one of action, expert, got 'executed'"):
        DrivingEnv("rural", bev_size=SIZE, confounded=True, light_source="executed")
    with pytest.raises(ValueError, match="needs expert=True"):
        DrivingEnv("rural", bev_size=SIZE, confounded=True, light_source="expert")


def test_a_car_started_braked_is_lit_first_and_the_clean_suite_sees_no_difference():
    """start_braked: the previous command at reset is a full brake, so the confounded light is
    lit on the first frame and goes out once the driver releases; without the light the option
    changes nothing the policy sees."""
    for source, expert in (("action", False), ("expert", True)):
        env = DrivingEnv("central", bev_size=SIZE, confounded=True, light_source=source, expert=expert,
                         start_braked=True)
        obs, _ = env.reset(seed=3)
        assert _lit(obs)
        label = float(obs["expert_action"][1]) if expert else 0.0  # what lights the next frame
        obs, *_ = env.step([0.5, 0.0, 0.0])
        assert _lit(obs) == (label > BRAKE_LIGHT_THRESHOLD)
        env.close()
    runs = []
    for braked in (False, True):
        env = DrivingEnv("central", bev_size=SIZE, start_braked=braked)
        obs, _ = env.reset(seed=3)
        frames = [obs["pixels"]] + [env.step([0.4, 0.0, 0.0])[0]["pixels"] for _ in range(5)]
        runs.append(np.stack(frames))
    np.testing.assert_array_equal(*runs)
    with pytest.raises(ValueError, match="start_braked must be true or false, got 'yes'"):
        DrivingEnv("rural", bev_size=SIZE, start_braked="yes")


def test_env_bev_shows_route_ego_and_road():
    env = DrivingEnv("central", bev_size=SIZE)
    obs, _ = env.reset(seed=0)
    img = obs["pixels"].transpose(1, 2, 0)
    for name in ("ego", "route", "road"):
        assert (img == COLOURS[name]).all(-1).sum() > 5, name
