"""Record guided episodes into a LeRobot dataset (v3.0), with an MCAP log beside it.

    python -m pipeline.record --scenario=overtake --guide=surrogate --episodes=20 \
        --dataset=datasets/overtake-demos

Recording into an existing dataset appends after its episodes; another scenario or other
features is an error that writes nothing. Every finished episode survives Ctrl-C, SIGTERM and
SIGKILL (see ``pipeline.dataset``).
"""

from __future__ import annotations

import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
from tqdm import tqdm

from guides import SurrogateConfig
from pipeline.dataset import features_for
from pipeline.mcap_log import McapLog
from pipeline.rollout import run_episode
from pipeline.session import make_guide, make_training_env, write_card
from pipeline.writer import EpisodeWriter
from scenarios import ENV_IDS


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


def record(config: RecordConfig) -> dict:
    if config.scenario not in ENV_IDS:
        raise ValueError(f"unknown scenario {config.scenario!r}; choose one of {sorted(ENV_IDS)}")
    guide = make_guide(config.scenario, config.guide, config.surrogate, config.gamepad_profile)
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
