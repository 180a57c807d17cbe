"""The interface every guide implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

SPEED_LABELS = 4
"""The most counterfactual speed labels a step carries (``GuideDecision.speed_labels``; the
datasets' ``complementary_info.speed_labels`` has this many rows)."""


@dataclass(frozen=True)
class GuideDecision:
    """What a guide does at one step."""

    takeover: bool
    """The paper's ``I(s_t)`` - the guide is in control this step."""
    action: np.ndarray
    """The guide's action ``a_H``, shape (1,), in [-1, 1] (meaningful when ``takeover``)."""
    reason: str | None = None
    """Why the guide is in control (``demonstration``, ``danger``, ``disagreement``, ...)."""
    label: np.ndarray | None = None
    """The action the guide means for this state, shape (1,), when it says one: the surrogate's
    expert's action without its noise, at the steps it drives and (with ``label_every_step``)
    at those it leaves to the agent. None - a step it drives is labelled by ``action`` itself
    (a person's label is what they did), a step it leaves has no label."""
    speed_labels: np.ndarray | None = None
    """(K, 2) rows of (ego speed [m/s], action): what the guide would do in this scene at other
    speeds of the ego (the surrogate's ``speed_offsets``; K <= ``SPEED_LABELS``). None - none."""


class SessionEnded(KeyboardInterrupt):
    """The person closed the guide window or pressed Esc: stop after the finished episodes.

    A ``KeyboardInterrupt``, so code that does not know it unwinds as on Ctrl-C."""


class Guide(Protocol):
    kind: str
    """``surrogate``, ``keyboard`` or ``gamepad``."""
    is_surrogate: bool
    """True when a scripted stand-in, not a person, is guiding."""
    realtime: bool
    """True when a person drives - ``run_episode`` then steps the scenario at its policy
    frequency in wall-clock time (times ``realtime_factor``); False runs as fast as it can."""
    realtime_factor: float
    """Wall-clock speed of a paced episode - 1 = real time, 0.5 = half speed."""
    settings: dict
    """What the dataset card and the MCAP log record about the guide (``{}`` for the surrogate)."""

    def reset(self, episode: int) -> None: ...

    def notice(self, text: str) -> None:
        """Tell the person what is happening while nothing drives (e.g. the learner's updates
        between fine-tuning episodes); the surrogate ignores it."""

    def frame(self, env) -> None:
        """Show a simulator frame between two decisions (called only when ``realtime``)."""

    def review(self, summary) -> bool:
        """After an episode: whether to keep it (a person may discard it; the surrogate keeps)."""

    def __call__(self, env, agent_action: np.ndarray | None) -> GuideDecision: ...
