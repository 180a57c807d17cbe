"""The paper's test protocol (Section V-A) for any checkpoint of the project.

    python -m evaluation.evaluate --checkpoint=outputs/overtake/pta-bc --episodes=50 --seeds=3 \
        --out=outputs/eval/overtake-pta-bc

No human guidance; traffic density drawn per episode in [0.6, 0.8] of training; a blind spot in
the camera; reset seeds from ``pipeline.protocol.evaluation_seeds``, disjoint from every training
seed. Writes ``episodes.csv`` (one row per episode, with the smoothness the paper's histograms
use) and ``metrics.json`` (per evaluation seed, and mean +- std across them).
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import numpy as np

from pipeline.policy_eval import evaluate_policy, metrics
from pipeline.protocol import (
    TEST_BLIND_SPOT,
    checkpoint_folder,
    evaluation_densities,
    evaluation_seeds,
    protocol_blind_spot,
)
from policies.checkpoint import load_policy
from policies.ensemble import EnsembleActor


@dataclass
class EvaluateConfig:
    checkpoint: str = "outputs/overtake/pta-bc"
    """Run folder, checkpoint folder or Hub id of any policy of the project."""
    scenario: str | None = None
    """Scenario to test in (default: the checkpoint's); another one is an error."""
    episodes: int = 50
    """Test episodes per evaluation seed (the paper: 50)."""
    seeds: int = 3
    """Evaluation seeds; each gets its own disjoint block of reset seeds and densities."""
    density_low: float = 0.6
    """Lowest traffic density, as a fraction of training (paper: 60%)."""
    density_high: float = 0.8
    """Highest traffic density (paper: 80%)."""
    blind_spot: str = TEST_BLIND_SPOT
    """The camera's blind spot (paper V-A): road_users (the protocol's: road users in the region
    are not perceived, the road is), empty (nothing perceived there: the bare surface), black (a
    dead patch of the sensor) or none."""
    out: str = "outputs/eval/overtake-pta-bc"
    """Folder for episodes.csv and metrics.json."""
    ensemble: list[str] = field(default_factory=list)
    """Further checkpoints (``--ensemble='[a,b]'``) that drive with ``checkpoint`` as one
    policy (``ensemble_reduce`` of their actions). Not in the paper; measured in the README
    ("Evaluation")."""
    ensemble_reduce: str = "mean"
    """How an ensemble combines its members' actions: mean or median."""


def evaluate(config: EvaluateConfig) -> dict:
    blind_spot = protocol_blind_spot(config.blind_spot, config.density_low, config.density_high)
    folders = [checkpoint_folder(c) for c in [config.checkpoint, *config.ensemble]]
    actors = [load_policy(folder, scenario=config.scenario) for folder in folders]
    actor = actors[0] if len(actors) == 1 else EnsembleActor(actors, config.ensemble_reduce)
    scenario = actor.config.scenario
    rows, per_seed = [], []
    for seed in range(config.seeds):
        densities = evaluation_densities(
            seed, config.episodes, config.density_low, config.density_high
        )
        seed_rows = evaluate_policy(
            actor,
            scenario,
            evaluation_seeds(seed, config.episodes),
            densities=densities,
            blind_spot=blind_spot,
        )
        rows += [{"evaluation_seed": seed, **row} for row in seed_rows]
        per_seed.append({"evaluation_seed": seed, **metrics(seed_rows)})
    keys = ("success_rate", "collision_rate", "distance_mean", "smoothness_mean", "return_mean")
    across = {
        key: {
            "mean": float(np.mean([m[key] for m in per_seed])),
            "std": float(np.std([m[key] for m in per_seed])),
        }
        for key in keys
    }
    result = {
        "checkpoint": str(config.checkpoint),
        "scenario": scenario,
        "policy": actor.config.kind if len(actors) == 1 else actor.kind,
        "ensemble": [str(c) for c in config.ensemble],
        "ensemble_reduce": config.ensemble_reduce if config.ensemble else None,
        "guidance": "none",
        "protocol": asdict(config),
        "pooled": metrics(rows),
        "across_seeds": across,
        "per_seed": per_seed,
    }
    write_results(Path(config.out), rows, result)
    return result


def write_results(out: Path, rows: list[dict], result: dict) -> None:
    """``episodes.csv`` (one row per episode) and ``metrics.json`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")


def read_episodes(folder: str | Path) -> list[dict]:
    """The rows of an evaluation folder's ``episodes.csv``, as strings."""
    path = Path(folder) / "episodes.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: give an evaluation folder (make evaluate)")
    with path.open() as f:
        return list(csv.DictReader(f))


def main() -> None:
    config = draccus.parse(config_class=EvaluateConfig)
    result = evaluate(config)
    pooled = result["pooled"]
    print(
        f"{result['policy']} on {result['scenario']}, {pooled['episodes']} test episodes "
        f"({config.seeds} seeds, density {config.density_low}-{config.density_high}, "
        f"blind spot {config.blind_spot}): collision {pooled['collision_rate']:.0%}, success "
        f"{pooled['success_rate']:.0%}, route-off {pooled['route_off_rate']:.0%}, wrong "
        f"destination {pooled['wrong_destination_rate']:.0%}, distance "
        f"{pooled['distance_mean']:.1f} +- {pooled['distance_std']:.1f} m -> "
        f"{Path(config.out) / 'metrics.json'}"
    )


if __name__ == "__main__":
    main()
