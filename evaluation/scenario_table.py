"""``make scenario-table``: expert, zero and random drivers on both scenarios, as a Markdown table.

python -m evaluation.scenario_table --episodes=50 --seed=0 --out=outputs/drive
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import draccus

from scenarios.drive import DRIVERS, DriveConfig, drive


@dataclass
class TableConfig:
    episodes: int = 50
    """Episodes per scenario and driver."""
    seed: int = 0
    """Episode i of every row uses reset seed ``seed + i``."""
    out: str = "outputs/drive"
    """Folder for one JSON summary per row and ``table.md``."""


def main() -> None:
    config = draccus.parse(config_class=TableConfig)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    last_seed = config.seed + config.episodes - 1
    lines = [
        f"{config.episodes} episodes per row, reset seeds {config.seed}..{last_seed}, "
        "training density",
        "",
        "| scenario | driver | success | collision | route-off | wrong dest. "
        "| distance [m] | steps/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for scenario in ("overtake", "left_turn"):
        for driver in DRIVERS:
            summary = drive(
                DriveConfig(
                    scenario=scenario, driver=driver, episodes=config.episodes, seed=config.seed
                )
            )
            (out / f"{scenario}-{driver}.json").write_text(json.dumps(summary, indent=2) + "\n")
            lines.append(
                f"| {scenario} | {driver} | {summary['success_rate']:.0%} | "
                f"{summary['collision_rate']:.0%} | {summary['route_off_rate']:.0%} | "
                f"{summary['wrong_destination_rate']:.0%} | "
                f"{summary['mean_distance']:.1f} ± {summary['std_distance']:.1f} | "
                f"{summary['steps_per_s']:.0f} |"
            )
    table = "\n".join(lines) + "\n"
    (out / "table.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
