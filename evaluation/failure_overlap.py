"""Do several policies fail the same test episodes, or each its own?

    python -m evaluation.failure_overlap --runs='[outputs/eval/a,outputs/eval/b]'

Reads the ``episodes.csv`` of evaluations of the same test episodes (``make evaluate`` with the
same ``EPISODES``, ``SEEDS`` and densities) and counts, per episode, how many of the policies
failed it. Failures that every policy shares point at hard (or impossible) episodes; failures
spread thinly over many episodes point at each policy's own errors, which more or better
training, not a different test, would remove.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import draccus

from evaluation.evaluate import read_episodes
from pipeline.cli import one_line_errors
from pipeline.policy_eval import OUTCOMES


@dataclass
class OverlapConfig:
    runs: list[str] = field(default_factory=list)
    """Evaluation folders (each with its ``episodes.csv``) of the same test episodes."""
    out: str | None = None
    """Also write the counts as JSON here (default - print only)."""


def read_outcomes(run: str) -> dict[tuple[int, float], str]:
    """(reset seed, density) -> success, collision, route_off, wrong_destination (or other)."""
    outcomes = {}
    for row in read_episodes(run):
        key = (int(row["seed"]), round(float(row["density"]), 6))
        outcomes[key] = next((name for name in OUTCOMES if row.get(name) == "True"), "other")
    return outcomes


def overlap(config: OverlapConfig) -> dict:
    if len(config.runs) < 2:
        raise ValueError("give at least two evaluation folders (--runs='[a,b]')")
    runs = {run: read_outcomes(run) for run in config.runs}
    episodes = set(next(iter(runs.values())))
    for run, outcomes in runs.items():
        if set(outcomes) != episodes:
            raise ValueError(
                f"{run} tested other episodes than {config.runs[0]}: evaluate every policy "
                "with the same EPISODES, SEEDS and densities"
            )
    failed_by = Counter(
        {e: sum(o[e] != "success" for o in runs.values()) for e in sorted(episodes)}
    )
    histogram = Counter(failed_by.values())
    success = {run: sum(v == "success" for v in o.values()) / len(o) for run, o in runs.items()}
    return {
        "policies": len(runs),
        "episodes": len(episodes),
        "success_rate": success,
        "episodes_failed_by_any": sum(n > 0 for n in failed_by.values()),
        "episodes_failed_by_k": {k: histogram[k] for k in range(1, len(runs) + 1)},
        "failed_by_all": [
            {"seed": key[0], "density": key[1], "outcomes": [o[key] for o in runs.values()]}
            for key, n in failed_by.items()
            if n == len(runs)
        ],
    }


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=OverlapConfig)
    result = overlap(config)
    for run, rate in result["success_rate"].items():
        print(f"{rate:6.1%}  {run}")
    k_line = ", ".join(f"{k}: {n}" for k, n in result["episodes_failed_by_k"].items())
    print(
        f"{result['episodes_failed_by_any']} of {result['episodes']} episodes failed by at least "
        f"one of {result['policies']} policies; episodes failed by k policies: {k_line}"
    )
    if config.out:
        Path(config.out).parent.mkdir(parents=True, exist_ok=True)
        Path(config.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
