"""What recording and fine-tuning share: the training environment, the guide, the dataset card."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym

from guides import Guide, SurrogateConfig, SurrogateHuman
from guides.gamepad import GamepadGuide
from guides.keyboard import KeyboardGuide
from pipeline.dataset import total_episodes
from pipeline.offline_data import episode_summaries
from scenarios import ENV_IDS
from scenarios.config import RewardConfig

GUIDES = ("surrogate", "keyboard", "gamepad")
"""surrogate: the scripted stand-in; keyboard, gamepad: a person in a pygame window."""


def make_training_env(
    scenario: str,
    density: float,
    rear_vacancy: float = 0.0,
    density_low: float | None = None,
    reward: RewardConfig | None = None,
) -> gym.Env:
    """The scenario as recording and fine-tuning drive it."""
    if not 0.0 <= rear_vacancy < 1.0:
        raise ValueError(f"rear_vacancy must be in [0, 1), got {rear_vacancy}")
    if rear_vacancy and scenario != "overtake":
        raise ValueError("rear_vacancy is an overtaking option (its cars coming from behind)")
    config = {"rear_vacancy": rear_vacancy} if rear_vacancy else {}
    if density_low is not None:
        config["density_low"] = density_low
    return gym.make(ENV_IDS[scenario], density=density, config=config or None, reward=reward)


def make_guide(
    scenario: str,
    guide: str,
    surrogate: SurrogateConfig | None = None,
    realtime_factor: float = 1.0,
    countdown: int = 3,
) -> Guide:
    """The guide that demonstrates or takes over: the surrogate (a scripted stand-in) or a
    person at a keyboard, gamepad or wheel (``g29``: the gamepad guide with the G29 profile),
    paced at ``realtime_factor`` times real time, each episode started after a ``countdown``."""
    if guide == "surrogate":
        return SurrogateHuman(scenario, surrogate)
    action_name = "steering" if scenario == "overtake" else "pedal"
    person = {"realtime_factor": realtime_factor, "countdown": countdown}
    if guide == "keyboard":
        return KeyboardGuide(action_name, **person)
    if guide in ("gamepad", "g29"):
        profile = "g29" if guide == "g29" else "gamepad"  # the wheel's axes, or a gamepad's
        return GamepadGuide(action_name, profile, **person)
    raise ValueError(f"unknown guide {guide!r}; choose one of {[*GUIDES, 'g29']}")


def guide_of(config) -> Guide:
    """:func:`make_guide` from a stage's config (recording's or fine-tuning's): its
    ``scenario``, ``guide``, ``surrogate``, ``realtime_factor`` and ``countdown``."""
    return make_guide(
        config.scenario, config.guide, config.surrogate, config.realtime_factor, config.countdown
    )


def write_card(root: Path, scenario: str, task: str) -> None:
    by_index = {row["index"]: row for row in episode_summaries(root)}  # a replay may repeat one
    total = total_episodes(root)
    rows = [by_index[i] for i in sorted(by_index) if i < total]
    guides = sorted({_guide_line(r) for r in rows})
    n = len(rows)
    success = sum(r["success"] for r in rows) / n if n else 0.0
    interventions = sum(r["interventions"] for r in rows)
    card = f"""---
tags: [LeRobot, pta-rlhg, highway-env, {scenario}]
---
# {root.name}

A LeRobotDataset v3.0 recorded by pta-rlhg on highway-env.

- scenario: `{scenario}` ({task})
- guide: {", ".join(guides) or "none"}
- episodes: {n}, frames: {sum(r["steps"] for r in rows)}
- success rate: {success:.0%}
- interventions: {interventions} ({sum(r["intervened_steps"] for r in rows)} guided steps)

Features: `observation.image` (the camera RGB frame), `observation.state`, `action`, `next.reward`,
`next.done`, `complementary_info.is_intervention` (the guide was in control),
`complementary_info.policy_action` (the agent's proposal; equal to `action` in demonstrations),
`complementary_info.guide_action` and `complementary_info.is_labelled` (the guide's action or
label for the state, and whether it gave one: where it drove, or every step for a surrogate that
labels them all), `complementary_info.collision`, `complementary_info.is_success`,
`complementary_info.distance`.
"""
    tmp = root / "README.md.tmp"
    tmp.write_text(card)
    tmp.replace(root / "README.md")


def _guide_line(row: dict) -> str:
    """How the card names an episode's guide: the surrogate as such, a person's with its
    settings, e.g. ``gamepad (profile=g29, realtime_factor=0.5)``."""
    settings = row.get("guide_settings") or {}
    if row["surrogate"]:
        labels = ", labelling every step" if settings.get("label_every_step") else ""
        labels += ", taking over only in danger" if settings.get("danger_only") else ""
        return f"surrogate (scripted stand-in, not a person{labels})"
    details = ", ".join(f"{key}={value}" for key, value in sorted(settings.items()))
    return f"{row['guide']} ({details})" if details else row["guide"]
