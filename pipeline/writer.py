"""Appending episodes to a LeRobot dataset without making the simulator wait.

lerobot's writer costs about a second per reopen, growing with the dataset, plus ~150 ms of
image embedding per episode: done inline, recording ran at less than half the simulator's speed.
So :class:`EpisodeWriter` splits the work:

1. ``write(frames)`` saves the finished episode to a **journal** beside the dataset
   (``<parent>/.<name>.journal/episode_<index>.npz``, written to a temporary name and renamed, so
   a journal file is whole or absent) and returns at once;
2. a writer process (forked, on the other core) appends every journaled episode it finds with one
   reopen (``pipeline.dataset.append_episodes``), then deletes those journal files. Under load it
   batches: the more episodes wait, the fewer reopens per episode.

Crash safety: a journaled episode is on disk. If the recorder dies, the writer process notices the
closed pipe, writes what is journaled and exits; if both die, the next writer replays the journal
(journal files carry their episode index; ones already in the dataset are skipped, so nothing is
written twice). Between batches the dataset is finalized and loads with a stock
``LeRobotDataset``. A lock on the journal keeps two writers off one dataset.
"""

from __future__ import annotations

import fcntl
import json
import multiprocessing
import os
import shutil
import signal
import sys
import traceback
from pathlib import Path

import numpy as np

from pipeline.dataset import (
    Frame,
    append_episodes,
    episode_columns,
    frames_from_columns,
    has_finalized_episodes,
    has_good_state,
    open_dataset,
    total_episodes,
)
from pipeline.faults import kill_point

POLL_S = 0.05
SUMMARIES = "pta_episodes.jsonl"
"""Per-episode outcomes beside lerobot's metadata, one JSON row per episode (with ``index``)."""


def journal_dir(root: Path) -> Path:
    root = Path(root)
    return root.parent / f".{root.name}.journal"


def journal_file(journal: Path, index: int) -> Path:
    """The journal file of episode ``index``."""
    return journal / f"episode_{index:06d}.npz"


def _pending(journal: Path, root: Path) -> list[tuple[int, Path]]:
    """Journaled episodes not yet in the dataset, in order. A journaled episode already in the
    dataset (a crash came before its deletion) is deleted once its summary row is written too:
    the crash may have come between the dataset's append and the summaries."""
    written = total_episodes(root)
    found = sorted((int(p.stem.split("_")[1]), p) for p in journal.glob("episode_*.npz"))
    done = [(i, p) for i, p in found if i < written]
    if done:
        _append_summaries(root, [dict(np.load(p)) for _, p in done], skip_known=True)
        for _, path in done:
            path.unlink()
    return [(i, p) for i, p in found if i >= written]


def _append_summaries(root: Path, contents: list[dict], skip_known: bool = False) -> None:
    path = Path(root) / "meta" / SUMMARIES
    known = set()
    if skip_known and path.exists():
        known = {json.loads(line)["index"] for line in path.read_text().splitlines() if line}
    rows = [str(c["summary"]) for c in contents]
    rows = [r for r in rows if json.loads(r)["index"] not in known]
    with path.open("a") as f:
        f.writelines(row + "\n" for row in rows)


class EpisodeWriter:
    """Appends whole episodes to a LeRobot dataset (creating it on the first one), in the
    background. Use as a context manager, or call :meth:`close` to wait for the writes."""

    def __init__(self, root: Path, repo_id: str, fps: int, features: dict, task: str) -> None:
        self.root, self.repo_id, self.fps = Path(root), repo_id, fps
        self.features, self.task = features, task
        self.journal = journal_dir(self.root)
        self._lock = self._acquire_lock()
        try:
            unfinished = not self.exists or not has_good_state(self.root)
            if self.root.exists() and unfinished and journal_file(self.journal, 0).exists():
                # the very first append was killed (inside lerobot's create() or its first
                # finalize(): no backup yet) and episode 0 is still journaled, so the journal
                # holds all the dataset has; a dataset of older episodes (from the Hub) is kept
                shutil.rmtree(self.root)
            open_dataset(self.root, repo_id, fps, features, task)
            written = total_episodes(self.root)
            pending = _pending(self.journal, self.root)
            self.next_episode = written + len(pending)
            """Index the next written episode gets (journaled episodes included)."""
            self._process, self._conn = self._start()
        except BaseException:
            self._release_lock()
            raise

    def _acquire_lock(self):
        self.journal.mkdir(parents=True, exist_ok=True)
        lock = open(self.journal / ".lock", "w")  # noqa: SIM115 - held for the writer's life
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"waiting for another writer of {self.root} to finish ...", file=sys.stderr)
            fcntl.flock(lock, fcntl.LOCK_EX)
        return lock

    def _release_lock(self) -> None:
        self._lock.close()
        if not any(self.journal.glob("episode_*.npz")):
            shutil.rmtree(self.journal, ignore_errors=True)

    def _start(self):
        # fork: the child shares the already-imported lerobot (a spawned one would take ~4 s)
        # and the journal lock, which then lasts until both processes are gone.
        context = multiprocessing.get_context("fork")
        ours, theirs = context.Pipe()
        process = context.Process(
            target=_serve,
            args=(self.root, self.repo_id, self.fps, self.features, self.task, theirs, ours),
            name=f"episode-writer:{self.root.name}",
        )
        process.start()
        theirs.close()
        return process, ours

    @property
    def exists(self) -> bool:
        """Whether the dataset is on disk with at least one finalized episode."""
        return has_finalized_episodes(self.root)

    def write(self, frames: list[Frame], summary: dict | None = None) -> int:
        """Journal one finished episode for writing; returns its episode index.

        ``summary`` (JSON-able) is appended to ``meta/pta_episodes.jsonl`` with the episode."""
        self._check()
        if not frames:
            raise ValueError("an episode needs at least one frame")
        index = self.next_episode
        final = journal_file(self.journal, index)
        tmp = final.with_suffix(".tmp")
        with tmp.open("wb") as f:
            extra = {"summary": np.array(json.dumps({**(summary or {}), "index": index}))}
            np.savez(f, **episode_columns(frames), **extra)
        tmp.replace(final)
        self.next_episode += 1
        self._conn.send(index)
        return index

    def _check(self) -> None:
        if self._process is None:
            raise RuntimeError(f"the writer of {self.root} is closed")
        if self._conn.poll():
            message = self._conn.recv()
            self._stop()
            raise RuntimeError(f"writing {self.root} failed; journal kept:\n{message}")
        if not self._process.is_alive():
            self._stop()
            raise RuntimeError(
                f"the writer of {self.root} died (exit code {self._process.exitcode}); "
                f"the journal in {self.journal} is replayed by the next writer"
            )

    def _stop(self) -> None:
        process, self._process = self._process, None
        try:
            self._conn.send("close")
        except (BrokenPipeError, OSError):
            pass
        if process is not None:
            process.join()
        try:
            error = self._conn.recv() if self._conn.poll() else None
        except (EOFError, OSError):
            error = None
        self._conn.close()
        self._release_lock()
        if process is not None and process.exitcode != 0 and error is None:
            error = f"exit code {process.exitcode}"
        if error is not None:
            raise RuntimeError(
                f"writing {self.root} failed; journal kept in {self.journal}:\n{error}"
            )

    def close(self) -> None:
        """Wait until every journaled episode is in the dataset."""
        if self._process is not None:
            self._stop()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _serve(root: Path, repo_id: str, fps: int, features: dict, task: str, conn, parent_end) -> None:
    """The writer process: append journaled episodes until told to close or orphaned."""
    parent_end.close()  # else the pipe would never report the recorder's death
    os.nice(5)  # the simulator and the learner come first; the journal absorbs the delay
    stopping = False

    def finish_and_exit(signum, frame):
        nonlocal stopping
        stopping = True

    # Ctrl-C reaches the whole process group: the recorder unwinds, this process finishes.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, finish_and_exit)
    journal = journal_dir(root)
    closing = False
    try:
        while True:
            try:
                while conn.poll(0 if closing else POLL_S):
                    closing |= conn.recv() == "close"
            except (EOFError, OSError):
                closing = True  # the recorder is gone: write what it journaled, then exit
            pending = _pending(journal, root)
            if pending:
                contents = [dict(np.load(path)) for _, path in pending]
                episodes = [frames_from_columns(c) for c in contents]
                append_episodes(root, repo_id, fps, features, task, episodes)
                kill_point("dataset_summaries")
                _append_summaries(root, contents)
                for _, path in pending:
                    path.unlink()
            elif closing or stopping:
                return
            if stopping:
                return
    except BaseException:
        try:
            conn.send(traceback.format_exc())
        except (BrokenPipeError, OSError):
            pass
        os._exit(1)


def wait_for_writer(root: Path) -> None:
    """Block until no writer process (of this or a killed recorder) is writing ``root``."""
    try:
        with open(journal_dir(root) / ".lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
    except FileNotFoundError:
        pass  # no journal: nobody is writing
