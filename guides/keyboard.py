"""A person at the keyboard, in the guide window (see ``guides.display`` and ``guides.person``).

Arrow keys steer (overtaking: left/right) or work the pedal (left turn: up = throttle, down =
brake). The person is in control while a key is held; the command ramps towards full deflection
by ``ramp`` per step (a key is all-or-nothing, a steering wheel is not) and back to 0 on release.
"""

from __future__ import annotations

import numpy as np
import pygame

from guides.base import GuideDecision
from guides.person import PersonGuide


class KeyboardGuide(PersonGuide):
    kind = "keyboard"
    CONTROLS = {
        "steering": ["Left / Right arrow: steer"],
        "pedal": ["Up arrow: throttle   Down arrow: brake"],
    }

    def __init__(
        self,
        action_name: str,
        ramp: float = 0.34,
        window: bool = True,
        realtime_factor: float = 1.0,
        countdown: int = 3,
    ) -> None:
        super().__init__(action_name, window, realtime_factor, countdown)
        self.keys = (
            {pygame.K_LEFT: -1.0, pygame.K_RIGHT: 1.0}
            if action_name == "steering"
            else {pygame.K_UP: 1.0, pygame.K_DOWN: -1.0}
        )
        self.ramp = ramp
        self.held: set[int] = set()
        self.command = 0.0

    @property
    def settings(self) -> dict:
        return {**super().settings, "ramp": self.ramp}

    def _reset_controls(self) -> None:
        self.command = 0.0

    def _input(self, event) -> None:
        if event.type == pygame.KEYDOWN and event.key in self.keys:
            self.held.add(event.key)
        elif event.type == pygame.KEYUP:
            self.held.discard(event.key)

    def _decide(self, agent_action: np.ndarray | None) -> GuideDecision:
        if self.held and self.command == 0.0 and agent_action is not None:
            self.interventions += 1
        target = sum(self.keys[key] for key in self.held)
        self.in_control = bool(self.held) or agent_action is None
        if not self.held:
            self.command = 0.0
        else:
            step = np.clip(target - self.command, -self.ramp, self.ramp)
            self.command = float(np.clip(self.command + step, -1.0, 1.0))
        action = np.array([self.command], dtype=np.float32)
        reason = "demonstration" if agent_action is None else "keyboard"
        return GuideDecision(self.in_control, action, reason if self.in_control else None)
