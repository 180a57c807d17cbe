"""A fine-tuning run's folder, and what a resumed run reads back from it and from its dataset.

    <out>/
        config.json              the run's options, resolved
        pretrained_model/        the last checkpoint: the actor (``model.safetensors``) and the
                                 :class:`TrainingState` (``training_state.pt``)
        snapshots/episode-NNNN/  the actor of every checkpoint, weights only
        episodes.csv             a row per episode (:data:`ROW_COLUMNS`)
        run.json                 the run's summary, written at its end
        tensorboard/, logs/      curves, and the MCAP log of every step

A write that a kill could cut leaves something whole: a checkpoint is written beside the old
one and swapped in (a kill between the two renames leaves the old one as
``pretrained_model.old``, which :meth:`RunFolder.last_checkpoint` then reads), a snapshot under a
temporary name. The run's episodes are in its LeRobot dataset, known there by the folder's
absolute path (:attr:`RunFolder.run_id`): :func:`flush_journal` writes in those a kill left in
the dataset's journal, :func:`run_episodes` lists them, and :meth:`RunFolder.repair_rows` keeps
``episodes.csv`` to one row per episode that the run finished.
"""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import dataclass, fields
from pathlib import Path

import torch

from pipeline.dataset import scenario_features
from pipeline.faults import kill_point
from pipeline.offline_data import episode_summaries
from pipeline.rollout import EpisodeSummary
from pipeline.session import make_training_env
from pipeline.writer import EpisodeWriter, journal_dir
from policies.checkpoint import CheckpointError, load_training_state, save_pretrained
from policies.perception import BUNDLED, bundle

CHECKPOINT = "pretrained_model"
"""Subfolder of a run that holds its last checkpoint."""
SNAPSHOTS = "snapshots"
"""Subfolder of a run that keeps the actor of every checkpoint, ``episode-NNNN`` each."""
ROW_COLUMNS = (
    "episode",
    "seed",
    "guided",
    "return",
    "shaped_return",
    "distance",
    "success",
    "collision",
    "steps",
    "interventions",
    "intervened_steps",
    "updates",
    "actor_updates",
    "critic_loss",
    "actor_loss",
    "actor_lr",
    "q_guide",
    "q_agent",
)
"""The columns of a run's ``episodes.csv``, one row per episode."""


@dataclass
class TrainingState:
    """What a checkpoint holds beside the actor's weights: everything the run's next episodes
    depend on except the replay's transitions, which the run's dataset and the demonstrations
    hold (a resumed run adds them again, in the same order)."""

    episodes: int
    """Episodes finished."""
    steps: int
    """Environment steps driven."""
    learner: dict
    """``TD3Learner.state_dict()``: networks, targets, optimizers with their decayed rates, the
    update count, the target policy noise's generator."""
    rng: dict
    """State of the generator of the exploration noise and the random actions."""
    refits: int = 0
    """Refits of the actor made (``pipeline.refit``; none in checkpoints written before them)."""
    replay: dict | None = None
    """``ReplayBuffer.state_dict()``: priorities, beta, its sampling generator (None - a
    checkpoint written before they were kept)."""
    torch_rng: torch.Tensor | None = None
    """torch's global generator (it draws a scratch refit's fresh weights)."""

    def to_dict(self) -> dict:
        return {"stage": "finetune", **{f.name: getattr(self, f.name) for f in fields(self)}}

    @classmethod
    def from_dict(cls, state: dict, folder: Path) -> TrainingState:
        names = {f.name for f in fields(cls)}
        required = {"episodes", "steps", "learner", "rng"}
        if state.get("stage") != "finetune" or not required <= set(state):
            raise CheckpointError(f"{folder} is not a fine-tuning checkpoint")
        return cls(**{k: v for k, v in state.items() if k in names})


class RunFolder:
    """The files of one fine-tuning run (``--out``)."""

    def __init__(self, out: str | Path) -> None:
        self.out = Path(out)
        self.run_id = str(self.out.resolve())
        """How the run's episodes are known in its dataset (their ``run``)."""
        self.rows_path = self.out / "episodes.csv"

    def holds_a_run(self) -> bool:
        return (self.out / CHECKPOINT).exists() or self.rows_path.exists()

    def write_config(self, options: dict) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.json").write_text(json.dumps(options, indent=2) + "\n")

    def write_summary(self, summary: dict) -> None:
        (self.out / "run.json").write_text(json.dumps(summary, indent=2) + "\n")

    def keep_perception(self, model: str | Path) -> None:
        """Keep the perception model ``model`` (folder or Hub id) in the run's ``perception/``;
        every checkpoint then bundles it (``policies.perception.bundle``)."""
        bundle(model, self.out)

    def save(self, actor: torch.nn.Module, state: TrainingState, snapshot: bool) -> None:
        """Write the checkpoint beside the old one, then swap, so a kill leaves one whole; with
        ``snapshot`` keep its actor under ``snapshots/`` too. The checkpoint bundles the run's
        perception model, if it keeps one (:meth:`keep_perception`)."""
        out = self.out
        staging, final, old = out / f"{CHECKPOINT}.tmp", out / CHECKPOINT, out / f"{CHECKPOINT}.old"
        shutil.rmtree(staging, ignore_errors=True)
        save_pretrained(actor, staging, training_state=state.to_dict())
        if (out / BUNDLED / "config.json").exists():  # the perception model the run drives with
            bundle(out / BUNDLED, staging)
        if final.exists():
            shutil.rmtree(old, ignore_errors=True)
            final.rename(old)
            kill_point("checkpoint_swap")
        staging.rename(final)
        shutil.rmtree(old, ignore_errors=True)
        if snapshot:
            kept = out / SNAPSHOTS / f"episode-{state.episodes:04d}"
            partial = kept.with_name(kept.name + ".tmp")
            shutil.rmtree(partial, ignore_errors=True)
            save_pretrained(actor, partial)
            shutil.rmtree(kept, ignore_errors=True)
            partial.rename(kept)
        kill_point("checkpointed")

    def last_checkpoint(self) -> TrainingState | None:
        """The training state of the run's checkpoint (the old one if a kill came mid-swap), or
        None before the first."""
        for name in (CHECKPOINT, f"{CHECKPOINT}.old"):
            folder = self.out / name
            if (folder / "config.json").exists():
                state = load_training_state(folder)
                if state is None:
                    raise CheckpointError(f"{folder} is not a fine-tuning checkpoint")
                return TrainingState.from_dict(state, folder)
        return None

    def append_row(self, row: dict) -> None:
        new = not self.rows_path.exists()
        with self.rows_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=ROW_COLUMNS)
            if new:
                writer.writeheader()
            writer.writerow({k: row.get(k, "") for k in ROW_COLUMNS})

    def rows(self) -> list[dict]:
        """The rows of ``episodes.csv`` as written (strings), none before the first."""
        if not self.rows_path.exists():
            return []
        with self.rows_path.open(newline="") as f:
            return list(csv.DictReader(f))

    def repair_rows(self, done: int, rebuilt: dict[int, dict]) -> None:
        """Keep the rows of the first ``done`` episodes, and add from ``rebuilt`` (rows by
        episode) those a kill left out: it can land between an episode's dataset write and its
        row, during the episode's updates."""
        rows = [r for r in self.rows() if int(r["episode"]) < done]
        have = {int(r["episode"]) for r in rows}
        rows += [row for episode, row in rebuilt.items() if episode not in have]
        self.rows_path.unlink(missing_ok=True)
        for row in sorted(rows, key=lambda r: int(r["episode"])):
            self.append_row(row)


def episode_row(
    summary: EpisodeSummary,
    guided: bool,
    shaped_return: float,
    updates: int,
    losses: dict[str, float],
    actor_lr: float,
) -> dict:
    """The ``episodes.csv`` row of an episode just learned from."""
    return {
        "episode": summary.episode,
        "seed": summary.seed,
        "guided": guided,
        "return": summary.reward,
        "shaped_return": shaped_return,
        "distance": summary.distance,
        "success": summary.success,
        "collision": summary.collision,
        "steps": summary.steps,
        "interventions": summary.interventions,
        "intervened_steps": summary.intervened_steps,
        "updates": updates,
        **losses,
        "actor_lr": actor_lr,
    }


def rebuilt_row(summary: dict, shaped_return: float) -> dict:
    """The row of an episode that reached the dataset but not ``episodes.csv``, from its
    summary in the dataset: the learner's columns (updates, losses) stay empty."""
    return {
        **{k: summary[k] for k in ROW_COLUMNS if k in summary},
        "return": summary["reward"],
        "guided": summary["guide"] != "none",
        "shaped_return": shaped_return,
    }


def run_episodes(dataset: Path, run_id: str) -> list[dict]:
    """The summaries of the run's episodes in ``dataset``, once each, in the run's order."""
    ours = {s["index"]: s for s in episode_summaries(dataset) if s.get("run") == run_id}
    return sorted(ours.values(), key=lambda s: s["run_episode"])


def flush_journal(dataset: Path, scenario: str) -> None:
    """Write into the dataset the episodes a kill left in its journal, so that they are counted
    (and refill the replay) like the others rather than driven again."""
    if not journal_dir(dataset).exists():
        return
    env = make_training_env(scenario, 1.0)  # the dataset's features and rate, nothing driven
    base = env.unwrapped
    fps, features = base.config["policy_frequency"], scenario_features(env)
    EpisodeWriter(dataset, f"local/{dataset.name}", fps, features, base.TASK).close()
    env.close()
