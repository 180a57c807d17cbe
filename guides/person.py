"""What every person-driven guide shares: the session around the driving.

- Each episode starts when the person presses Space or Enter (or any gamepad button), then a
  ``countdown`` (3-2-1 by default) runs over the frozen scene, and the episode is paced in
  wall-clock time (``realtime``; see ``pipeline.rollout``).
- P pauses and resumes.
- After a recorded episode (``review``): Space/Enter/a button keeps it and starts the next one,
  Backspace discards it (nothing else is lost), Esc keeps it and ends the session.
- Esc or closing the window at any other moment ends the session: an episode being driven is
  dropped, every finished one is kept (``SessionEnded``).

Without a window (``window=False``, tests) there is no start screen, no countdown and no review.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pygame

from guides.base import GuideDecision, SessionEnded
from guides.display import GuideWindow, Status

START_KEYS = (pygame.K_SPACE, pygame.K_RETURN, pygame.K_KP_ENTER)
"""Keys that start an episode (and keep the one just driven)."""
BUTTON = -1
"""Stands for any gamepad button among the pressed keys."""
FPS = 30
"""Redraw rate of the waiting screens (start, countdown, pause, end of episode)."""


class PersonGuide:
    """Base of the keyboard and gamepad guides; subclasses read the controls."""

    kind = "person"
    is_surrogate = False
    realtime = True
    CONTROLS: dict[str, list[str]] = {}
    """Keys and buttons shown in the panel, per action name."""

    def __init__(self, action_name, window=True, realtime_factor=1.0, countdown=3) -> None:
        if action_name not in ("steering", "pedal"):
            raise ValueError(f"a {self.kind} drives steering or pedal, not {action_name!r}")
        if not realtime_factor > 0:
            raise ValueError(f"realtime_factor must be > 0, got {realtime_factor}")
        if countdown < 0:
            raise ValueError(f"countdown must be >= 0 seconds, got {countdown}")
        self.action_name = action_name
        self.realtime_factor, self.countdown = float(realtime_factor), countdown
        controls = self.CONTROLS.get(action_name, []) + ["P pause   Esc end the session"]
        self.window = GuideWindow(self.kind, controls) if window else None
        if self.window is None:
            pygame.display.init()
        self.kept = self.discarded = 0
        self.episode, self.interventions, self.in_control = 0, 0, False
        self._starting = self._armed = self._retry = False
        self._ending = ""  # why the session ends, once the person ended it on the end screen
        self._demonstration = True

    @property
    def settings(self) -> dict:
        return {"realtime_factor": self.realtime_factor}

    # --- what subclasses provide ----------------------------------------------------------
    def _input(self, event) -> None:
        """Update the controls from one pygame event."""

    def _reset_controls(self) -> None:
        """Forget the last command (not which keys are held)."""

    def _decide(self, agent_action: np.ndarray | None) -> GuideDecision:
        raise NotImplementedError

    # --- the guide protocol ---------------------------------------------------------------
    def reset(self, episode: int) -> None:
        if self._ending:
            raise SessionEnded(self._ending)
        self.episode, self.interventions, self.in_control = episode, 0, False
        self._starting = self.window is not None
        self._reset_controls()

    def __call__(self, env, agent_action: np.ndarray | None) -> GuideDecision:
        self._demonstration = agent_action is None
        if self._starting:
            self._starting = False
            self._start(env)
        if pygame.K_p in self._poll():
            self._pause(env)
        decision = self._decide(agent_action)
        if self.window is not None:
            self.window.show(env, self._status(), inset=True)
        return decision

    def frame(self, env) -> None:
        if pygame.K_p in self._poll():
            self._pause(env)
        if self.window is not None:
            self.window.show(env, self._status())

    def notice(self, text: str) -> None:
        if self.window is None or self.window.base is None:
            print(text, flush=True)
            return
        self._poll()
        env = self.window.base
        self.window.show(env, self._status("learning"), overlay=[text, "the agent is learning"])

    def review(self, summary) -> bool:
        """The end-of-episode screen: keep (Space/Enter/a button) or discard (Backspace)."""
        if self.window is None:
            self.kept += 1
            return True
        lines = [_outcome(summary), _timing(summary, self.window.base)]
        lines += ["Space: keep and go on    Backspace: discard    Esc: keep and end"]
        try:
            while True:
                keys = self._poll()
                self._retry = pygame.K_BACKSPACE in keys
                if self._retry:
                    self.discarded += 1
                    return False
                if any(key in keys for key in (*START_KEYS, BUTTON)):
                    self._armed = True  # the same press starts the next episode
                    self.kept += 1
                    return True
                self.window.show(self.window.base, self._status("episode over"), overlay=lines)
                time.sleep(1 / FPS)
        except SessionEnded as ended:
            self._ending = f"{ended} (after episode {summary.episode}, kept)"
            self.kept += 1
            return True

    # --- the session's screens ------------------------------------------------------------
    def _poll(self) -> list[int]:
        """Handle the pending events: controls are updated, Esc or closing the window ends the
        session; returns the keys pressed (``BUTTON`` for a gamepad button)."""
        pressed = []
        for event in pygame.event.get():
            if event.type == pygame.QUIT:
                raise SessionEnded("the guide window was closed")
            if event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE:
                raise SessionEnded("Esc pressed in the guide window")
            self._input(event)
            if event.type == pygame.KEYDOWN:
                pressed.append(event.key)
            elif event.type == pygame.JOYBUTTONDOWN:
                pressed.append(BUTTON)
        return pressed

    def _start(self, env) -> None:
        """Wait for the start key (unless the end screen's key already gave it), then count down."""
        again = " (the discarded one again)" if self._retry else ""
        prompt = [f"Episode {self.episode}{again}", "press Space (or a button) to start"]
        while not self._armed:
            pressed = self._poll()
            if any(key in pressed for key in (*START_KEYS, BUTTON)):
                break
            self.window.show(env, self._status("ready"), overlay=prompt, inset=True)
            time.sleep(1 / FPS)
        self._armed = False
        end = time.monotonic() + self.countdown
        while (left := end - time.monotonic()) > 0:
            self._poll()  # a key held now is held when the episode starts
            self.window.show(env, self._status("countdown"), overlay=[str(math.ceil(left))])
            time.sleep(min(1 / FPS, left))

    def _pause(self, env) -> None:
        while True:
            if self.window is not None:
                lines = ["PAUSED", "P to resume"]
                self.window.show(env, self._status("paused"), overlay=lines)
            if pygame.K_p in self._poll():
                return
            time.sleep(1 / FPS)

    def _status(self, state: str = "driving") -> Status:
        return Status(
            self.kind,
            self.in_control,
            self._demonstration,
            self.interventions,
            self.episode,
            self.kept,
            self.discarded,
            self.realtime_factor,
            state,
        )


def _outcome(summary) -> str:
    for flag, text in (
        ("success", "SUCCESS"),
        ("collision", "COLLISION"),
        ("route_off", "OFF THE ROUTE"),
        ("wrong_destination", "WRONG DESTINATION"),
    ):
        if getattr(summary, flag, False):
            return f"Episode {summary.episode}: {text}"
    return f"Episode {summary.episode}: time up"


def _timing(summary, base) -> str:
    simulated = summary.steps / base.config["policy_frequency"]
    return f"{summary.steps} steps, {simulated:.1f} s simulated, {summary.wall_s:.1f} s wall"
