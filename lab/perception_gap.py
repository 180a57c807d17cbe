"""Where a learned perception's closed-loop loss comes from: missed, false or imprecise objects.

    python -m lab.perception_gap --checkpoint=<object-level policy> --perception_model=<model>

The policy drives the test protocol's episodes once per mode; in every state the detector's rows
are matched to the simulator's exact rows of the same kind (nearest pairs within 2 m,
``evaluation.perception_eval.match``), and the policy reads:

- ``exact``: the simulator's rows (the reference);
- ``learned``: the detector's rows (what ``evaluate --perception=learned`` gives);
- ``missed``: the exact rows less those the detector missed - only the misses;
- ``false``: the exact rows plus the detections that match nothing - only the false objects;
- ``position``: the exact rows, the matched ones at the detector's positions - only its
  position errors;
- ``velocity``: the exact rows, the matched ones with the detector's velocities - only its
  velocity errors;
- ``settled``: as ``velocity``, but the road users the list has shown for fewer than two steps
  keep their exact velocities - how much of the velocities' cost is the first steps in view,
  where the older frame holds no motion of a road user;
- ``drawn``: the exact rows of the road users the frame draws at least one pixel of
  (``DrivingScenario.drawn_road_users``) - a perfect detector's, the camera's information bound.

A mode that loses as much as ``learned`` names the error that costs the driving.
Writes ``gap.json``: success and collision rate per mode.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch

from evaluation.perception_eval import match
from pipeline.cli import one_line_errors
from pipeline.policy_eval import drive_unguided, metrics
from pipeline.protocol import (
    TEST_BLIND_SPOT,
    checkpoint_folder,
    evaluation_densities,
    evaluation_seeds,
)
from policies.checkpoint import load_policy
from policies.perception import Tracker, load_perception
from scenarios.base import STATE_FIELDS
from scenarios.state import FrameStacker, object_state

MODES = ("exact", "learned", "missed", "false", "position", "velocity", "settled", "drawn")
SETTLED_STEPS = 2
"""Steps in view after which ``settled`` gives a road user the detector's velocity."""


@dataclass
class GapConfig:
    checkpoint: str = "outputs/left_turn/tebc"
    """An object-level policy (run or checkpoint folder)."""
    perception_model: str = "outputs/left_turn/perception"
    """The perception checkpoint."""
    modes: list[str] = field(default_factory=lambda: list(MODES))
    """Which modes to drive (quote ``"false"`` on the command line: draccus reads a bare false as
    the boolean)."""
    episodes: int = 50
    """Test episodes per evaluation seed."""
    seeds: int = 3
    """Evaluation seeds of the test protocol."""
    protocol: str = "test"
    """Whose episodes: test (the reported breakdowns) or validation (experiments that tune)."""
    out: str = "outputs/lab/perception_gap"
    """Folder for gap.json."""


class BlendedAgent:
    """An object-level policy reading the exact rows, the detector's, or a blend (``MODES``)."""

    def __init__(self, actor, perception, mode: str, radius: float = 2.0, env=None) -> None:
        self.actor, self.perception, self.mode, self.radius = actor, perception, mode, radius
        self.env = env  # the scenario, for ``drawn`` and ``settled``
        self.frames = FrameStacker()
        self.tracker = Tracker(perception.config)
        self.ages: dict[int, int] = {}
        self.scales = (perception.config.position_scale, perception.config.velocity_scale)

    def reset(self) -> None:
        self.frames = FrameStacker()
        self.tracker.reset()
        self.ages: dict[int, int] = {}

    def _steps_in_view(self, rows: int) -> np.ndarray:
        """Per exact row, the steps the list has shown its road user before this one."""
        users = self.env.unwrapped._shown_road_users()[:rows]
        self.ages = {id(user): self.ages.get(id(user), -1) + 1 for user in users}
        ages = np.full(rows, SETTLED_STEPS)
        ages[: len(users)] = [self.ages[id(user)] for user in users]
        return ages

    def rows(self, truth: np.ndarray, found: np.ndarray) -> np.ndarray:
        if self.mode == "exact":
            return truth
        if self.mode == "learned":
            return found
        p, v = self.scales
        settled = (
            self._steps_in_view(len(truth)) >= SETTLED_STEPS if self.mode == "settled" else None
        )
        out, extra = [], []
        for kind in (0.0, 1.0):
            t, f = truth[truth[:, 4] == kind], found[found[:, 4] == kind]
            own = settled[truth[:, 4] == kind] if settled is not None else None
            pairs = match(t * [p, p, v, v, 1], f * [p, p, v, v, 1], self.radius)
            matched_t = {i: j for i, j, _ in pairs}
            matched_f = set(matched_t.values())
            for i, row in enumerate(t):
                if i not in matched_t:
                    if self.mode != "missed":
                        out.append(row)
                    continue
                row = row.copy()
                if self.mode == "position":
                    row[:2] = f[matched_t[i], :2]
                elif self.mode == "velocity" or (self.mode == "settled" and own[i]):
                    row[2:4] = f[matched_t[i], 2:4]
                out.append(row)
            if self.mode == "false":
                extra += [f[j] for j in range(len(f)) if j not in matched_f]
        rows = sorted(out + extra, key=lambda r: r[0] ** 2 + r[1] ** 2)[: len(truth)]
        table = np.zeros_like(truth)
        table[:, 4] = -1.0
        if rows:
            table[: len(rows)] = np.asarray(rows)
        return table

    @torch.inference_mode()
    def __call__(self, observation: dict) -> np.ndarray:
        state = self.frames(observation["image"])
        speed = float(observation["state"][STATE_FIELDS.index("speed")])
        found, ego_velocity = self.perception.detect_numpy(state, speed)
        found = self.tracker(found, ego_velocity)
        if self.mode == "drawn":
            rows = self.env.unwrapped.drawn_road_users(observation["image"])
        else:
            rows = self.rows(observation["objects"], found)
        policy_state = torch.from_numpy(object_state(rows, observation["state"]))[None]
        return np.clip(self.actor(policy_state).numpy()[0], -1, 1).astype(np.float32)


def perception_gap(config: GapConfig) -> dict:
    torch.set_num_threads(1)
    unknown = set(config.modes) - set(MODES)
    if unknown:
        raise ValueError(f"unknown modes {sorted(unknown)}; choose from {list(MODES)}")
    actor = load_policy(checkpoint_folder(config.checkpoint)).eval()
    perception = load_perception(config.perception_model)
    scenario = actor.config.scenario
    result = {
        "checkpoint": config.checkpoint,
        "perception_model": config.perception_model,
        "episodes": config.episodes * config.seeds,
        "protocol": config.protocol,
        "modes": {},
    }
    for mode in config.modes:
        rows = []
        for seed in range(config.seeds):
            seeds = evaluation_seeds(seed, config.episodes, config.protocol)
            densities = evaluation_densities(seed, config.episodes, 0.6, 0.8, config.protocol)
            rows += drive_unguided(
                lambda env, mode=mode: BlendedAgent(actor, perception, mode, env=env),
                scenario,
                seeds,
                densities,
                TEST_BLIND_SPOT,
                desc=f"{mode} seed {seed}",
            )
        m = metrics(rows)
        result["modes"][mode] = {
            "success_rate": m["success_rate"],
            "collision_rate": m["collision_rate"],
        }
        print(f"{mode:<9} success {m['success_rate']:.1%}, collisions {m['collision_rate']:.1%}")
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gap.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


@one_line_errors
def main() -> None:
    perception_gap(draccus.parse(config_class=GapConfig))


if __name__ == "__main__":
    main()
