"""What a driver reaches under the evaluation protocol knowing only what the camera shows.

    python -m evaluation.perception_bound --scenario=overtake|left_turn --episodes=50 --seeds=3

The scripted expert drives the validation protocol's episodes (the reset seeds, densities and
blind spot of ``make evaluate PROTOCOL=validation``, no guidance; ``--protocol=test`` for the
test protocol's, kept for reported tables) once per perception: ``full`` knows every road user (the
demonstrator); ``camera`` decides from the road users the ego's camera frame shows at that
step, as a policy on the current frames must. The expert is
not a learned policy: the ``camera`` row is what good decisions on the frame's information
reach, a reference for what learning from that camera can be expected to give. Writes
``metrics.json`` and ``episodes.csv`` to ``--out``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus

from evaluation.evaluate import write_results
from pipeline.cli import one_line_errors
from pipeline.policy_eval import drive_unguided, metrics
from pipeline.protocol import (
    TEST_BLIND_SPOT,
    check_test_size,
    evaluation_densities,
    evaluation_seeds,
    protocol_blind_spot,
    protocol_named,
)
from scenarios import ENV_IDS
from scenarios.experts import PERCEPTIONS, make_expert


@dataclass
class ExpertSettings:
    """``OvertakeExpert``'s constructor options; the defaults are the demonstrator's."""

    front_margin: float = 6.0
    """Gap to the next lane's leader - at least this [m] ..."""
    front_headway: float = 1.5
    """... plus this [s] x the closing speed."""
    rear_margin: float = 5.0
    """Gap to the next lane's follower - at least this [m] ..."""
    rear_headway: float = 1.5
    """... plus this [s] x the follower's closing speed."""


@dataclass
class LeftTurnExpertSettings:
    """``LeftTurnExpert``'s constructor options; the defaults are the demonstrator's."""

    cruise_speed: float = 8.0
    """Speed it drives at [m/s]."""
    horizon: float = 6.5
    """How far ahead its rollouts look for a clear crossing [s]."""
    margin: tuple[float, float] = (1.5, 0.8)
    """Clearance it keeps to cars, along and across their footprint [m]."""
    pedestrian_margin: float = 1.0
    """Clearance it keeps to pedestrians [m]."""
    prediction: str = "intent"
    """What it predicts the others from - intent (their routes, target speeds and kerb pauses)
    or visible (only what two frames show)."""


@dataclass
class PerceptionBoundConfig:
    scenario: str = "overtake"
    """overtake or left_turn."""
    episodes: int = 50
    """Test episodes per evaluation seed (the protocol's 50)."""
    seeds: int = 3
    """Evaluation seeds (the same reset seeds and densities as ``make evaluate``)."""
    protocol: str = "validation"
    """Whose episodes - validation (for probes, whose findings steer the design) or test."""
    density_low: float = 0.6
    """Lowest test density, as a fraction of training."""
    density_high: float = 0.8
    """Highest test density."""
    blind_spot: str = TEST_BLIND_SPOT
    """The camera's blind spot - road_users (the protocol's), empty, black or none."""
    perceptions: list[str] = field(default_factory=lambda: list(PERCEPTIONS))
    """Which perceptions to drive with - full, camera."""
    expert: ExpertSettings = field(default_factory=ExpertSettings)
    """Overtaking - the expert's gap acceptance (``--expert.rear_margin=3``, ...)."""
    left_turn_expert: LeftTurnExpertSettings = field(default_factory=LeftTurnExpertSettings)
    """Left turn - the expert's speed and look-ahead (``--left_turn_expert.horizon=5``, ...)."""
    out: str = "outputs/eval/perception-bound"
    """Folder for metrics.json and episodes.csv."""


class _ExpertAgent:
    """The expert as a rollout agent: it reads the environment, not the observation."""

    def __init__(self, expert, env) -> None:
        self.expert, self.env = expert, env

    def reset(self) -> None:
        self.expert.reset()

    def __call__(self, observation: dict):
        return self.expert(self.env)


def perception_bound(config: PerceptionBoundConfig) -> dict:
    """Drive the protocol's episodes with the expert once per perception; write the results."""
    check_test_size(config.episodes, config.seeds)
    protocol_named(config.protocol)
    blind_spot = protocol_blind_spot(config.blind_spot, config.density_low, config.density_high)
    if config.scenario not in ENV_IDS:
        raise ValueError(f"unknown scenario {config.scenario!r}; choose one of {sorted(ENV_IDS)}")
    unknown = set(config.perceptions) - set(PERCEPTIONS)
    if unknown or not config.perceptions:
        raise ValueError(
            f"--perceptions must name some of {list(PERCEPTIONS)}, got {config.perceptions}"
        )
    settings = config.expert if config.scenario == "overtake" else config.left_turn_expert
    rows, results = [], {}
    for perception in config.perceptions:

        def expert_agent(env, perception=perception):
            expert = make_expert(config.scenario, perception=perception, **asdict(settings))
            return _ExpertAgent(expert, env.unwrapped)

        drove = []
        for seed in range(config.seeds):
            seed_rows = drive_unguided(
                expert_agent,
                config.scenario,
                evaluation_seeds(seed, config.episodes, config.protocol),
                evaluation_densities(
                    seed, config.episodes, config.density_low, config.density_high, config.protocol
                ),
                blind_spot,
                desc=f"expert, perception {perception}, evaluation seed {seed}",
                frames=False,  # the expert reads the simulator, never the image
            )
            drove += [{"perception": perception, "evaluation_seed": seed, **r} for r in seed_rows]
        rows += drove
        results[perception] = metrics(drove)
    result = {
        "driver": "scripted expert",
        "scenario": config.scenario,
        "settings": asdict(config),
        "by_perception": results,
    }
    write_results(Path(config.out), rows, result)
    return result


def format_table(result: dict) -> str:
    lines = [
        "| expert's perception | episodes | Succ. | Coll. | route-off | wrong dest. |",
        "|---|---|---|---|---|---|",
    ]
    for perception, m in result["by_perception"].items():
        lines.append(
            f"| {perception} | {m['episodes']} | {m['success_rate']:.0%} | "
            f"{m['collision_rate']:.0%} | {m['route_off_rate']:.0%} | "
            f"{m['wrong_destination_rate']:.0%} |"
        )
    return "\n".join(lines)


@one_line_errors
def main() -> None:
    config = draccus.parse(PerceptionBoundConfig)
    result = perception_bound(config)
    print(format_table(result))
    print(f"-> {Path(config.out) / 'metrics.json'}")


if __name__ == "__main__":
    main()
