"""Drive a town by hand (keyboard or joystick) and record the demonstrations, like the paper's
gamepad sessions. Same dataset format as ``recipes/collect.py``.

    python recipes/teleop.py town=roundabout out_dir=data/teleop frames=2000 seed=0

Keys: ↑ throttle, ↓ brake, ←/→ steer, Backspace discard the episode, Esc quit.
A joystick, if one is plugged in, is used instead (left stick).
"""

from __future__ import annotations

import sys

import numpy as np

ALLOWED = {"town": str, "out_dir": str, "frames": int, "seed": int, "scale": int, "bev_size": int}


def parse(argv: list[str]) -> dict:
    opts = {"town": "roundabout", "out_dir": "data/teleop", "frames": 2000, "seed": 0, "scale": 8, "bev_size": 64}
    for arg in argv:
        key, sep, val = arg.partition("=")
        if not sep or key not in ALLOWED:
            raise SystemExit(f"bad argument {arg!r}; use key=value with key in {sorted(ALLOWED)}")
        try:
            opts[key] = ALLOWED[key](val)
        except ValueError:
            raise SystemExit(f"{key} must be a {ALLOWED[key].__name__}, got {val!r}") from None
    return opts


def main(argv: list[str]) -> None:
    import pygame

    from semi_torchrl.data.teleop import record_teleop
    from semi_torchrl.envs.teleop import ManualController

    o = parse(argv)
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
    main(sys.argv[1:])
