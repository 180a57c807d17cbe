"""A person with a gamepad or steering wheel, through pygame's joystick events.

Axis mapping, inversion and deadzones are configuration; ``PROFILES["g29"]`` is a Logitech G29
(steering axis 0, throttle 2, brake 1, pedals at +1 when released, as in the Hug-RL code). The
person takes over when an input leaves its deadzone or the takeover button is held, and hands
control back once every input has rested for ``release_steps`` steps. Inputs are read from the
event queue (``JOYAXISMOTION``, ``JOYBUTTONDOWN/UP``), so a test can post them. Any button
starts an episode and keeps the one just driven; the keyboard's Backspace, P and Esc work as with
the keyboard guide (``guides.person``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pygame

from guides.base import GuideDecision
from guides.person import PersonGuide


@dataclass
class Axis:
    index: int
    """pygame axis number."""
    rest: float = 0.0
    """Raw value when the input is released (0 for a stick, +1 for G29 pedals)."""
    full: float = 1.0
    """Raw value at full deflection (for pedals - fully pressed)."""
    deadzone: float = 0.08
    """Fraction of the travel ignored around the rest value."""

    def read(self, raw: float) -> float:
        """Deflection in [0, 1] for pedals, [-1, 1] for a centred stick or wheel."""
        span = self.full - self.rest
        value = float(np.clip((raw - self.rest) / span, -1.0, 1.0))
        if abs(value) < self.deadzone:
            return 0.0
        return float(np.sign(value) * (abs(value) - self.deadzone) / (1.0 - self.deadzone))


@dataclass
class GamepadProfile:
    steering: Axis = field(default_factory=lambda: Axis(0))
    throttle: Axis = field(default_factory=lambda: Axis(5, rest=-1.0, full=1.0))
    brake: Axis = field(default_factory=lambda: Axis(4, rest=-1.0, full=1.0))
    takeover_button: int | None = 0
    """Held, it gives the person control even with inputs at rest."""
    release_steps: int = 5
    """Steps of resting inputs before control returns to the agent."""


PROFILES = {
    "gamepad": GamepadProfile(),
    "g29": GamepadProfile(
        steering=Axis(0, deadzone=0.02),
        throttle=Axis(2, rest=1.0, full=-1.0),
        brake=Axis(1, rest=1.0, full=-1.0),
        takeover_button=None,
    ),
}


class GamepadGuide(PersonGuide):
    kind = "gamepad"
    CONTROLS = {
        "steering": ["stick / wheel: steer", "any button: start, keep"],
        "pedal": ["throttle / brake pedal", "any button: start, keep"],
    }

    def __init__(
        self,
        action_name: str,
        profile: str | GamepadProfile = "gamepad",
        window: bool = True,
        realtime_factor: float = 1.0,
        countdown: int = 3,
    ) -> None:
        if isinstance(profile, str):
            if profile not in PROFILES:
                raise ValueError(
                    f"unknown gamepad profile {profile!r}; choose one of {list(PROFILES)}"
                )
            self.profile_name, profile = profile, PROFILES[profile]
        else:
            self.profile_name = "custom"
        super().__init__(action_name, window, realtime_factor, countdown)
        self.profile = profile
        pygame.joystick.init()
        self.devices = [pygame.joystick.Joystick(i) for i in range(pygame.joystick.get_count())]
        self.axes: dict[int, float] = {}
        self.button_held = False
        self.resting = 0

    @property
    def settings(self) -> dict:
        return {**super().settings, "profile": self.profile_name}

    def _reset_controls(self) -> None:
        self.resting = 0

    def _input(self, event) -> None:
        if event.type == pygame.JOYAXISMOTION:
            self.axes[event.axis] = float(event.value)
        elif event.type in (pygame.JOYBUTTONDOWN, pygame.JOYBUTTONUP):
            if event.button == self.profile.takeover_button:
                self.button_held = event.type == pygame.JOYBUTTONDOWN

    def _raw(self, axis: Axis) -> float:
        return self.axes.get(axis.index, axis.rest)

    def _command(self) -> float:
        p = self.profile
        if self.action_name == "steering":
            return p.steering.read(self._raw(p.steering))
        throttle = max(p.throttle.read(self._raw(p.throttle)), 0.0)
        brake = max(p.brake.read(self._raw(p.brake)), 0.0)
        return float(np.clip(throttle - brake, -1.0, 1.0))

    def _decide(self, agent_action: np.ndarray | None) -> GuideDecision:
        command = self._command()
        active = command != 0.0 or self.button_held
        if active:
            if not self.in_control:
                self.interventions += 1
            self.in_control, self.resting = True, 0
        elif self.in_control:
            self.resting += 1
            if self.resting >= self.profile.release_steps:
                self.in_control = False
        in_control = self.in_control or agent_action is None
        reason = "demonstration" if agent_action is None else "gamepad"
        return GuideDecision(
            in_control, np.array([command], np.float32), reason if in_control else None
        )
