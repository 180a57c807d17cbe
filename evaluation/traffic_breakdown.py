"""Outcomes of an overtaking evaluation split by the traffic each episode started with.

    python -m evaluation.traffic_breakdown --run=outputs/eval/overtake-pta-bc

Each row of the run's ``episodes.csv`` is reset again with its seed and density, and the scene
is counted: is there a car coming from behind in lane 2, and in lane 3, when the episode starts?
At training density every episode has both; under the test protocol's lower traffic some lack
one, and this table shows what a policy does then.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import draccus
import gymnasium as gym

from evaluation.evaluate import read_episodes
from pipeline.cli import one_line_errors
from pipeline.policy_eval import OUTCOMES
from scenarios import ENV_IDS


@dataclass
class BreakdownConfig:
    run: str = "outputs/eval/overtake-pta-bc"
    """An evaluation folder (its ``episodes.csv``) of an overtaking policy."""


def cars_from_behind(env) -> dict[str, bool]:
    """Which lanes hold a vehicle behind the ego at the start of the episode (paper lanes)."""
    base = env.unwrapped
    ego = base.vehicle
    behind = {2: False, 3: False}
    for other in base.road.vehicles:
        if other is ego:
            continue
        lane = base.paper_lane(other)
        if lane in behind and other.position[0] < ego.position[0]:
            behind[lane] = True
    return {"lane 2": behind[2], "lane 3": behind[3]}


def breakdown(config: BreakdownConfig) -> list[dict]:
    rows = read_episodes(config.run)
    path = Path(config.run) / "episodes.csv"
    if "wrong_destination" not in rows[0]:
        raise ValueError(f"{path} predates the wrong_destination column: evaluate again")
    envs: dict[float, gym.Env] = {}
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in rows:
        density = float(row["density"])
        if density not in envs:
            envs[density] = gym.make(ENV_IDS["overtake"], density=density)
        envs[density].reset(seed=int(row["seed"]))
        scene = cars_from_behind(envs[density])
        groups[(scene["lane 2"], scene["lane 3"])].append(row)
    for env in envs.values():
        env.close()
    table = []
    for (lane2, lane3), members in sorted(groups.items(), reverse=True):
        entry = {"car behind in lane 2": lane2, "car behind in lane 3": lane3}
        entry["episodes"] = len(members)
        for outcome in OUTCOMES:
            entry[outcome] = sum(r[outcome] == "True" for r in members) / len(members)
        table.append(entry)
    return table


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=BreakdownConfig)
    table = breakdown(config)
    print("| car behind in lane 2 | in lane 3 | episodes | " + " | ".join(OUTCOMES) + " |")
    print("|---|---|---|" + "---|" * len(OUTCOMES))
    for e in table:
        cells = [f"{100 * e[o]:.0f}%" for o in OUTCOMES]
        lanes = ["yes" if e["car behind in lane 2"] else "no"]
        lanes.append("yes" if e["car behind in lane 3"] else "no")
        print(f"| {lanes[0]} | {lanes[1]} | {e['episodes']} | " + " | ".join(cells) + " |")
    out = Path(config.run) / "traffic_breakdown.json"
    out.write_text(json.dumps(table, indent=2) + "\n")


if __name__ == "__main__":
    main()
