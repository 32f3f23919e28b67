"""Manual driving with synthetic pygame events (no screen needed)."""

import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
pygame = pytest.importorskip("pygame")

from semi_torchrl import make_env  # noqa: E402
from semi_torchrl.envs.teleop import ManualController, ManualPolicy  # noqa: E402


def key(kind, k):
    return pygame.event.Event(kind, key=k)


def test_keyboard_ramps_and_releases():
    pygame.init()
    c = ManualController(ramp=0.25)
    a = c.update([key(pygame.KEYDOWN, pygame.K_UP)])
    assert a[0] == pytest.approx(0.25) and a[1] == 0.0
    for _ in range(5):
        a = c.update([])
    assert a[0] == pytest.approx(1.0)  # held key saturates
    a = c.update([key(pygame.KEYUP, pygame.K_UP), key(pygame.KEYDOWN, pygame.K_DOWN)])
    assert a[0] == pytest.approx(0.75) and a[1] == pytest.approx(0.25)
    a = c.update([key(pygame.KEYUP, pygame.K_DOWN), key(pygame.KEYDOWN, pygame.K_LEFT)])
    assert a[2] == pytest.approx(-0.25)
    a = c.update([key(pygame.KEYUP, pygame.K_LEFT)])
    assert a[2] == 0.0  # steering re-centres
    assert not c.quit
    c.update([key(pygame.KEYDOWN, pygame.K_ESCAPE)])
    assert c.quit


def test_joystick_axes_map_to_throttle_brake_steer():
    pygame.init()
    c = ManualController()
    a = c.update([pygame.event.Event(pygame.JOYAXISMOTION, axis=1, value=-0.6),
                  pygame.event.Event(pygame.JOYAXISMOTION, axis=0, value=0.5)])
    np.testing.assert_allclose(a, [0.6, 0.0, 0.5], atol=1e-6)
    a = c.update([pygame.event.Event(pygame.JOYAXISMOTION, axis=1, value=0.9)])
    assert a[1] == pytest.approx(0.9) and a[0] == 0.0


def test_manual_policy_drives_a_torchrl_env_from_posted_events():
    pygame.init()
    pygame.display.set_mode((64, 64))
    c = ManualController()
    frames = []
    policy = ManualPolicy(c, render=frames.append)
    pygame.event.post(key(pygame.KEYDOWN, pygame.K_UP))
    env = make_env("rural", seed=0, bev_size=32)
    td = env.rollout(6, policy, break_when_any_done=False)
    assert len(frames) == 6
    throttle = td["action"][:, 0]
    assert throttle[0] > 0 and (throttle[1:] >= throttle[:-1]).all()  # ramping up, key held
    assert td["next", "speed"][-1] > td["speed"][0]
    pygame.quit()


def test_record_teleop_writes_a_loadable_dataset(tmp_path):
    from semi_torchrl.data import load_dataset
    from semi_torchrl.data.teleop import record_teleop

    pygame.init()
    c = ManualController()
    pygame.event.post(key(pygame.KEYDOWN, pygame.K_UP))
    info = record_teleop(tmp_path / "tele", town="central", frames=12, seed=0, controller=c,
                         env_options={"bev_size": 32, "max_steps": 6}, max_episodes=2)
    assert info.frames == 12 and info.episodes == 2
    rb, info2 = load_dataset(tmp_path / "tele")
    frames = rb[:12]
    assert frames["step"].tolist() == list(range(6)) * 2
    assert frames["episode"].tolist() == [0] * 6 + [1] * 6
    assert (frames["action"][:, 0] > 0).all()  # the human's throttle is the label
    assert frames["truncated"][5].item() and frames["truncated"][11].item()
    assert info2.complete
    pygame.quit()


def test_teleop_recipe_rejects_bad_arguments():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "recipes/teleop.py", "speed=3"], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    # one line naming the bad key and the allowed ones (no traceback), before pygame starts
    assert r.stderr.strip().splitlines() == [
        "error: speed: Key 'speed' not in 'TeleopConfig'; allowed: town, out_dir, frames, seed, scale, bev_size"]
