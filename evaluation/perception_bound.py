"""What an overtaking driver reaches under the test protocol knowing only what the camera shows.

    python -m evaluation.perception_bound --episodes=50 --seeds=3

The scripted expert drives the test protocol's episodes (the reset seeds, densities and blind
spot of ``make evaluate``, no guidance) once per perception: ``full`` knows every vehicle (the
demonstrator); ``camera`` judges its gaps from the vehicles the ego's camera frame shows at that
step, as a policy on the current frames must; ``camera_memory`` adds every vehicle seen earlier
in the episode, extrapolated at its last seen velocity (a driver that remembers). The expert is
not a learned policy: the ``camera`` row is what good decisions on the frame's information
reach, a reference for what learning from that camera can be expected to give. Writes
``metrics.json`` and ``episodes.csv`` to ``--out``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
from tqdm import tqdm

from pipeline.policy_eval import SMOOTHNESS_FIELD, metrics
from pipeline.protocol import TEST_BLIND_SPOT, evaluation_densities, evaluation_seeds
from pipeline.rollout import run_episode
from scenarios import ENV_IDS
from scenarios.base import STATE_FIELDS
from scenarios.config import BLIND_SPOT_MODES
from scenarios.experts import OvertakeExpert


@dataclass
class ExpertSettings:
    """``OvertakeExpert``'s constructor options; the defaults are the demonstrator's."""

    front_margin: float = 6.0
    """Gap to the next lane's leader: at least this [m] ..."""
    front_headway: float = 1.5
    """... plus this [s] x the closing speed."""
    rear_margin: float = 5.0
    """Gap to the next lane's follower: at least this [m] ..."""
    rear_headway: float = 1.5
    """... plus this [s] x the follower's closing speed."""
    lane_change_heading: float = 0.12
    """Heading cap while it changes lanes [rad]."""


@dataclass
class PerceptionBoundConfig:
    episodes: int = 50
    """Test episodes per evaluation seed (the protocol's 50)."""
    seeds: int = 3
    """Evaluation seeds (the same reset seeds and densities as ``make evaluate``)."""
    density_low: float = 0.6
    """Lowest test density, as a fraction of training."""
    density_high: float = 0.8
    """Highest test density."""
    blind_spot: str = TEST_BLIND_SPOT
    """The camera's blind spot: road_users (the protocol's), empty, black or none."""
    perceptions: list[str] = field(default_factory=lambda: list(OvertakeExpert.PERCEPTIONS))
    """Which perceptions to drive with (``OvertakeExpert.PERCEPTIONS``)."""
    expert: ExpertSettings = field(default_factory=lambda: ExpertSettings())
    """The expert's gap acceptance and lane-change briskness (``--expert.rear_margin=3``, ...)."""
    out: str = "outputs/eval/perception-bound"
    """Folder for metrics.json and episodes.csv."""


class _ExpertAgent:
    """The expert as a rollout agent: it reads the environment, not the observation."""

    def __init__(self, expert: OvertakeExpert, env) -> None:
        self.expert, self.env = expert, env

    def reset(self) -> None:
        self.expert.reset()

    def __call__(self, observation: dict):
        return self.expert(self.env)


def perception_bound(config: PerceptionBoundConfig) -> dict:
    if config.blind_spot not in ("none", *BLIND_SPOT_MODES):
        raise ValueError(
            f"--blind_spot must be none or one of {', '.join(BLIND_SPOT_MODES)}, "
            f"got {config.blind_spot!r}"
        )
    unknown = set(config.perceptions) - set(OvertakeExpert.PERCEPTIONS)
    if unknown or not config.perceptions:
        raise ValueError(
            f"--perceptions must name some of {list(OvertakeExpert.PERCEPTIONS)}, "
            f"got {config.perceptions}"
        )
    episodes = [
        (seed, reset_seed, density)
        for seed in range(config.seeds)
        for reset_seed, density in zip(
            evaluation_seeds(seed, config.episodes),
            evaluation_densities(seed, config.episodes, config.density_low, config.density_high),
            strict=True,
        )
    ]
    blind_spot = False if config.blind_spot == "none" else config.blind_spot
    lateral = STATE_FIELDS.index(SMOOTHNESS_FIELD["overtake"])
    rows, results = [], {}
    for perception in config.perceptions:
        envs: dict[float, gym.Env] = {}
        drove = []
        for k, (seed, reset_seed, density) in enumerate(
            tqdm(episodes, desc=f"expert, perception {perception}")
        ):
            key = round(density, 6)
            if key not in envs:
                envs[key] = gym.make(ENV_IDS["overtake"], density=key, blind_spot=blind_spot)
            expert = OvertakeExpert(perception=perception, **asdict(config.expert))
            agent = _ExpertAgent(expert, envs[key].unwrapped)
            frames, summary = run_episode(envs[key], None, k, reset_seed, agent=agent)
            drove.append(
                {
                    "perception": perception,
                    "evaluation_seed": seed,
                    "seed": reset_seed,
                    "density": key,
                    "success": summary.success,
                    "collision": summary.collision,
                    "route_off": summary.route_off,
                    "wrong_destination": summary.wrong_destination,
                    "distance": summary.distance,
                    "return": summary.reward,
                    "steps": summary.steps,
                    "smoothness": float(np.mean([abs(f.state[lateral]) for f in frames])),
                }
            )
        for env in envs.values():
            env.close()
        rows += drove
        results[perception] = metrics(drove)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    with (out / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    result = {"driver": "scripted expert", "settings": asdict(config), "by_perception": results}
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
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


def main() -> None:
    config = draccus.parse(PerceptionBoundConfig)
    result = perception_bound(config)
    print(format_table(result))
    print(f"-> {Path(config.out) / 'metrics.json'}")


if __name__ == "__main__":
    main()
