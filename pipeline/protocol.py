"""Seeds and the scenario a dataset belongs to: what keeps test episodes apart from training.

Training episodes (recording, fine-tuning) are reset with seeds below :data:`TEST_SEED_BASE`;
every evaluation uses seeds from :func:`evaluation_seeds`, at or above it, so no test episode
ever replays a training episode's traffic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from policies.config import OBJECT_ACTOR, OBJECT_KINDS
from scenarios.config import BLIND_SPOT_MODES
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
SCENARIO_CAMERAS = {"overtake": OvertakeEnv.camera, "left_turn": LeftTurnEnv.camera}
"""The camera each scenario's frames come from."""
BASE_WIDTH = 80
"""The frame width the actor's default encoder (a 5x5 stride-5 first convolution) is made for."""


def frame_options(scenario: str) -> dict:
    """The ``PolicyConfig`` fields that fit the scenario's frame: its size, and a first
    convolution whose kernel and stride grow with the frame (``k`` times the 80-pixel width:
    ``5k`` x ``5k``, stride ``5k``), so that a larger frame gives the same tokens at the same
    cost per update rather than a slower learner."""
    if scenario not in SCENARIO_CAMERAS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIO_CAMERAS)}")
    camera = SCENARIO_CAMERAS[scenario]
    k = camera.width // BASE_WIDTH
    if camera.width % BASE_WIDTH or camera.height * BASE_WIDTH != 45 * camera.width:
        raise ValueError(f"{scenario}'s {camera.width}x{camera.height} frame is not 80x45 scaled")
    return {
        "height": camera.height,
        "width": camera.width,
        "kernel_sizes": (5 * k, 3),
        "strides": (5 * k, 2),
    }


def policy_options(kind: str, scenario: str) -> dict:
    """The ``PolicyConfig`` fields for a new actor of ``kind`` on ``scenario``: the frame's
    (:func:`frame_options`), and the object-level actors' own sizes (``objects``, ``pooled``)."""
    return {**frame_options(scenario), **(OBJECT_ACTOR if kind in OBJECT_KINDS else {})}


def evaluation_seeds(seed: int, episodes: int) -> list[int]:
    """The reset seeds of an evaluation run: disjoint from training and across ``seed`` values."""
    if not 0 <= episodes <= SEEDS_PER_RUN:
        raise ValueError(f"episodes must be in [0, {SEEDS_PER_RUN}], got {episodes}")
    return [TEST_SEED_BASE + seed * SEEDS_PER_RUN + k for k in range(episodes)]


def check_test_size(episodes: int, seeds: int) -> None:
    """A test needs at least one episode per evaluation seed and one seed."""
    if episodes < 1 or seeds < 1:
        raise ValueError(f"a test needs --episodes >= 1 and --seeds >= 1, got {episodes}, {seeds}")


def evaluation_densities(seed: int, episodes: int, low: float, high: float) -> list[float]:
    """The traffic density of each episode of evaluation seed ``seed``, uniform in [low, high]."""
    return [float(d) for d in np.random.default_rng(seed).uniform(low, high, size=episodes)]


def protocol_blind_spot(blind_spot: str, density_low: float, density_high: float) -> bool | str:
    """Check a test's ``--blind_spot`` and density range; the scenarios' ``blind_spot``
    argument for it (``none`` = False)."""
    if blind_spot not in ("none", *BLIND_SPOT_MODES):
        raise ValueError(
            f"--blind_spot must be none or one of {', '.join(BLIND_SPOT_MODES)}, got {blind_spot!r}"
        )
    if not 0.0 < density_low <= density_high <= 2.0:
        raise ValueError("need 0 < density_low <= density_high <= 2")
    return False if blind_spot == "none" else blind_spot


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
    if not str(path).strip():
        raise ValueError("no checkpoint given: pass CHECKPOINT=<run folder> (--checkpoint=...)")
    local = Path(path)
    if (local / "pretrained_model" / "config.json").exists():
        return str(local / "pretrained_model")
    return str(path)
