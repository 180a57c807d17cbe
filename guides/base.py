"""The interface every guide implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class GuideDecision:
    """What a guide does at one step."""

    takeover: bool
    """The paper's ``I(s_t)``: the guide is in control this step."""
    action: np.ndarray
    """The guide's action ``a_H``, shape (1,), in [-1, 1] (meaningful when ``takeover``)."""
    reason: str | None = None
    """Why the guide is in control (``demonstration``, ``danger``, ``disagreement``, ...)."""


class Guide(Protocol):
    kind: str
    """``surrogate``, ``keyboard`` or ``gamepad``."""
    is_surrogate: bool
    """True when a scripted stand-in, not a person, is guiding."""

    def reset(self, episode: int) -> None: ...

    def __call__(self, env, agent_action: np.ndarray | None) -> GuideDecision: ...
