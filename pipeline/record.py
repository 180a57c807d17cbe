"""Record guided episodes into a LeRobot dataset (v3.0), with an MCAP log beside it.

    python -m pipeline.record --scenario=overtake --guide=surrogate --episodes=20 \
        --dataset=datasets/overtake-demos

Recording into an existing dataset appends after its episodes; another scenario or other
features is an error that writes nothing. Every finished episode survives Ctrl-C, SIGTERM and
SIGKILL (see ``pipeline.dataset``).
"""

from __future__ import annotations

import json
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import gymnasium as gym
from tqdm import tqdm

from guides import SurrogateConfig, SurrogateHuman
from guides.gamepad import GamepadGuide
from guides.keyboard import KeyboardGuide
from pipeline.dataset import features_for, total_episodes
from pipeline.mcap_log import McapLog
from pipeline.rollout import run_episode
from pipeline.writer import EpisodeWriter
from scenarios import ENV_IDS
from scenarios.config import RewardConfig

GUIDES = ("surrogate", "keyboard", "gamepad")


@dataclass
class RecordConfig:
    scenario: str = "overtake"
    """overtake or left_turn."""
    guide: str = "surrogate"
    """surrogate (a scripted stand-in), keyboard or gamepad (a person, in a pygame window)."""
    episodes: int = 20
    """Episodes to record."""
    dataset: str = "datasets/overtake-demos"
    """Dataset root; created, or appended to."""
    repo_id: str | None = None
    """Hub-style id stored in the dataset (default ``local/<folder name>``)."""
    seed: int = 0
    """Episode k of the dataset is reset with seed ``seed + k``."""
    density: float = 1.0
    """Traffic density (fraction of training traffic)."""
    rear_vacancy: float = 0.0
    """Overtaking: chance that each car coming from behind is left out of an episode (the
    scenario's ``rear_vacancy``; 0, the default, keeps the fixed counts of the study)."""
    density_low: float | None = None
    """Varied traffic: each episode draws its density uniformly in [density_low, density] from
    its seed (the scenario's ``density_low``); None, the default, keeps every episode at
    ``density``."""
    gamepad_profile: str = "gamepad"
    """Axis mapping of the gamepad guide: gamepad or g29 (Logitech G29 wheel and pedals)."""
    surrogate: SurrogateConfig = field(default_factory=SurrogateConfig)
    """How the surrogate human behaves."""


def make_training_env(
    scenario: str,
    density: float,
    rear_vacancy: float = 0.0,
    density_low: float | None = None,
    reward: RewardConfig | None = None,
) -> gym.Env:
    """The scenario as recording and fine-tuning drive it."""
    if not 0.0 <= rear_vacancy < 1.0:
        raise ValueError(f"rear_vacancy must be in [0, 1), got {rear_vacancy}")
    if rear_vacancy and scenario != "overtake":
        raise ValueError("rear_vacancy is an overtaking option (its cars coming from behind)")
    config = {"rear_vacancy": rear_vacancy} if rear_vacancy else {}
    if density_low is not None:
        config["density_low"] = density_low
    return gym.make(ENV_IDS[scenario], density=density, config=config or None, reward=reward)


def make_guide(config: RecordConfig):
    if config.guide == "surrogate":
        return SurrogateHuman(config.scenario, config.surrogate)
    action_name = "steering" if config.scenario == "overtake" else "pedal"
    if config.guide == "keyboard":
        return KeyboardGuide(action_name)
    if config.guide == "gamepad":
        return GamepadGuide(action_name, config.gamepad_profile)
    raise ValueError(f"unknown guide {config.guide!r}; choose one of {list(GUIDES)}")


def record(config: RecordConfig) -> dict:
    if config.scenario not in ENV_IDS:
        raise ValueError(f"unknown scenario {config.scenario!r}; choose one of {sorted(ENV_IDS)}")
    guide = make_guide(config)
    env = make_training_env(
        config.scenario, config.density, config.rear_vacancy, config.density_low
    )
    base = env.unwrapped
    root = Path(config.dataset)
    repo_id = config.repo_id or f"local/{root.name}"
    fps = base.config["policy_frequency"]
    writer = EpisodeWriter(root, repo_id, fps, features_for(base.ACTION_NAME), base.TASK)
    first = writer.next_episode
    run = time.strftime("%Y%m%d-%H%M%S")
    log_path = root / "logs" / f"{run}.mcap"
    # lerobot creates the dataset folder itself: until then the log waits beside it
    log = McapLog(log_path if writer.exists else root.parent / f".{root.name}-{run}.mcap", fps)
    stats = {"episodes": 0, "success": 0, "interventions": 0, "frames": 0}
    previous_sigterm = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        bar = tqdm(range(config.episodes), desc=f"record {config.scenario} ({guide.kind})")
        for k in bar:
            episode = first + k
            frames, summary = run_episode(env, guide, episode, config.seed + episode, log=log)
            writer.write(
                frames, {**summary.__dict__, "guide": guide.kind, "surrogate": guide.is_surrogate}
            )
            if log.path != log_path and writer.exists:
                log.move_to(log_path)
            stats["episodes"] += 1
            stats["success"] += int(summary.success)
            stats["interventions"] += summary.interventions
            stats["frames"] += len(frames)
            bar.set_postfix(success=f"{stats['success'] / stats['episodes']:.0%}")
    finally:
        log.close()
        env.close()
        writer.close()  # waits for the episodes still being written
        signal.signal(signal.SIGTERM, previous_sigterm)
        if log.path != log_path and writer.exists:
            log.move_to(log_path)
        if (root / "meta" / "info.json").exists():
            write_card(root, config.scenario, base.TASK)
    return {**stats, "dataset": str(root), "log": str(log.path)}


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)  # unwinds through ``finally`` like Ctrl-C: the log is closed


def write_card(root: Path, scenario: str, task: str) -> None:
    rows = []
    path = root / "meta" / "pta_episodes.jsonl"
    if path.exists():
        total = total_episodes(root)
        by_index = {}
        for line in path.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                by_index[row["index"]] = row  # a replayed journal may repeat a row
        rows = [by_index[i] for i in sorted(by_index) if i < total]
    guides = sorted(
        {
            ("surrogate (scripted stand-in, not a person)" if r["surrogate"] else r["guide"])
            for r in rows
        }
    )
    n = len(rows)
    success = sum(r["success"] for r in rows) / n if n else 0.0
    interventions = sum(r["interventions"] for r in rows)
    card = f"""---
tags: [LeRobot, pta-rlhg, highway-env, {scenario}]
---
# {root.name}

A LeRobotDataset v3.0 recorded by pta-rlhg on highway-env.

- scenario: `{scenario}` ({task})
- guide: {", ".join(guides) or "none"}
- episodes: {n}, frames: {sum(r["steps"] for r in rows)}
- success rate: {success:.0%}
- interventions: {interventions} ({sum(r["intervened_steps"] for r in rows)} guided steps)

Features: `observation.image` (45x80x3 RGB), `observation.state`, `action`, `next.reward`,
`next.done`, `complementary_info.is_intervention` (the guide was in control),
`complementary_info.policy_action` (the agent's proposal; equal to `action` in demonstrations),
`complementary_info.collision`, `complementary_info.is_success`, `complementary_info.distance`.
"""
    tmp = root / "README.md.tmp"
    tmp.write_text(card)
    tmp.replace(root / "README.md")


def main() -> None:
    config = draccus.parse(config_class=RecordConfig)
    result = record(config)
    print(
        f"recorded {result['episodes']} episodes ({result['frames']} frames) into "
        f"{result['dataset']}; guide: {config.guide}"
        f"{' (a scripted stand-in, not a person)' if config.guide == 'surrogate' else ''}; "
        f"log: {result['log']}"
    )


if __name__ == "__main__":
    main()
