"""Seeds and the scenario a dataset belongs to: what keeps test episodes apart from training.

Training episodes (recording, fine-tuning) are reset with seeds below :data:`TEST_SEED_BASE`;
every evaluation uses seeds from :func:`evaluation_seeds`, at or above it, so no test episode
ever replays a training episode's traffic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scenarios.left_turn import LeftTurnEnv
from scenarios.overtake import OvertakeEnv

TEST_SEED_BASE = 1_000_000
"""Evaluation seeds start here; training seeds stay below."""
TEST_BLIND_SPOT = "road_users"
"""The camera's blind spot under the test protocol (see ``scenarios.config.BLIND_SPOT_MODES``)."""
SEEDS_PER_RUN = 10_000
"""Room for the episodes of one evaluation seed."""

SCENARIO_TASKS = {"overtake": OvertakeEnv.TASK, "left_turn": LeftTurnEnv.TASK}
"""The task string each scenario writes into its datasets."""


def evaluation_seeds(seed: int, episodes: int) -> list[int]:
    """The reset seeds of an evaluation run: disjoint from training and across ``seed`` values."""
    if not 0 <= episodes <= SEEDS_PER_RUN:
        raise ValueError(f"episodes must be in [0, {SEEDS_PER_RUN}], got {episodes}")
    return [TEST_SEED_BASE + seed * SEEDS_PER_RUN + k for k in range(episodes)]


def evaluation_densities(seed: int, episodes: int, low: float, high: float) -> list[float]:
    """The traffic density of each episode of evaluation seed ``seed``, uniform in [low, high]."""
    return [float(d) for d in np.random.default_rng(seed).uniform(low, high, size=episodes)]


def check_training_seed(seed: int, episodes: int) -> None:
    if seed < 0 or seed + episodes > TEST_SEED_BASE:
        raise ValueError(
            f"training seeds {seed}..{seed + episodes - 1} reach the test seeds "
            f"(>= {TEST_SEED_BASE}); choose a smaller seed"
        )


def scenario_of_task(task: str) -> str:
    for scenario, known in SCENARIO_TASKS.items():
        if known == task:
            return scenario
    raise ValueError(f"no scenario writes the task {task!r}")


def checkpoint_folder(path: str | Path) -> str:
    """A run folder (``outputs/...``) stands for its ``pretrained_model/`` checkpoint; anything
    else (a checkpoint folder, a Hub id) is returned as it is."""
    local = Path(path)
    if (local / "pretrained_model" / "config.json").exists():
        return str(local / "pretrained_model")
    return str(path)
