"""Whoever can drive: the guides that demonstrate and that supervise an agent (paper III-D).

A guide looks at the scenario and the agent's proposed action and decides whether it takes
control now (the paper's ``I(s_t)``) and with which action (``a_H``). The same guide records
demonstrations (``agent_action=None``: it drives all the time) and supervises fine-tuning.
"""

from guides.base import Guide, GuideDecision, SessionEnded
from guides.surrogate import SurrogateConfig, SurrogateHuman

__all__ = ["Guide", "GuideDecision", "SessionEnded", "SurrogateConfig", "SurrogateHuman"]
