"""The paper's test protocol (Section V-A) for any checkpoint of the project.

    python -m evaluation.evaluate --checkpoint=outputs/overtake/pta-bc --episodes=50 --seeds=3 \
        --out=outputs/eval/overtake-pta-bc
    python -m evaluation.evaluate --checkpoint=... --protocol=validation   # for experiments

No human guidance; traffic density drawn per episode in [0.6, 0.8] of training; a blind spot in
the camera; reset seeds from ``pipeline.protocol.evaluation_seeds``, disjoint from every
training seed. ``--protocol`` picks the episodes: ``test`` (the default, fresh seeds kept for
the reported tables) or ``validation`` (seeds of their own, for experiments and design
decisions: what is chosen on them is not tested on them). Writes ``episodes.csv`` (one row per
episode, with the smoothness the paper's histograms use) and ``metrics.json`` (per evaluation
seed, and mean +- std across them); with ``--videos=n``, videos of the first n failed and the
first n successful episodes into ``videos/`` (``evaluation.visualize``). With ``--same_as=<an
earlier test's folder>`` a policy whose weights equal the one tested there, under the same
protocol, takes that test's episodes instead of driving them again (the protocol is
deterministic).
"""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import draccus
import numpy as np
import torch

from pipeline.cli import one_line_errors
from pipeline.perception import learned_perception
from pipeline.policy_eval import evaluate_policy, metrics
from pipeline.protocol import (
    TEST_BLIND_SPOT,
    check_test_size,
    checkpoint_folder,
    evaluation_densities,
    evaluation_seeds,
    protocol_blind_spot,
    protocol_named,
)
from policies.checkpoint import load_policy, weights_digest
from policies.device import resolve_device


@dataclass
class EvaluateConfig:
    checkpoint: str = "outputs/overtake/pta-bc"
    """Run folder, checkpoint folder or Hub id of any policy of the project."""
    scenario: str | None = None
    """Scenario to test in (default - the checkpoint's); another one is an error."""
    episodes: int = 50
    """Test episodes per evaluation seed (the paper - 50)."""
    seeds: int = 3
    """Evaluation seeds; each gets its own disjoint block of reset seeds and densities."""
    protocol: str = "test"
    """Whose episodes - test (reset seeds from 2,000,000, only for reported tables) or
    validation (from 1,000,000, for experiments and probes; the seeds of every test up to
    commit 823f152)."""
    density_low: float = 0.6
    """Lowest traffic density, as a fraction of training (the paper - 0.6)."""
    density_high: float = 0.8
    """Highest traffic density (the paper - 0.8)."""
    blind_spot: str = TEST_BLIND_SPOT
    """The camera's blind spot (paper V-A): road_users (the protocol's: road users in the region
    are not perceived, the road is), empty (nothing perceived there: the bare surface), black (a
    dead patch of the sensor) or none."""
    out: str | None = None
    """Folder for episodes.csv and metrics.json (default - ``outputs/eval/<run folder name>``,
    as ``make evaluate`` writes)."""
    videos: int = 0
    """Write videos of the first n failed and the first n successful episodes into out/videos/."""
    device: str = "auto"
    """auto|cpu|cuda; auto = CUDA when available."""
    threads: int = 1
    """Torch threads of the policy's forward passes on the CPU (one - a single state's forward
    gains nothing from a second, and two tests side by side on two threads each oversubscribe a
    2-core machine, 8 s per left-turn episode instead of 0.6 s, measured 2026-12-22)."""
    perception: str = "exact"
    """Where an object-level policy's road-user rows come from - exact (the simulator's list, the
    upper reference) or learned (``perception_model`` on the camera's frames)."""
    perception_model: str | None = None
    """The perception checkpoint for ``--perception=learned`` (folder or Hub id; default - the
    policy checkpoint's ``perception/`` folder)."""
    same_as: str | None = None
    """An earlier test's folder to reuse - where it tested equal weights under this protocol, its
    episodes are copied as this test's (naming it in ``same_as``) instead of driven again."""


PROTOCOL_FIELDS = (
    "protocol",
    "episodes",
    "seeds",
    "density_low",
    "density_high",
    "blind_spot",
    "perception",
)
"""The settings two tests must share to have the same episodes (with the scenario, the weights
and the perception model's weights)."""
FIELD_DEFAULTS = {"perception": "exact"}
"""What a test written before a field existed ran with."""


def default_out(checkpoint: str) -> str:
    """``outputs/eval/<name>``: the run folder's name (a checkpoint folder's parent, a Hub id's
    repository name)."""
    path = Path(str(checkpoint).rstrip("/"))
    name = path.parent.name if path.name == "pretrained_model" else path.name
    return str(Path("outputs/eval") / name)


def evaluate(config: EvaluateConfig) -> dict:
    """Drive the checkpoint through the protocol's episodes on ``config.threads`` torch threads
    (the caller's count restored after); write and return its metrics."""
    if config.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {config.threads}")
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return evaluate_on_threads(config)
    finally:
        torch.set_num_threads(threads)


def evaluate_on_threads(config: EvaluateConfig) -> dict:
    check_test_size(config.episodes, config.seeds)
    protocol_named(config.protocol)
    if config.out is None:
        config.out = default_out(config.checkpoint)
    blind_spot = protocol_blind_spot(config.blind_spot, config.density_low, config.density_high)
    if config.videos < 0:
        raise ValueError(f"--videos must be 0 or more, got {config.videos}")
    device = resolve_device(config.device)
    actor = load_policy(
        checkpoint_folder(config.checkpoint), scenario=config.scenario, device=device
    )
    scenario = actor.config.scenario
    perception = perception_for(config, actor)
    digest = weights_digest(actor)
    seen_by = weights_digest(perception) if perception is not None else None
    earlier = same_test(config, scenario, digest, seen_by)
    if earlier is not None:
        return copy_test(config, earlier)
    recorder = None
    if config.videos:
        from evaluation.visualize import SceneRecorder  # its video stack takes seconds to import

        recorder = SceneRecorder(Path(config.out) / "videos", config.videos)
    rows, per_seed = [], []
    for seed in range(config.seeds):
        if recorder is not None:
            recorder.context = f"eval{seed}_"
        densities = evaluation_densities(
            seed, config.episodes, config.density_low, config.density_high, config.protocol
        )
        reset_seeds = evaluation_seeds(seed, config.episodes, config.protocol)
        seed_rows = evaluate_policy(
            actor,
            scenario,
            reset_seeds,
            densities=densities,
            blind_spot=blind_spot,
            observer=recorder,
            perception=perception,
        )
        rows += [{"evaluation_seed": seed, **row} for row in seed_rows]
        per_seed.append(
            {"evaluation_seed": seed, "reset_seeds": [reset_seeds[0], reset_seeds[-1]],
             **metrics(seed_rows)}
        )  # fmt: skip
    if recorder is not None:
        recorder.close()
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
        "policy": actor.config.kind,
        "guidance": "none",
        "weights_digest": digest,
        "perception_digest": seen_by,
        "protocol": asdict(config),
        "pooled": metrics(rows),
        "across_seeds": across,
        "per_seed": per_seed,
        "videos": [] if recorder is None else [str(path) for path in recorder.paths],
    }
    write_results(Path(config.out), rows, result)
    return result


def perception_for(config: EvaluateConfig, actor) -> torch.nn.Module | None:
    """The perception model ``--perception`` asks for (None - the exact object list), its
    folder recorded in ``config.perception_model``."""
    if config.perception == "exact" and config.perception_model is not None:
        raise ValueError("--perception_model needs --perception=learned")
    model = learned_perception(
        config.perception,
        config.perception_model,
        actor.config.scenario,
        actor.config.observation,
        policy=config.checkpoint,
    )
    if model is not None:
        config.perception_model = model.source
    return model


def same_test(
    config: EvaluateConfig, scenario: str, digest: str, perception_digest: str | None = None
) -> dict | None:
    """The result in ``config.same_as`` if it tested these weights (``digest``) on ``scenario``
    under this protocol, through the same perception model (``perception_digest``; None -
    exact), and no videos are asked for; None otherwise."""
    if not config.same_as or config.videos:
        return None
    path = Path(config.same_as) / "metrics.json"
    if not path.exists():
        raise FileNotFoundError(f"--same_as: {path} is missing (give a test's folder)")
    earlier = json.loads(path.read_text())
    protocol = earlier.get("protocol", {})
    same = all(
        protocol.get(name, FIELD_DEFAULTS.get(name)) == getattr(config, name)
        for name in PROTOCOL_FIELDS
    )
    same = same and earlier.get("perception_digest") == perception_digest
    if same and earlier.get("scenario") == scenario and earlier.get("weights_digest") == digest:
        return earlier
    return None


def copy_test(config: EvaluateConfig, earlier: dict) -> dict:
    """This test's folder from the equal test in ``config.same_as``: its episodes, its metrics
    under this checkpoint's name."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(config.same_as) / "episodes.csv", out / "episodes.csv")
    result = {
        **earlier,
        "checkpoint": str(config.checkpoint),
        "protocol": asdict(config),
        "same_as": str(config.same_as),
        "videos": [],
    }
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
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


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=EvaluateConfig)
    result = evaluate(config)
    pooled = result["pooled"]
    print(
        f"{result['policy']} on {result['scenario']}, {pooled['episodes']} {config.protocol} "
        f"episodes ({config.seeds} seeds, density {config.density_low}-{config.density_high}, "
        f"blind spot {config.blind_spot}): collision {pooled['collision_rate']:.0%}, success "
        f"{pooled['success_rate']:.0%}, route-off {pooled['route_off_rate']:.0%}, wrong "
        f"destination {pooled['wrong_destination_rate']:.0%}, distance "
        f"{pooled['distance_mean']:.1f} +- {pooled['distance_std']:.1f} m -> "
        f"{Path(config.out) / 'metrics.json'}"
        + (f" (the episodes of {result['same_as']}: equal weights)" if "same_as" in result else "")
    )


if __name__ == "__main__":
    main()
