"""A scripted stand-in for the human guide: the scenario's expert plus an intervention rule.

Not a person: everything that reports its interventions says "surrogate".
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from guides.base import SPEED_LABELS, GuideDecision
from scenarios.base import STATE_FIELDS
from scenarios.experts import PERCEPTIONS, make_expert

SURROGATE_PERCEPTION = {"overtake": "camera", "left_turn": "camera"}
"""What the surrogate decides from by default: the camera, in both scenarios. Its
demonstrations and corrections are then a function of what the policy's frames show (the
object-level state is exactly that), and it drives the test protocol at least as well as with
every road user."""

STYLES = {
    "standard": {},
    "cautious": {"prediction": "visible", "margin": (4.0, 2.0), "pedestrian_margin": 2.5},
}
"""How the surrogate's expert drives: ``standard`` - the scenario expert's defaults;
``cautious`` (the left turn's expert only) - predicting the others only from what two frames
show (``LeftTurnExpert``'s ``visible`` prediction) and keeping wider margins (4 x 2 m to cars,
2.5 m to pedestrians), so that its go/wait decisions follow from the frames, with room for a
learner's errors."""
SURROGATE_STYLE = {"overtake": "standard", "left_turn": "cautious"}
"""The surrogate's style by default (``auto``)."""
DAGGER_SPEED_OFFSETS = (-3.0, -1.5, 1.5, 3.0)
"""The counterfactual speed labels of the left turn's DAgger reference row (``dagger`` in
``pipeline.recipes``) [m/s offsets]. No default gives them: a person cannot, and the paper's
methods learn from takeovers only."""


@dataclass
class SurrogateConfig:
    """When the surrogate takes over from the agent, and how human-like it is."""

    perception: str = "auto"
    """What its expert decides from - full (every road user), camera (only what the ego's camera
    frame shows; ``scenarios.experts.PERCEPTIONS``) or auto (the scenario's
    ``SURROGATE_PERCEPTION`` - camera in both scenarios)."""
    style: str = "auto"
    """How its expert drives - standard, cautious (left turn only; predictions from what the
    frames show, wider margins; ``STYLES``) or auto (``SURROGATE_STYLE`` - cautious on the left
    turn, standard on overtaking)."""
    ttc_threshold: float = 1.5
    """Danger - take over when the time to collision falls below this [s]."""
    lateral_limit: float = 1.6
    """Danger (overtaking) - imminent route-off when the ego is this far from the centre of the
    lane the expert steers for and moving further away [m] (``OvertakeExpert.drifting``; a lane
    change closes on its target lane and is not danger)."""
    heading_limit: float = 0.25
    """Danger - imminent route-off when |heading error| exceeds this [rad]."""
    danger_disagreement: float = 0.2
    """In danger, take over only if the agent's action is this far from the expert's (a person
    does not grab the wheel while the agent is already doing the right thing)."""
    disagreement: float = 0.5
    """Disagreement - |expert action - agent action| above this counts as disagreeing."""
    disagreement_steps: int = 3
    """Take over after this many consecutive disagreeing steps."""
    danger_only: bool = False
    """Take over only in danger (never on disagreement alone) and hand back once calm, so that
    the agent drives into its own mistakes up to danger; with ``label_every_step`` those are
    DAgger's states, with a safety driver."""
    reaction_delay: int = 1
    """Steps between noticing and taking control (a person's reaction time, 0.2 s each)."""
    min_hold: int = 5
    """Once in control, keep it for at least this many steps."""
    action_noise: float = 0.05
    """Std of Gaussian noise on the surrogate's action (a person is not a controller). What it
    drives is noisy, its label (``complementary_info.guide_action``, what behaviour cloning
    fits) is not."""
    label_every_step: bool = False
    """Say what it would do at every step it leaves to the agent (its expert's action, without
    the noise), so that fine-tuning's supervised term learns in every state the agent drives
    into (DAgger's labels), not only in the takeovers. A script can; a person labels only what
    they drive."""
    speed_offsets: list[float] = field(default_factory=list)
    """Counterfactual labels (the left turn) - at every step it labels, also say what its expert
    would do in the same scene at the ego's speed plus each offset [m/s] (clipped to the ego's
    range; at most ``SPEED_LABELS`` offsets), so that cloning learns how the pedal depends on
    the speed from states a few m/s faster or slower than the ones driven. Default [] - none, in
    every scenario (recordings and the paper's methods included); the DAgger reference row gives
    ``DAGGER_SPEED_OFFSETS``. A script can; a person cannot."""
    seed: int = 0
    """Seed of the action noise; each episode draws from its own stream (``seed``, episode
    index), so that an episode is the same whichever episodes came before it (recording in
    parallel workers, resuming a run)."""


class SurrogateHuman:
    """Expert driver + intervention rule; demonstrates when there is no agent."""

    kind = "surrogate"
    is_surrogate = True
    realtime = False  # a script needs no wall-clock pacing: episodes run as fast as they can
    realtime_factor = 1.0

    def __init__(self, scenario: str, config: SurrogateConfig | None = None) -> None:
        self.config = config or SurrogateConfig()
        perception = self.config.perception
        if perception not in ("auto", *PERCEPTIONS):
            raise ValueError(
                f"perception must be one of {['auto', *PERCEPTIONS]}, got {perception!r}"
            )
        if perception == "auto":
            perception = SURROGATE_PERCEPTION.get(scenario, "full")
        style = self.config.style
        if style == "auto":
            style = SURROGATE_STYLE.get(scenario, "standard")
        if style not in STYLES or (style == "cautious" and scenario != "left_turn"):
            raise ValueError(
                f"style must be auto, standard or (on the left turn) cautious, got {style!r}"
            )
        self.speed_offsets = tuple(self.config.speed_offsets or ())  # None (old configs) - none
        if len(self.speed_offsets) > SPEED_LABELS:
            raise ValueError(f"speed_offsets takes at most {SPEED_LABELS} offsets")
        if self.speed_offsets and scenario != "left_turn":
            raise ValueError("speed_offsets label the left turn's pedal; overtaking steers")
        self.expert = make_expert(scenario, perception=perception, **STYLES[style])
        self.reset(0)

    def reset(self, episode: int) -> None:
        """Start episode ``episode``: its own noise stream, the expert and the rule reset."""
        self.rng = np.random.default_rng([self.config.seed, episode])
        # The stream's first draw is spent (it once decided a tired surrogate's willingness), so
        # that the noise, and every dataset and run recorded with it, stay reproducible.
        self.rng.uniform()
        self.expert.reset()
        self._disagreeing = 0
        self._pending: tuple[int, str] | None = None  # (steps until control, reason)
        self._held = 0
        self._in_control_reason: str | None = None

    @property
    def settings(self) -> dict:
        c, settings = self.config, {}
        if c.label_every_step:
            settings["label_every_step"] = True
        if c.danger_only:
            settings["danger_only"] = True
        if self.speed_offsets:
            settings["speed_offsets"] = list(self.speed_offsets)
        return settings

    def notice(self, text: str) -> None:
        pass

    def frame(self, env) -> None:
        pass

    def review(self, summary) -> bool:
        return True

    def _danger(self, env) -> bool:
        state = env.unwrapped.ego_state()
        ttc = state[STATE_FIELDS.index("ttc")]
        heading = abs(state[STATE_FIELDS.index("heading_error")])
        c = self.config
        drifting = getattr(self.expert, "drifting", None)
        off_route = heading > c.heading_limit or (
            drifting is not None and drifting(env, c.lateral_limit)
        )
        return bool(ttc < c.ttc_threshold or off_route)

    def _noisy(self, action: np.ndarray) -> np.ndarray:
        noise = self.rng.normal(0.0, self.config.action_noise, size=action.shape)
        return np.clip(action + noise, -1.0, 1.0).astype(np.float32)

    def __call__(self, env, agent_action: np.ndarray | None) -> GuideDecision:
        if not self.speed_offsets:
            return self._decide(self.expert(env), env, agent_action)
        speeds = self._label_speeds(env)
        expert_action, pedals = self.expert.act_at_speeds(env, speeds)
        decision = self._decide(expert_action, env, agent_action)
        if decision.takeover or decision.label is not None:
            rows = np.stack([speeds, pedals], axis=1).astype(np.float32).reshape(-1, 2)
            decision = replace(decision, speed_labels=rows)
        return decision

    def _label_speeds(self, env) -> np.ndarray:
        """The speeds of a step's counterfactual labels: the ego's speed plus each of
        ``speed_offsets``, clipped to [0, the ego's top speed]; speeds within 0.5 m/s of the
        ego's own or of another one are given once or not at all."""
        vehicle = env.unwrapped.vehicle
        speeds = np.clip(vehicle.speed + np.asarray(self.speed_offsets), 0.0, vehicle.MAX_SPEED)
        kept: list[float] = []
        for v in np.unique(speeds):
            if abs(v - vehicle.speed) >= 0.5 and (not kept or v - kept[-1] >= 0.5):
                kept.append(float(v))
        return np.array(kept)

    def _decide(
        self, expert_action: np.ndarray, env, agent_action: np.ndarray | None
    ) -> GuideDecision:
        if agent_action is None:
            return self._drive(expert_action, "demonstration")
        c = self.config
        if self._in_control_reason is not None:
            self._held += 1
            calm = not self._danger(env)
            agrees = (
                c.danger_only or abs(float(expert_action[0] - agent_action[0])) < c.disagreement
            )
            if self._held >= c.min_hold and calm and agrees:
                self._in_control_reason = None
            else:
                return self._drive(expert_action, self._in_control_reason)
        gap = abs(float(expert_action[0] - agent_action[0]))
        self._disagreeing = self._disagreeing + 1 if gap > c.disagreement else 0
        if self._pending is None:
            if gap > c.danger_disagreement and self._danger(env):
                self._pending = (c.reaction_delay, "danger")
            elif not c.danger_only and self._disagreeing >= c.disagreement_steps:
                self._pending = (c.reaction_delay, "disagreement")
        if self._pending is not None:
            steps, reason = self._pending
            if steps <= 0:
                self._pending = None
                self._in_control_reason = reason
                self._held = 1
                return self._drive(expert_action, reason)
            self._pending = (steps - 1, reason)
        return self._leave(expert_action)

    def _drive(self, expert_action: np.ndarray, reason: str) -> GuideDecision:
        """The surrogate drives: its expert's action with its noise, labelled without it."""
        return GuideDecision(True, self._noisy(expert_action), reason, expert_action)

    def _leave(self, expert_action: np.ndarray) -> GuideDecision:
        """The agent keeps control; the expert's action is a label if the surrogate gives them."""
        label = expert_action if self.config.label_every_step else None
        return GuideDecision(False, expert_action, None, label)
