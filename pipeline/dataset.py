"""The project's LeRobot dataset (v3.0): schema, opening for append, crash-safe episode writes.

Crash safety. An episode is buffered in memory while it is driven and written only when it ends,
through lerobot's own writer: reopen the dataset, ``add_frame`` x N, ``save_episode``,
``finalize``. lerobot starts a new parquet file on every reopen, so a finished episode's files
are never touched again; a process killed mid-episode leaves the disk as it was. The short write
itself rewrites ``meta/info.json``, ``meta/stats.json`` and ``meta/tasks.parquet``; they are
copied to ``meta/.last_good/`` with the list of parquet files first, and :func:`open_dataset`
restores them (and drops any parquet file not on the list) if a write was cut off.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from scenarios.base import STATE_FIELDS

META_FILES = ("info.json", "stats.json", "tasks.parquet")
BACKUP = ".last_good"


class DatasetError(RuntimeError):
    """A dataset on disk that cannot be used as asked (wrong scenario, wrong features, ...)."""


def features_for(scenario_action: str) -> dict:
    """The LeRobot features of a recorded scenario; ``scenario_action`` names the action."""
    flag = {"dtype": "bool", "shape": (1,), "names": None}
    scalar = {"dtype": "float32", "shape": (1,), "names": None}
    return {
        "observation.image": {
            "dtype": "image",
            "shape": (45, 80, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {
            "dtype": "float32",
            "shape": (len(STATE_FIELDS),),
            "names": list(STATE_FIELDS),
        },
        "action": {"dtype": "float32", "shape": (1,), "names": [scenario_action]},
        "next.reward": scalar,
        "next.done": flag,
        "complementary_info.is_intervention": flag,
        "complementary_info.policy_action": {
            "dtype": "float32",
            "shape": (1,),
            "names": [scenario_action],
        },
        "complementary_info.collision": flag,
        "complementary_info.is_success": flag,
        "complementary_info.distance": scalar,
    }


@dataclass
class Frame:
    """One recorded step: what was seen, what was done, what followed."""

    image: np.ndarray
    state: np.ndarray
    action: np.ndarray
    reward: float
    done: bool
    is_intervention: bool
    policy_action: np.ndarray
    collision: bool
    is_success: bool
    distance: float

    def as_lerobot(self, task: str) -> dict:
        return {
            "observation.image": self.image,
            "observation.state": np.asarray(self.state, np.float32),
            "action": np.asarray(self.action, np.float32).reshape(1),
            "next.reward": np.array([self.reward], np.float32),
            "next.done": np.array([self.done], bool),
            "complementary_info.is_intervention": np.array([self.is_intervention], bool),
            "complementary_info.policy_action": np.asarray(self.policy_action, np.float32).reshape(
                1
            ),
            "complementary_info.collision": np.array([self.collision], bool),
            "complementary_info.is_success": np.array([self.is_success], bool),
            "complementary_info.distance": np.array([self.distance], np.float32),
            "task": task,
        }


def _parquet_files(root: Path) -> list[str]:
    return sorted(
        str(p.relative_to(root))
        for folder in ("data", "meta/episodes")
        for p in (root / folder).glob("chunk-*/file-*.parquet")
    )


def _backup_meta(root: Path) -> None:
    """Keep the metadata and the list of parquet files of the dataset as it is now."""
    backup = root / "meta" / BACKUP
    backup.mkdir(exist_ok=True)
    for name in META_FILES:
        source = root / "meta" / name
        if source.exists():
            tmp = backup / (name + ".tmp")
            shutil.copy2(source, tmp)
            tmp.replace(backup / name)
    tmp = backup / "files.json.tmp"
    tmp.write_text(json.dumps(_parquet_files(root)))
    tmp.replace(backup / "files.json")


def _load_or_repair(root: Path, repo_id: str) -> LeRobotDataset:
    """Load the dataset; if an episode write was cut off, restore the last good state first:
    its metadata, and no parquet file it did not list."""
    try:
        return LeRobotDataset(repo_id, root=root)
    except Exception:  # noqa: BLE001 - any unreadable state is repaired from the backup
        backup = root / "meta" / BACKUP
        if not (backup / "files.json").exists():
            raise
    for name in META_FILES:
        if (backup / name).exists():
            shutil.copy2(backup / name, root / "meta" / name)
    good = set(json.loads((backup / "files.json").read_text()))
    for orphan in set(_parquet_files(root)) - good:
        (root / orphan).unlink()
    return LeRobotDataset(repo_id, root=root)


def open_dataset(
    root: Path, repo_id: str, fps: int, features: dict, task: str
) -> LeRobotDataset | None:
    """Check an existing dataset against the schema; ``None`` if there is none yet.

    A dataset of another scenario or with other features is a :class:`DatasetError`, and nothing
    is written.
    """
    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        if root.exists() and any(root.iterdir()):
            raise DatasetError(f"{root} exists but is not a LeRobot dataset; choose another path")
        return None
    dataset = _load_or_repair(root, repo_id)
    theirs = {k: (v["dtype"], tuple(v["shape"])) for k, v in dataset.meta.features.items()}
    ours = {k: (v["dtype"], tuple(v["shape"])) for k, v in features.items()}
    missing = {k: v for k, v in ours.items() if theirs.get(k) != v}
    if missing:
        raise DatasetError(f"{root}: features differ from this recording's: {sorted(missing)}")
    names = dataset.meta.features["action"].get("names")
    if names != features["action"]["names"]:
        raise DatasetError(
            f"{root} records action {names}, this recording {features['action']['names']}"
        )
    if dataset.meta.fps != fps:
        raise DatasetError(f"{root} is at {dataset.meta.fps} fps, this recording at {fps}")
    known = set(dataset.meta.tasks.index) if dataset.meta.tasks is not None else set()
    if known and task not in known:
        raise DatasetError(f"{root} holds another scenario ({sorted(known)}); not appending")
    return dataset


class EpisodeWriter:
    """Appends whole episodes to a LeRobot dataset, creating it on the first one."""

    def __init__(self, root: Path, repo_id: str, fps: int, features: dict, task: str) -> None:
        self.root, self.repo_id, self.fps = Path(root), repo_id, fps
        self.features, self.task = features, task
        self.exists = open_dataset(self.root, repo_id, fps, features, task) is not None

    def write(self, frames: list[Frame]) -> None:
        if not frames:
            return
        if self.exists:
            _backup_meta(self.root)
            dataset = LeRobotDataset(self.repo_id, root=self.root)
        else:
            dataset = LeRobotDataset.create(
                self.repo_id, self.fps, features=self.features, root=self.root, use_videos=False
            )
        for frame in frames:
            dataset.add_frame(frame.as_lerobot(self.task))
        dataset.save_episode()
        dataset.finalize()
        _backup_meta(self.root)
        self.exists = True
