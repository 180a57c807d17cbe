"""Does a policy look at the road users? Its action with and without them in its frames.

    python -m evaluation.road_user_probe --checkpoint=outputs/study-demo/left_turn/tebc \
        --episodes=20 --out=outputs/eval/road-user-probe.json

The scenario's scripted expert (deciding on what the camera shows) drives test-protocol episodes
(evaluation seed 0's reset seeds and densities, the protocol's blind spot). At every step the
policy is given its two real frames and the same two frames rendered without the other cars,
and without the pedestrians (where the scenario has any). A policy that reacts to the traffic
changes its action when the traffic vanishes; one that has learned only the road layout around
the ego does not. Reported: the mean absolute change of the action for each removal, over all
steps and over the steps where the expert's action is far from neutral (|action| > 0.5: braking
or accelerating hard, steering hard), and the correlation of the policy's action with the
expert's. The policy never drives, so every checkpoint meets the same states.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from pipeline.cli import one_line_errors
from pipeline.protocol import (
    TEST_BLIND_SPOT,
    checkpoint_folder,
    evaluation_densities,
    evaluation_seeds,
    protocol_blind_spot,
)
from policies.checkpoint import load_policy
from scenarios import ENV_IDS
from scenarios.experts import make_expert
from scenarios.state import policy_state

REMOVALS = ("cars", "pedestrians")
"""What the probe takes out of the frames: every vehicle but the ego, every pedestrian."""


@dataclass
class RoadUserProbeConfig:
    checkpoint: str = "outputs/study-demo/left_turn/tebc"
    """Run folder, checkpoint folder or Hub id of the policy."""
    episodes: int = 20
    """Test-protocol episodes the expert drives (evaluation seed 0's first ones)."""
    density_low: float = 0.6
    """Lowest traffic density (the protocol's)."""
    density_high: float = 0.8
    """Highest traffic density (the protocol's)."""
    threads: int = 1
    """torch CPU threads."""
    out: str | None = None
    """JSON file for the results (default - print only)."""


def render_without(base, removal: str | None) -> np.ndarray:
    """The camera frame now, with the ``removal`` road users left out of the drawing only."""
    road = base.road
    vehicles, objects = road.vehicles, road.objects
    if removal == "cars":
        road.vehicles = [base.vehicle]
    elif removal == "pedestrians":
        road.objects = []
    try:
        return base.camera_image()
    finally:
        road.vehicles, road.objects = vehicles, objects


def probe_episode(actor, env, expert, seed: int) -> list[dict]:
    """One expert-driven episode: per step the expert's action and the policy's on each view."""
    env.reset(seed=seed)
    base = env.unwrapped
    expert.reset()
    views = (None, *REMOVALS)
    previous: dict = {}
    steps = []
    while True:
        frames = {view: render_without(base, view) for view in views}
        states = np.stack([policy_state(previous.get(v, frames[v]), frames[v]) for v in views])
        previous = frames
        with torch.inference_mode():
            actions = actor(torch.from_numpy(states))[:, 0].numpy()
        expert_action = np.asarray(expert(base), np.float32).reshape(1)
        named = dict(zip(("real", *REMOVALS), map(float, actions), strict=True))
        steps.append({"expert": float(expert_action[0]), **named})
        _, _, terminated, truncated, _ = env.step(expert_action)
        if terminated or truncated:
            return steps


def summarise(steps: list[dict]) -> dict:
    expert = np.array([s["expert"] for s in steps])
    real = np.array([s["real"] for s in steps])
    decisive = np.abs(expert) > 0.5
    result = {
        "steps": len(steps),
        "decisive_fraction": float(decisive.mean()),
        "correlation_with_expert": float(np.corrcoef(expert, real)[0, 1]),
    }
    for removal in REMOVALS:
        change = np.abs(real - np.array([s[removal] for s in steps]))
        result[f"change_without_{removal}"] = float(change.mean())
        result[f"change_without_{removal}_decisive"] = (
            float(change[decisive].mean()) if decisive.any() else None
        )
    return result


def road_user_probe(config: RoadUserProbeConfig) -> dict:
    if config.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {config.episodes}")
    blind_spot = protocol_blind_spot(TEST_BLIND_SPOT, config.density_low, config.density_high)
    torch.set_num_threads(config.threads)
    actor = load_policy(checkpoint_folder(config.checkpoint)).eval()
    if actor.config.observation != "frames":
        raise ValueError(
            f"{config.checkpoint} holds an object-level policy: the probe redraws frames, which "
            "it does not read"
        )
    scenario = actor.config.scenario
    expert = make_expert(scenario, perception="camera")
    seeds = evaluation_seeds(0, config.episodes)
    densities = evaluation_densities(0, config.episodes, config.density_low, config.density_high)
    steps: list[dict] = []
    for seed, density in tqdm(list(zip(seeds, densities, strict=True)), desc="road-user probe"):
        env = gym.make(ENV_IDS[scenario], blind_spot=blind_spot, density=density)
        try:
            steps += probe_episode(actor, env, expert, seed)
        finally:
            env.close()
    result = {"scenario": scenario, **summarise(steps), "config": asdict(config)}
    if config.out:
        Path(config.out).parent.mkdir(parents=True, exist_ok=True)
        Path(config.out).write_text(json.dumps(result, indent=2) + "\n")
    return result


@one_line_errors
def main() -> None:
    result = road_user_probe(draccus.parse(config_class=RoadUserProbeConfig))
    print(
        f"{result['scenario']}, {result['steps']} expert-driven steps: the policy's action "
        f"changes by {result['change_without_cars']:.3f} without the other cars and by "
        f"{result['change_without_pedestrians']:.3f} without the pedestrians (mean |change|); "
        f"correlation with the expert's action {result['correlation_with_expert']:.2f}"
    )


if __name__ == "__main__":
    main()
