"""Seeds and the scenario a dataset belongs to: what keeps evaluation episodes apart from
training, and the test set apart from the episodes that design decisions are made on.

Training episodes (recording, fine-tuning) are reset with seeds below
:data:`EVALUATION_SEED_BASE`. Evaluation episodes come in two protocols of the same kind (no
guidance, density 0.6-0.8 of training, the camera's blind spot) on seeds of their own
(:data:`PROTOCOLS`): the **validation** protocol for experiments, probes and every other design
decision, and the **test** protocol, used only for the reported tables. :func:`evaluation_seeds`
gives each its own block of reset seeds, disjoint from training and from the other protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from policies.config import OBJECT_ACTOR, OBJECT_KINDS
from scenarios.config import BLIND_SPOT_MODES
from scenarios.left_turn import LeftTurnEnv
from scenarios.overtake import OvertakeEnv

EVALUATION_SEED_BASE = 1_000_000
"""Evaluation seeds (both protocols) start here; training seeds stay below."""
SEEDS_PER_RUN = 10_000
"""Room for the episodes of one evaluation seed."""
EVALUATION_SEEDS = 100
"""Evaluation seeds per protocol (0-99): a protocol's reset seeds span 100 x 10,000."""
TEST_SEED_BASE = EVALUATION_SEED_BASE + EVALUATION_SEEDS * SEEDS_PER_RUN
"""The test protocol's first reset seed (2,000,000); the validation protocol's seeds lie below."""
TEST_BLIND_SPOT = "road_users"
"""The camera's blind spot under both protocols (see ``scenarios.config.BLIND_SPOT_MODES``)."""


@dataclass(frozen=True)
class Protocol:
    """A set of evaluation episodes: evaluation seed ``s``, episode ``k`` is reset with seed
    ``seed_base + 10,000 s + k`` at a density drawn for ``s``."""

    seed_base: int
    """Its first reset seed."""
    density_salt: int | None
    """Mixed into the generator of each evaluation seed's densities (None - the evaluation
    seed alone, as every test drew them up to commit 823f152)."""
    about: str
    """What it is for, as the report states it."""


PROTOCOLS = {
    "validation": Protocol(
        EVALUATION_SEED_BASE,
        None,
        "for experiments, probes and design decisions; its reset seeds and densities are those "
        "of every test up to commit 823f152, on which the design decisions so far were made",
    ),
    "test": Protocol(
        TEST_SEED_BASE, TEST_SEED_BASE, "fresh seeds, used only for the reported tables"
    ),
}
"""The two evaluation protocols: validation on reset seeds 1,000,000-1,999,999, test on
2,000,000-2,999,999."""


def protocol_named(name: str) -> Protocol:
    """The protocol ``name`` (validation or test), or a one-line ``ValueError``."""
    if name not in PROTOCOLS:
        raise ValueError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {name!r}")
    return PROTOCOLS[name]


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


def evaluation_seeds(seed: int, episodes: int, protocol: str = "validation") -> list[int]:
    """The reset seeds of evaluation seed ``seed`` under ``protocol``: disjoint from training,
    across ``seed`` values and between the protocols. The test protocol's seeds are given only
    when asked for by name: everything else (probes, the clone's check after behaviour
    cloning) draws validation episodes."""
    base = protocol_named(protocol).seed_base
    if not 0 <= episodes <= SEEDS_PER_RUN:
        raise ValueError(f"episodes must be in [0, {SEEDS_PER_RUN}], got {episodes}")
    if not 0 <= seed < EVALUATION_SEEDS:
        raise ValueError(
            f"evaluation seed {seed} is outside [0, {EVALUATION_SEEDS}): its reset seeds would "
            "leave the protocol's block; choose a smaller seed"
        )
    return [base + seed * SEEDS_PER_RUN + k for k in range(episodes)]


def check_test_size(episodes: int, seeds: int) -> None:
    """A test needs at least one episode per evaluation seed and one seed, and at most the
    protocol's 100 evaluation seeds of 10,000 episodes."""
    if not (1 <= episodes <= SEEDS_PER_RUN and 1 <= seeds <= EVALUATION_SEEDS):
        raise ValueError(
            f"a test needs --episodes in [1, {SEEDS_PER_RUN}] and --seeds in "
            f"[1, {EVALUATION_SEEDS}], got {episodes}, {seeds}"
        )


def evaluation_densities(
    seed: int, episodes: int, low: float, high: float, protocol: str = "validation"
) -> list[float]:
    """The traffic density of each episode of evaluation seed ``seed`` under ``protocol``,
    uniform in [low, high]."""
    salt = protocol_named(protocol).density_salt
    rng = np.random.default_rng(seed if salt is None else [salt, seed])
    return [float(d) for d in rng.uniform(low, high, size=episodes)]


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
    """Training reset seeds ``seed`` .. ``seed + episodes - 1`` stay below the evaluation seeds."""
    if seed < 0 or seed + episodes > EVALUATION_SEED_BASE:
        raise ValueError(
            f"training seeds {seed}..{seed + episodes - 1} reach the evaluation seeds "
            f"(>= {EVALUATION_SEED_BASE}); choose a smaller seed"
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
