"""Named moments where the crash-safety tests kill a run for real.

``PTA_RLHG_KILL_AT=<point>[:<n>]`` makes the ``n``-th (default first) arrival of this process at
``<point>`` SIGKILL its whole process group (the run and its dataset writer), as a power cut
would. Unset, :func:`kill_point` is one dictionary lookup.
"""

from __future__ import annotations

import os
import signal

ENV = "PTA_RLHG_KILL_AT"
POINTS = (
    "episode_journaled",
    "checkpoint_swap",
    "checkpointed",
    "dataset_append",
    "dataset_summaries",
    "refitted",
)
"""After an episode is journaled, before its row; between the two renames of a checkpoint swap;
after a checkpoint is whole (an episode boundary that a resumed run continues from exactly);
inside lerobot's append, before ``finalize``; after the append, before the episode summaries;
after a refit of the actor, before its checkpoint."""
_arrivals: dict[str, int] = {}


def kill_point(name: str) -> None:
    spec = os.environ.get(ENV)
    if not spec:
        return
    point, _, count = spec.partition(":")
    if point != name:
        return
    _arrivals[name] = _arrivals.get(name, 0) + 1
    if _arrivals[name] == int(count or 1):
        os.killpg(os.getpgrp(), signal.SIGKILL)
