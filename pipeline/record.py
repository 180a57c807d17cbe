"""Record guided episodes into a LeRobot dataset (v3.0), with an MCAP log beside it.

    python -m pipeline.record --scenario=overtake --guide=surrogate --episodes=20 \
        --dataset=datasets/overtake-demos
    python -m pipeline.record --scenario=overtake --guide=keyboard --episodes=20 \
        --dataset=datasets/overtake-mine --realtime_factor=0.5

Recording into an existing dataset appends after its episodes; another scenario or other
features is an error that writes nothing. Every finished episode survives Ctrl-C, SIGTERM and
SIGKILL (see ``pipeline.dataset``).

A person (keyboard, gamepad, g29) drives in real time and runs the session from the window
(``guides.person``): Space starts each episode after a countdown, P pauses, Backspace on the
end-of-episode screen discards the episode just driven (it is driven again, same seed), Esc or
closing the window ends the session with every finished episode kept. ``--episodes`` counts the
episodes kept.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from guides import SessionEnded, SurrogateConfig
from pipeline.cli import one_line_errors, parse_with_defaults
from pipeline.dataset import scenario_features
from pipeline.mcap_log import McapLog
from pipeline.recipes import record_defaults
from pipeline.rollout import run_episode
from pipeline.session import guide_of, make_training_env, write_card
from pipeline.writer import EpisodeWriter
from scenarios import ENV_IDS
from scenarios.config import RewardConfig


@dataclass
class RecordConfig:
    scenario: str = "overtake"
    """overtake or left_turn."""
    guide: str = "surrogate"
    """surrogate (a scripted stand-in), keyboard, gamepad or g29 (a person, in a window; g29 - the
    gamepad guide with the Logitech G29 wheel and pedals' axes)."""
    episodes: int = 20
    """Episodes to record (a person's discarded episodes do not count)."""
    dataset: str = "datasets/overtake-demos"
    """Dataset root; created, or appended to."""
    repo_id: str | None = None
    """Hub-style id stored in the dataset (default ``local/<folder name>``)."""
    seed: int = 0
    """Episode k of the dataset is reset with seed ``seed + k``."""
    density: float = 1.0
    """Traffic density (fraction of training traffic)."""
    rear_vacancy: float = 0.0
    """Overtaking - chance that each car coming from behind is left out of an episode (the
    scenario's ``rear_vacancy``; 0, the default, keeps the fixed counts of the study)."""
    density_low: float | None = None
    """Varied traffic - each episode draws its density uniformly in [density_low, density] from
    its seed (the scenario's ``density_low``); None, the default, keeps every episode at
    ``density``."""
    realtime_factor: float = 1.0
    """A person's episodes run at this times real time (0.5 - half speed); not the surrogate's."""
    countdown: int = 3
    """Seconds of countdown after a person presses Space, before each episode starts."""
    duration: float | None = None
    """Simulated seconds per episode (None - the scenario's own, 15 s overtaking, 35 s left
    turn)."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    """Reward constants the episodes are rewarded with (``--reward.speed_weight=0.02``, ...);
    each episode stores them, and a fine-tuning run that preloads the demonstrations must use
    the same."""
    surrogate: SurrogateConfig = field(default_factory=SurrogateConfig)
    """How the surrogate human behaves."""
    workers: int = 1
    """The surrogate's episodes driven at once, each worker a process with its own simulator;
    the dataset is the same as with one (episode k is reset with seed ``seed + k`` and the
    surrogate draws its noise per episode). A person drives one at a time."""


def record(config: RecordConfig) -> dict:
    _check(config)
    guide = guide_of(config)
    env = _recording_env(config)
    base = env.unwrapped
    root = Path(config.dataset)
    repo_id = config.repo_id or f"local/{root.name}"
    fps = base.config["policy_frequency"]
    writer = EpisodeWriter(root, repo_id, fps, scenario_features(env), base.TASK)
    run = time.strftime("%Y%m%d-%H%M%S")
    log_path = root / "logs" / f"{run}.mcap"
    # lerobot creates the dataset folder itself: until then the log waits beside it
    log = McapLog(log_path if writer.exists else root.parent / f".{root.name}-{run}.mcap", fps)
    stats = {"episodes": 0, "discarded": 0, "success": 0, "interventions": 0, "frames": 0}
    previous_sigterm = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        _session(config, env, guide, writer, log, log_path, stats)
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


def _recording_env(config: RecordConfig):
    env = make_training_env(
        config.scenario, config.density, config.rear_vacancy, config.density_low, config.reward
    )
    if config.duration is not None:
        env.unwrapped.config["duration"] = float(config.duration)
    return env


def _check(config: RecordConfig) -> None:
    if config.scenario not in ENV_IDS:
        raise ValueError(f"unknown scenario {config.scenario!r}; choose one of {sorted(ENV_IDS)}")
    if not config.realtime_factor > 0:
        raise ValueError(f"realtime_factor must be > 0, got {config.realtime_factor}")
    if config.duration is not None and not config.duration > 0:
        raise ValueError(f"duration must be > 0 seconds, got {config.duration}")
    if config.workers < 1:
        raise ValueError(f"workers must be at least 1, got {config.workers}")
    if config.workers > 1 and config.guide != "surrogate":
        raise ValueError(f"a person drives one episode at a time: --workers=1 with {config.guide}")


def _session(config, env, guide, writer, log, log_path, stats) -> None:
    """Drive until ``config.episodes`` are kept, or until the person ends the session."""
    bar = tqdm(total=config.episodes, desc=f"record {config.scenario} ({guide.kind})")
    held = HeldLog(log)
    driven = (
        _driven_in_workers(config, writer.next_episode)
        if config.workers > 1
        else _driven_here(config, env, guide, writer.next_episode, stats)
    )
    try:
        for frames, summary, messages in driven:
            held.messages = messages
            if not guide.review(summary):
                held.drop()
                stats["discarded"] += 1
                _report(summary, "discarded", guide)
                continue
            held.commit()
            writer.write(
                frames, {**summary.__dict__, "guide": guide.kind, "surrogate": guide.is_surrogate}
            )
            if log.path != log_path and writer.exists:
                log.move_to(log_path)
            stats["episodes"] += 1
            stats["success"] += int(summary.success)
            stats["interventions"] += summary.interventions
            stats["frames"] += len(frames)
            _report(summary, "kept", guide)
            bar.update(1)
            bar.set_postfix(success=f"{stats['success'] / stats['episodes']:.0%}")
    except SessionEnded as ended:
        print(f"session ended: {ended}", file=sys.stderr, flush=True)
    finally:
        driven.close()
        bar.close()


def _driven_here(config, env, guide, first: int, stats: dict) -> Iterator[tuple]:
    """Episodes driven in this process, ``(frames, summary, log messages)``; a discarded
    episode is driven again with its seed."""
    while stats["episodes"] < config.episodes:
        yield _drive(env, guide, config, first + stats["episodes"])


def _drive(env, guide, config: RecordConfig, episode: int) -> tuple:
    """One episode with its seed: ``(frames, summary, the MCAP messages it logged)``."""
    collected = HeldLog(None)
    frames, summary = run_episode(env, guide, episode, config.seed + episode, log=collected)
    return frames, summary, collected.messages


def _driven_in_workers(config, first: int) -> Iterator[tuple]:
    """The surrogate's episodes driven by ``config.workers`` processes, yielded in order."""
    episodes = range(first, first + config.episodes)
    context = multiprocessing.get_context("fork")  # the simulator and guide are rebuilt in each
    with context.Pool(config.workers, _start_worker, (config, os.getpid())) as pool:
        yield from pool.imap(_drive_one, episodes)


_WORKER: dict = {}


def _start_worker(config: RecordConfig, parent: int) -> None:
    _die_with(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the recorder's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _WORKER.update(config=config, env=_recording_env(config), guide=guide_of(config))


PR_SET_PDEATHSIG = 1


def _die_with(parent: int) -> None:
    """Kill this worker when the recorder dies, even by SIGKILL (Linux's parent-death signal):
    an orphaned worker would hold the writer process's pipe open, and the writer would never
    notice that the recorder is gone and finish the journal."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (AttributeError, OSError):  # not Linux: the pool's own shutdown ends the workers
        return
    if os.getppid() != parent:  # the recorder died before the signal was armed
        os._exit(1)


def _drive_one(episode: int) -> tuple:
    return _drive(_WORKER["env"], _WORKER["guide"], _WORKER["config"], episode)


def _report(summary, verdict: str, guide) -> None:
    """One line per episode a person drove: what was kept, and how long it took."""
    if not guide.realtime:
        return
    tqdm.write(
        f"episode {summary.episode}: {verdict}, {summary.steps} steps in "
        f"{summary.wall_s:.2f} s wall, success={summary.success}",
        file=sys.stderr,
    )


class HeldLog:
    """Holds one episode's MCAP messages until it is kept: a discarded episode, or one cut off
    by the end of the session, leaves nothing in the log (as in the dataset)."""

    def __init__(self, log: McapLog | None) -> None:
        self.log, self.messages = log, []

    def write(self, topic: str, message: dict, advance: bool = False) -> None:
        self.messages.append((topic, message, advance))

    def flush(self) -> None:
        pass

    def commit(self) -> None:
        for topic, message, advance in self.messages:
            self.log.write(topic, message, advance=advance)
        self.log.flush()
        self.messages = []

    def drop(self) -> None:
        self.messages = []


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)  # unwinds through ``finally`` like Ctrl-C: the log is closed


@one_line_errors
def main() -> None:
    config = parse_with_defaults(RecordConfig, record_defaults)
    result = record(config)
    discarded = f", {result['discarded']} discarded" if config.guide != "surrogate" else ""
    print(
        f"recorded {result['episodes']} episodes kept{discarded} ({result['frames']} frames) "
        f"into {result['dataset']}; guide: {config.guide}"
        f"{' (a scripted stand-in, not a person)' if config.guide == 'surrogate' else ''}; "
        f"log: {result['log']}"
    )


if __name__ == "__main__":
    main()
