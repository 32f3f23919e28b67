"""Manual driving, like the paper's gamepad demonstrations: keyboard or joystick → action.

The controller keeps its own key/axis state from pygame *events* (not
``pygame.key.get_pressed``), so it can be driven by synthetic events in tests and works the same
with a real window. Keyboard: ↑ throttle, ↓ brake, ←/→ steer (ramped, so a tap is a gentle
command, as with a gamepad trigger), Esc / window close ends the session, Backspace discards
the current episode. Joystick: axis 1 (left stick, vertical) forward = throttle / back = brake,
axis 0 steer.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

RAMP_PER_STEP = 0.25  # how fast a held key moves a command towards its target
STEER_CENTRE_PER_STEP = 0.35


class ManualController:
    """Turns pygame events into ``[throttle, brake, steer]``; one :meth:`update` per env step."""

    def __init__(self, ramp: float = RAMP_PER_STEP, deadzone: float = 0.08) -> None:
        import pygame

        self.pg = pygame
        self.ramp, self.deadzone = ramp, deadzone
        self.held: set[int] = set()
        self.axes: dict[int, float] = {}
        self.action = np.zeros(3, np.float32)
        self.quit = False
        self.discard = False

    def handle(self, event) -> None:
        pg = self.pg
        if event.type == pg.QUIT:
            self.quit = True
        elif event.type == pg.KEYDOWN:
            if event.key == pg.K_ESCAPE:
                self.quit = True
            elif event.key == pg.K_BACKSPACE:
                self.discard = True
            self.held.add(event.key)
        elif event.type == pg.KEYUP:
            self.held.discard(event.key)
        elif event.type == pg.JOYAXISMOTION:
            self.axes[event.axis] = float(event.value)

    def update(self, events=None) -> np.ndarray:
        """Consume pending events (or the given ones) and return the new action."""
        for event in self.pg.event.get() if events is None else events:
            self.handle(event)
        pg = self.pg
        throttle, brake, steer = (float(x) for x in self.action)
        stick_y = self.axes.get(1, 0.0)
        stick_x = self.axes.get(0, 0.0)
        if abs(stick_y) > self.deadzone or abs(stick_x) > self.deadzone:
            throttle, brake = max(-stick_y, 0.0), max(stick_y, 0.0)
            steer = stick_x if abs(stick_x) > self.deadzone else 0.0
        else:
            throttle = min(1.0, throttle + self.ramp) if pg.K_UP in self.held else max(0.0, throttle - self.ramp)
            brake = min(1.0, brake + self.ramp) if pg.K_DOWN in self.held else max(0.0, brake - self.ramp)
            if pg.K_LEFT in self.held and pg.K_RIGHT not in self.held:
                steer = max(-1.0, steer - self.ramp)
            elif pg.K_RIGHT in self.held and pg.K_LEFT not in self.held:
                steer = min(1.0, steer + self.ramp)
            else:
                steer = float(np.sign(steer) * max(0.0, abs(steer) - STEER_CENTRE_PER_STEP))
        self.action = np.array([throttle, brake, steer], np.float32)
        return self.action


class ManualPolicy:
    """A TorchRL-style policy (``td -> td``) writing the controller's command as ``"action"``.

    ``render`` (optional) is called with the observation's BEV first, so the driver sees the
    frame the command is for.
    """

    def __init__(self, controller: ManualController, render=None) -> None:
        self.controller, self.render = controller, render

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if self.render is not None:
            self.render(td.get("pixels"))
        action = torch.as_tensor(self.controller.update()).expand(*td.batch_size, 3).clone()
        return td.set("action", action)


def record_teleop(
    out_dir,
    *,
    town: str = "roundabout",
    frames: int = 5000,
    seed: int = 0,
    controller: ManualController | None = None,
    render=None,
    env_options: dict | None = None,
    max_episodes: int | None = None,
):
    """Drive episodes by hand and commit each finished one to a dataset (same format as
    :func:`semi_torchrl.dataset.collect`, so ``load_dataset`` and training read it unchanged).

    The label of a frame is the *human* command executed there. Episodes use the collection
    seeds of :func:`semi_torchrl.dataset.episode_seed` (never an evaluation route); an episode
    ends at a collision, the cap or route completion; Backspace discards it; Esc stops after
    committing nothing more. Re-running with the same ``out_dir`` continues the dataset.
    """
    import json
    from pathlib import Path

    from tensordict import TensorDict

    from semi_torchrl import __version__
    from semi_torchrl import dataset as ds
    from semi_torchrl.envs import make_env
    from semi_torchrl.towns import get_town

    get_town(town)
    env_options = dict(env_options or {})
    max_len = env_options.get("max_steps") or get_town(town).max_steps
    config = json.loads(json.dumps({"towns": [town], "frames": frames, "seed": seed, "noise": 0.0,
                                    "env_options": env_options, "teleop": True}))
    path = Path(out_dir)
    if (path / ds.METADATA_FILE).exists():
        meta = ds.read_metadata(path)
        ds._check_config(path, meta, config)
    elif path.exists() and any(path.iterdir()):
        raise ValueError(f"{path} exists, is not empty and is not a dataset; refusing to write into it")
    else:
        path.mkdir(parents=True, exist_ok=True)
        meta = {"format": ds.FORMAT, "format_version": ds.FORMAT_VERSION, "package_version": __version__,
                "code": ds.code_fingerprint(), "towns": [town], "seed": seed, "config": config,
                "capacity": frames + max_len - 1, "frames": 0, "episodes": 0, "complete": False,
                "episode_seeds": [], "resume": {"next_episode": 0}}
        ds._write_json_atomic(path / ds.METADATA_FILE, meta)
    rb = ds._open_buffer(path / ds.STORAGE_DIR, meta["capacity"], meta["frames"], clear_beyond=max_len)
    controller = controller or ManualController()
    policy = ManualPolicy(controller, render)
    g, driven = meta["resume"]["next_episode"], 0
    while meta["frames"] < frames and not controller.quit:
        if max_episodes is not None and driven >= max_episodes:
            break
        ep_seed = ds.episode_seed(seed, g)
        env = make_env(town, seed=ep_seed, split="collect", **env_options)
        controller.discard = False
        td = env.rollout(max_len, policy, break_when_any_done=True)
        g, driven = g + 1, driven + 1
        meta["resume"]["next_episode"] = g
        n = td.shape[0]
        if controller.discard or (controller.quit and not bool(td["next", "done"][-1])):
            ds._write_json_atomic(path / ds.METADATA_FILE, meta)
            continue  # discarded, or cut short by Esc: never store a partial episode
        nxt = td.get("next")
        rows = TensorDict({
            "pixels": td["pixels"], "speed": td["speed"], "action": td["action"],
            "episode": torch.full((n,), meta["episodes"], dtype=torch.long),
            "step": torch.arange(n), "done": nxt["done"], "terminated": nxt["terminated"],
            "truncated": nxt["truncated"], "collision": nxt["collision"],
            "route_heading_error": td["route_heading_error"], "route_lateral_offset": td["route_lateral_offset"],
            "town": torch.zeros(n, dtype=torch.long),
        }, batch_size=[n])  # fmt: skip
        rows = rows[: meta["capacity"] - meta["frames"]]
        rb.extend(rows)
        ds._fsync_tree(path / ds.STORAGE_DIR)
        meta["frames"] += rows.shape[0]
        meta["episodes"] += 1
        meta["episode_seeds"].append(ep_seed)
        meta["complete"] = meta["frames"] >= frames
        ds._write_json_atomic(path / ds.METADATA_FILE, meta)
    return ds._info(path, meta)
