"""Drive episodes of a scenario with a scripted driver and print the outcome rates.

    python -m scenarios.drive --scenario=overtake --driver=expert --episodes=50 --seed=0

Episode ``i`` is reset with seed ``seed + i``. ``--json=PATH`` also writes the numbers.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
from tqdm import tqdm

from scenarios import ENV_IDS
from scenarios.experts import make_expert

DRIVERS = ("expert", "random", "zero")


@dataclass
class DriveConfig:
    scenario: str = "overtake"
    """Which scenario - overtake or left_turn."""
    driver: str = "expert"
    """expert (scripted, reads the true state), random (uniform in [-1, 1]) or zero (no input)."""
    episodes: int = 50
    """Number of episodes."""
    seed: int = 0
    """Episode i uses reset seed ``seed + i``; the random driver draws from ``seed`` too."""
    density: float = 1.0
    """Traffic density as a fraction of the training traffic."""
    blind_spot: str | None = None
    """Hide the camera's blind-spot region (test-time variant): empty or black (None: off)."""
    json: str | None = None
    """Write the summary as a JSON object to this path."""
    progress: bool = True
    """Show a progress bar."""


def drive(config: DriveConfig) -> dict:
    if config.scenario not in ENV_IDS:
        raise ValueError(f"unknown scenario {config.scenario!r}; choose one of {sorted(ENV_IDS)}")
    if config.driver not in DRIVERS:
        raise ValueError(f"unknown driver {config.driver!r}; choose one of {list(DRIVERS)}")
    if config.episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {config.episodes}")
    env = gym.make(
        ENV_IDS[config.scenario], density=config.density, blind_spot=config.blind_spot or False
    )
    expert = make_expert(config.scenario) if config.driver == "expert" else None
    rng = np.random.default_rng(config.seed)
    outcomes = {"success": 0, "collision": 0, "route_off": 0, "wrong_destination": 0}
    distances, steps, seconds = [], 0, 0.0
    episodes = range(config.episodes)
    bar = tqdm(episodes, desc=f"{config.scenario}/{config.driver}", disable=not config.progress)
    for episode in bar:
        env.reset(seed=config.seed + episode)
        if expert is not None:
            expert.reset()
        done, info = False, {}
        while not done:
            if config.driver == "expert":
                action = expert(env)
            elif config.driver == "random":
                action = rng.uniform(-1.0, 1.0, size=1).astype(np.float32)
            else:
                action = np.zeros(1, dtype=np.float32)
            start = time.perf_counter()
            _, _, terminated, truncated, info = env.step(action)
            seconds += time.perf_counter() - start
            steps += 1
            done = terminated or truncated
        for key, flag in (
            ("success", "is_success"),
            ("collision", "collision"),
            ("route_off", "route_off"),
            ("wrong_destination", "wrong_destination"),
        ):
            outcomes[key] += int(info[flag])
        distances.append(info["distance"])
        bar.set_postfix(success=f"{outcomes['success'] / (episode + 1):.0%}")
    env.close()
    n = config.episodes
    return {
        "scenario": config.scenario,
        "driver": config.driver,
        "episodes": n,
        "seed": config.seed,
        "density": config.density,
        "success_rate": outcomes["success"] / n,
        "collision_rate": outcomes["collision"] / n,
        "route_off_rate": outcomes["route_off"] / n,
        "wrong_destination_rate": outcomes["wrong_destination"] / n,
        "mean_distance": float(np.mean(distances)),
        "std_distance": float(np.std(distances)),
        "steps_per_s": steps / seconds if seconds > 0 else float("nan"),
    }


def format_summary(summary: dict) -> str:
    return (
        f"{summary['scenario']:<10} {summary['driver']:<7} {summary['episodes']} episodes: "
        f"success {summary['success_rate']:.0%}, collision {summary['collision_rate']:.0%}, "
        f"route-off {summary['route_off_rate']:.0%}, "
        f"wrong destination {summary['wrong_destination_rate']:.0%}, "
        f"distance {summary['mean_distance']:.1f} +- {summary['std_distance']:.1f} m, "
        f"{summary['steps_per_s']:.0f} steps/s"
    )


def main() -> None:
    config = draccus.parse(config_class=DriveConfig)
    summary = drive(config)
    print(format_summary(summary))
    if config.json:
        path = Path(config.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
