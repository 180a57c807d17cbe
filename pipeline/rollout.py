"""One guided episode: the agent proposes, the guide may take over (Eq. 13), every step is kept."""

from __future__ import annotations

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
    reset first."""
    if guide is None and agent is None:
        raise ValueError("an episode needs a driver: an agent, a guide, or both")
    obs, info = env.reset(seed=seed)
    if guide is not None:
        guide.reset(episode)
    if hasattr(agent, "reset"):
        agent.reset()
    summary = EpisodeSummary(episode=episode, seed=seed)
    frames: list[Frame] = []
    was_guided, done = False, False
    while not done:
        proposed = None if agent is None else np.asarray(agent(obs), np.float32).reshape(1)
        decision = _agent_drives(proposed) if guide is None else guide(env, proposed)
        executed = decision.action if decision.takeover else proposed
        policy_action = executed if proposed is None else proposed
        next_obs, reward, terminated, truncated, info = env.step(executed)
        done = terminated or truncated
        frames.append(
            Frame(
                image=obs["image"],
                state=obs["state"],
                action=np.asarray(executed, np.float32),
                reward=float(reward),
                done=bool(terminated),
                is_intervention=bool(decision.takeover),
                policy_action=np.asarray(policy_action, np.float32),
                collision=bool(info["collision"]),
                is_success=bool(info["is_success"]),
                distance=float(info["distance"]),
            )
        )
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
    if log is not None and was_guided:
        log.write(
            "/intervention",
            {"episode": episode, "step": summary.steps, "event": "end", "reason": "episode_end"},
        )
    summary.success, summary.collision = bool(info["is_success"]), bool(info["collision"])
    summary.route_off, summary.distance = bool(info["route_off"]), float(info["distance"])
    summary.wrong_destination = bool(info["wrong_destination"])
    if log is not None:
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
    return frames, summary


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
