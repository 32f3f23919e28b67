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
