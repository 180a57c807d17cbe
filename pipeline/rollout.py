"""One guided episode: the agent proposes, the guide may take over (Eq. 13), every step is kept.

When a person guides (``guide.realtime``) the episode runs in wall-clock time: one policy step
every ``1 / (policy_frequency * realtime_factor)`` seconds (200 ms at 5 Hz and factor 1), and
the simulator's frames in between (15 Hz) are shown at their own time (:class:`Pacer`).
Recording and fine-tuning both drive through :func:`run_episode`, so both are paced. The
surrogate and unguided episodes never sleep.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from guides.base import Guide, GuideDecision
from pipeline.dataset import Frame
from pipeline.mcap_log import McapLog
from scenarios.base import STATE_FIELDS


def _agent_drives(proposed: np.ndarray) -> GuideDecision:
    return GuideDecision(takeover=False, action=proposed, reason="")


@dataclass
class EpisodeSummary:
    episode: int
    seed: int
    steps: int = 0
    reward: float = 0.0
    success: bool = False
    collision: bool = False
    route_off: bool = False
    wrong_destination: bool = False
    distance: float = 0.0
    interventions: int = 0
    intervened_steps: int = 0
    reasons: dict = field(default_factory=dict)
    wall_s: float = 0.0
    """Wall-clock seconds from the first step to the end (paced episodes - steps / 5 Hz)."""
    guide_settings: dict = field(default_factory=dict)
    """The guide's settings (a person's - realtime_factor, profile, ...; empty otherwise)."""
    reward_config: dict = field(default_factory=dict)
    """The constants the episode was rewarded with (the environment's ``RewardConfig``, as a
    dict): recording and fine-tuning store it with the episode, so that demonstrations are
    replayed only under the reward they were recorded with (``offline_data.demonstrations``)."""


class Pacer:
    """Wall-clock pacing of a person-driven episode.

    ``before_decision`` sleeps until the step is due; the simulator's intermediate frames
    (highway-env calls ``_automatic_rendering`` between the frames of a step) are drawn by the
    guide at their time. A step or frame that comes late by more than a frame (a pause, a slow
    machine) moves the schedule instead of rushing to catch up.
    """

    def __init__(self, env, guide: Guide) -> None:
        self.base, self.guide = env.unwrapped, guide
        policy = self.base.config["policy_frequency"]
        self.frames = int(self.base.config["simulation_frequency"] // policy)
        self.period = 1.0 / (policy * guide.realtime_factor)
        self.frame_period = self.period / self.frames
        self.first: float | None = None
        self.start = self.due = 0.0
        self.frame_index = 0

    def __enter__(self) -> Pacer:
        self.base._automatic_rendering = self._frame  # drawn into the guide's own window only
        return self

    def __exit__(self, *exc) -> None:
        self.base.__dict__.pop("_automatic_rendering", None)

    def before_decision(self) -> None:
        if self.first is not None:
            _sleep_until(self.due)

    def after_decision(self) -> None:
        """The step's simulated time starts now (or when it was due, if the guide was quick)."""
        now = time.perf_counter()
        self.start = now if self.first is None or now - self.due > self.frame_period else self.due
        self.first = self.start if self.first is None else self.first
        self.due, self.frame_index = self.start + self.period, 0

    def _frame(self) -> None:
        self.frame_index += 1
        target = self.start + self.frame_index * self.frame_period
        _sleep_until(target)
        self.guide.frame(self.base)
        late = time.perf_counter() - target
        if late > self.frame_period:  # paused, or the machine is slow: the schedule moves
            self.start, self.due = self.start + late, self.due + late

    def finish(self) -> float:
        """Wait for the end of the last step, show it, and return the episode's wall time."""
        _sleep_until(self.due)
        wall = time.perf_counter() - (self.first if self.first is not None else self.due)
        self.guide.frame(self.base)
        return wall


def _sleep_until(deadline: float) -> None:
    delay = deadline - time.perf_counter()
    if delay > 0:
        time.sleep(delay)


def run_episode(
    env,
    guide: Guide | None,
    episode: int,
    seed: int,
    agent: Callable[[dict], np.ndarray] | None = None,
    log: McapLog | None = None,
) -> tuple[list[Frame], EpisodeSummary]:
    """Drive one episode; ``agent=None`` records a demonstration (the guide drives throughout),
    ``guide=None`` lets the agent drive alone (evaluation). An agent with a ``reset()`` method is
    reset first. A guide with ``realtime`` set is paced in wall-clock time (:class:`Pacer`)."""
    if guide is None and agent is None:
        raise ValueError("an episode needs a driver: an agent, a guide, or both")
    obs, info = env.reset(seed=seed)
    if guide is not None:
        guide.reset(episode)
    if hasattr(agent, "reset"):
        agent.reset()
    summary = EpisodeSummary(
        episode=episode, seed=seed, reward_config=env.unwrapped.reward_config.as_dict()
    )
    if guide is not None:
        summary.guide_settings = dict(getattr(guide, "settings", {}))
    paced = guide is not None and getattr(guide, "realtime", False)
    with Pacer(env, guide) if paced else _Unpaced() as pacer:
        frames: list[Frame] = []
        was_guided, done = False, False
        while not done:
            proposed = None if agent is None else np.asarray(agent(obs), np.float32).reshape(1)
            pacer.before_decision()
            decision = _agent_drives(proposed) if guide is None else guide(env, proposed)
            pacer.after_decision()
            executed = decision.action if decision.takeover else proposed
            next_obs, reward, terminated, truncated, info = env.step(executed)
            done = terminated or truncated
            frames.append(_frame(obs, executed, proposed, reward, terminated, decision, info))
            if decision.takeover and not was_guided:
                summary.interventions += 1
                summary.reasons[decision.reason] = summary.reasons.get(decision.reason, 0) + 1
            summary.intervened_steps += int(decision.takeover)
            if log is not None:
                _log_step(
                    log, episode, summary.steps, obs, proposed, decision, was_guided, info, reward
                )
            was_guided = decision.takeover
            summary.steps += 1
            summary.reward += float(reward)
            obs = next_obs
        summary.wall_s = pacer.finish()
    _conclude(summary, info, guide, log, was_guided)
    return frames, summary


class _Unpaced:
    """As fast as the machine allows: no sleeping; measures the wall time all the same."""

    def __enter__(self) -> _Unpaced:
        self.first: float | None = None
        return self

    def __exit__(self, *exc) -> None:
        pass

    def before_decision(self) -> None:
        pass

    def after_decision(self) -> None:
        self.first = time.perf_counter() if self.first is None else self.first

    def finish(self) -> float:
        return 0.0 if self.first is None else time.perf_counter() - self.first


def _frame(obs, executed, proposed, reward, terminated, decision, info) -> Frame:
    policy_action = executed if proposed is None else proposed
    label = decision.label if decision.label is not None else executed
    return Frame(
        image=obs["image"],
        state=obs["state"],
        objects=obs["objects"],
        action=np.asarray(executed, np.float32),
        reward=float(reward),
        done=bool(terminated),
        is_intervention=bool(decision.takeover),
        policy_action=np.asarray(policy_action, np.float32),
        collision=bool(info["collision"]),
        is_success=bool(info["is_success"]),
        distance=float(info["distance"]),
        guide_action=np.asarray(label, np.float32).reshape(1),
        is_labelled=bool(decision.takeover or decision.label is not None),
        speed_labels=decision.speed_labels,
    )


def _conclude(summary: EpisodeSummary, info, guide, log, was_guided: bool) -> None:
    """The episode's outcome into its summary, and to the log."""
    summary.success, summary.collision = bool(info["is_success"]), bool(info["collision"])
    summary.route_off, summary.distance = bool(info["route_off"]), float(info["distance"])
    summary.wrong_destination = bool(info["wrong_destination"])
    if log is None:
        return
    if was_guided:
        log.write(
            "/intervention",
            {
                "episode": summary.episode,
                "step": summary.steps,
                "event": "end",
                "reason": "episode_end",
            },
        )
    log.write(
        "/episode_outcome",
        {
            **summary.__dict__,
            "guide": "none" if guide is None else guide.kind,
            "surrogate": guide is not None and guide.is_surrogate,
        },
        advance=True,
    )
    log.flush()


def _log_step(log, episode, step, obs, proposed, decision, was_guided, info, reward) -> None:
    stamp = {"episode": episode, "step": step}
    log.write(
        "/ego_state", {**stamp, **dict(zip(STATE_FIELDS, map(float, obs["state"]), strict=True))}
    )
    if proposed is not None:
        log.write("/agent_action", {**stamp, "value": float(proposed[0])})
    log.write(
        "/guide_action",
        {**stamp, "value": float(decision.action[0]), "in_control": bool(decision.takeover)},
    )
    if decision.takeover and not was_guided:
        log.write("/intervention", {**stamp, "event": "start", "reason": decision.reason})
    elif was_guided and not decision.takeover:
        log.write("/intervention", {**stamp, "event": "end", "reason": "returned"})
    log.write(
        "/reward_terms", {**stamp, **info["reward_terms"], "reward": float(reward)}, advance=True
    )
