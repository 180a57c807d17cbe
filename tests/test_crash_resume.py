"""A fine-tuning run SIGKILLed at its worst moments resumes and keeps each episode exactly once;
killed just after a checkpoint, it resumes into the very run that was never killed.

The kill is real: ``PTA_RLHG_KILL_AT`` (``pipeline.faults``) has the run's process group (the
run and its dataset writer) SIGKILLed at a named point, and the run is resumed with
``--resume=true`` as ``make finetune ... RESUME=1`` does.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from pipeline.dataset import total_episodes
from pipeline.offline_data import episode_summaries
from pipeline.pretrain import PretrainConfig, pretrain
from pipeline.record import RecordConfig, record
from pipeline.writer import wait_for_writer

pytestmark = pytest.mark.slow  # real runs: make test-fast leaves this module out

EPISODES = 6


def run_finetune(tmp: Path, episodes: int, kill_at: str | None = None, resume: bool = False):
    options = ["--method=td3", f"--episodes={episodes}", "--checkpoint_every=2"]
    options += ["--random_steps=20", "--device=cpu"]
    return run_stage(tmp, options + (["--resume=true"] if resume else []), kill_at)


def run_stage(tmp: Path, options: list[str], kill_at: str | None = None):
    """``python -m pipeline.finetune`` into ``tmp/online`` and ``tmp/run``, killed at
    ``kill_at`` if given."""
    command = [
        sys.executable,
        "-m",
        "pipeline.finetune",
        f"--dataset={tmp / 'online'}",
        f"--out={tmp / 'run'}",
        "--learning_starts=32",
        "--td3.batch_size=16",
        *options,
    ]
    env = {k: v for k, v in os.environ.items() if k != "PTA_RLHG_KILL_AT"}
    if kill_at:
        env["PTA_RLHG_KILL_AT"] = kill_at
    # a session of its own: the kill takes the run's process group, not pytest
    return subprocess.run(
        command, env=env, capture_output=True, text=True, start_new_session=True, timeout=600
    )


def run_episodes(tmp: Path) -> list[int]:
    """The run's episode numbers as the dataset holds them, one entry per stored episode."""
    run_id = str((tmp / "run").resolve())
    return sorted(s["run_episode"] for s in episode_summaries(tmp / "online") if s["run"] == run_id)


def csv_episodes(tmp: Path) -> list[int]:
    with (tmp / "run" / "episodes.csv").open(newline="") as f:
        return [int(r["episode"]) for r in csv.DictReader(f)]


@pytest.mark.parametrize(
    "kill_at",
    [
        "episode_journaled:1",  # episode 0 journaled, maybe not yet in the dataset
        "episode_journaled:2",  # episode 1 journaled, no checkpoint yet (the first comes at 2)
        "checkpoint_swap:1",  # between the renames of the second checkpoint (episode 4)
        "dataset_append:2",  # inside lerobot's append of the second batch, before finalize
        "dataset_summaries:1",  # the first episode in the dataset, its summary not yet written
    ],
)
def test_a_run_killed_anywhere_resumes_with_each_episode_once(tmp_path, kill_at):
    killed = run_finetune(tmp_path, EPISODES, kill_at=kill_at)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    wait_for_writer(tmp_path / "online")
    before = run_episodes(tmp_path) if (tmp_path / "online").exists() else []
    assert len(before) == len(set(before)), "no episode twice, even before the resume"

    resumed = run_finetune(tmp_path, EPISODES, resume=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    wait_for_writer(tmp_path / "online")
    assert run_episodes(tmp_path) == list(range(EPISODES))
    assert total_episodes(tmp_path / "online") == EPISODES
    assert LeRobotDataset("local/online", root=tmp_path / "online").meta.total_episodes == EPISODES
    assert csv_episodes(tmp_path) == list(range(EPISODES))
    assert (tmp_path / "run" / "pretrained_model" / "model.safetensors").exists()
    assert not (tmp_path / "run" / "pretrained_model.old").exists()


def test_the_kill_point_fires_where_named(tmp_path):
    """The points are real: a run killed before its first checkpoint has none, and has the
    episodes journaled so far."""
    killed = run_finetune(tmp_path, EPISODES, kill_at="episode_journaled:2")
    assert killed.returncode == -signal.SIGKILL
    assert not (tmp_path / "run" / "pretrained_model").exists()
    wait_for_writer(tmp_path / "online")
    assert csv_episodes(tmp_path) == [0]  # episode 1 was journaled, its row never written


@pytest.fixture(scope="module")
def demos_and_clone(tmp_path_factory):
    """Two demonstrations and an object-level TEBC cloned on them for a few steps."""
    base = tmp_path_factory.mktemp("clone")
    demos, clone = base / "demos", base / "tebc"
    record(RecordConfig(scenario="overtake", episodes=2, dataset=str(demos), seed=3))
    pretrain(
        PretrainConfig(
            dataset=str(demos),
            policy="objects",
            out=str(clone),
            steps=3,
            batch_size=8,
            eval_episodes=0,
            threads=1,
        )
    )
    return demos, clone


def test_a_run_killed_at_a_checkpoint_resumes_into_the_run_never_killed(tmp_path, demos_and_clone):
    """PTA-RLHG (prioritized replay, the demonstrations preloaded as human data, refits of the
    actor on the labels, an unguided last episode): killed after the checkpoint that its first
    refit writes and resumed, it ends with the same episodes.csv and the same actor, byte for
    byte, as the run never killed - the replay, its priorities and generator, the labels, the
    learner and its rates all continue where they were."""
    demos, clone = demos_and_clone
    options = [
        "--method=pta-rlhg",
        f"--init={clone}",
        f"--demonstrations={demos}",
        "--episodes=3",
        "--unguided_episodes=1",
        "--refit.rounds=2",  # after episodes 1 and 2, each with its checkpoint
        "--refit.steps=3",
        "--actor_warmup=0",  # TD3 moves the actor too
        "--threads=1",
        "--device=cpu",
    ]
    never, killed = tmp_path / "never", tmp_path / "killed"
    assert run_stage(never, options).returncode == 0
    stopped = run_stage(killed, options, kill_at="checkpointed:1")
    assert stopped.returncode == -signal.SIGKILL, stopped.stderr[-2000:]
    assert csv_episodes(killed) == [0], "killed at the first checkpoint"
    resumed = run_stage(killed, [*options, "--resume=true"])
    assert resumed.returncode == 0, resumed.stderr[-2000:]

    def outcome(tmp: Path) -> tuple[bytes, bytes]:
        run = tmp / "run"
        return (run / "episodes.csv").read_bytes(), (
            run / "pretrained_model" / "model.safetensors"
        ).read_bytes()

    assert csv_episodes(never) == [0, 1, 2]
    rows_never, actor_never = outcome(never)
    rows_resumed, actor_resumed = outcome(killed)
    assert rows_resumed == rows_never
    assert actor_resumed == actor_never
