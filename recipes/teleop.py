"""Drive a town by hand (keyboard or joystick) and record the demonstrations, like the paper's
gamepad sessions. Same dataset format as ``recipes/collect.py``.

    python recipes/teleop.py town=central out_dir=data/teleop frames=2000 seed=0
    python recipes/teleop.py --help          # every key, its default and meaning

Keys: ↑ throttle, ↓ brake, ←/→ steer, Backspace discard the episode, Esc quit.
A joystick, if one is plugged in, is used instead (left stick). Config keys and defaults:
``TeleopConfig`` in ``semi_torchrl/pipeline/config.py``; presets ``configs/teleop/``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from semi_torchrl.pipeline.config import TeleopConfig
from semi_torchrl.utils.config import compose_config, run_recipe

CONFIGS = Path(__file__).resolve().parent / "configs"


def main(argv: Sequence[str]) -> None:
    cfg = compose_config(CONFIGS, "teleop", argv, schema=TeleopConfig)  # before pygame
    o = OmegaConf.to_container(cfg, resolve=True)

    import pygame

    from semi_torchrl.data.teleop import record_teleop
    from semi_torchrl.envs.teleop import ManualController

    pygame.init()
    pygame.joystick.init()
    if pygame.joystick.get_count():
        pygame.joystick.Joystick(0).init()
    side = o["bev_size"] * o["scale"]
    screen = pygame.display.set_mode((side, side))
    pygame.display.set_caption(f"semi-torchrl teleop: {o['town']}")
    clock = pygame.time.Clock()

    def show(pixels) -> None:
        img = np.asarray(pixels).transpose(2, 1, 0)  # [3,H,W] -> [W,H,3] for pygame
        surf = pygame.surfarray.make_surface(np.kron(img, np.ones((o["scale"], o["scale"], 1), np.uint8)))
        screen.blit(surf, (0, 0))
        pygame.display.flip()
        clock.tick(5)  # the policy frequency: drive in real time

    info = record_teleop(o["out_dir"], town=o["town"], frames=o["frames"], seed=o["seed"],
                         controller=ManualController(), render=show,
                         env_options={"bev_size": o["bev_size"]})
    pygame.quit()
    print(f"{info.path}: {info.frames} frames in {info.episodes} episodes (complete: {info.complete})")


if __name__ == "__main__":
    run_recipe(main)
