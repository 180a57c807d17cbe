"""The paper's two driving scenarios on highway-env, registered as gymnasium environments.

``import scenarios`` registers ``pta/Overtake-v0`` and ``pta/LeftTurn-v0``.
"""

import os
import tempfile

from gymnasium.envs.registration import register, registry

from scenarios.state import FrameStacker, policy_state, to_grayscale

# SDL (highway-env's renderer) complains on every start when the variable is unset.
os.environ.setdefault("XDG_RUNTIME_DIR", tempfile.gettempdir())
# SDL otherwise turns SIGTERM into a quit event that nobody reads: `kill` would leave an
# evaluation running (a person's window still closes through its own quit event).
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

ENV_IDS = {"overtake": "pta/Overtake-v0", "left_turn": "pta/LeftTurn-v0"}
"""Scenario short names (command line, datasets) -> gymnasium ids."""

if ENV_IDS["overtake"] not in registry:
    register(id=ENV_IDS["overtake"], entry_point="scenarios.overtake:OvertakeEnv")
if ENV_IDS["left_turn"] not in registry:
    register(id=ENV_IDS["left_turn"], entry_point="scenarios.left_turn:LeftTurnEnv")

__all__ = ["ENV_IDS", "FrameStacker", "policy_state", "to_grayscale"]
