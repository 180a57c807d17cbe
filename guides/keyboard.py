"""A person at the keyboard: a pygame window with the scene enlarged and a heads-up display.

Arrow keys steer (overtaking: left/right) or work the pedal (left turn: up = throttle, down =
brake). The person is in control while a key is held; the command ramps towards full deflection
by ``ramp`` per step (a key is all-or-nothing, a steering wheel is not) and back to 0 on release.
Closing the window stops the recording like Ctrl-C.
"""

from __future__ import annotations

import numpy as np
import pygame

from guides.base import GuideDecision
from guides.display import GuideWindow, input_events


class KeyboardGuide:
    kind = "keyboard"
    is_surrogate = False

    def __init__(self, action_name: str, ramp: float = 0.34, window: bool = True) -> None:
        if action_name not in ("steering", "pedal"):
            raise ValueError(f"the keyboard drives steering or pedal, not {action_name!r}")
        self.keys = (
            {pygame.K_LEFT: -1.0, pygame.K_RIGHT: 1.0}
            if action_name == "steering"
            else {pygame.K_UP: 1.0, pygame.K_DOWN: -1.0}
        )
        self.ramp = ramp
        self.window = GuideWindow("keyboard") if window else None
        if self.window is None:
            pygame.display.init()
        self.held: set[int] = set()
        self.command = 0.0
        self.interventions = 0

    def reset(self, episode: int) -> None:
        self.held.clear()
        self.command = 0.0
        self.interventions = 0

    def _poll(self) -> None:
        for event in input_events():
            if event.type == pygame.KEYDOWN and event.key in self.keys:
                self.held.add(event.key)
            elif event.type == pygame.KEYUP:
                self.held.discard(event.key)

    def __call__(self, env, agent_action: np.ndarray | None) -> GuideDecision:
        self._poll()
        if self.held and self.command == 0.0 and agent_action is not None:
            self.interventions += 1
        target = sum(self.keys[key] for key in self.held)
        in_control = bool(self.held) or agent_action is None
        if not self.held:
            self.command = 0.0
        else:
            step = np.clip(target - self.command, -self.ramp, self.ramp)
            self.command = float(np.clip(self.command + step, -1.0, 1.0))
        action = np.array([self.command], dtype=np.float32)
        reason = "demonstration" if agent_action is None else "keyboard"
        if self.window is not None:
            self.window.show(env, in_control, self.interventions)
        return GuideDecision(in_control, action, reason if in_control else None)
