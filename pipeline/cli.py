"""Command-line entry points: the project's own errors as one line, not a traceback.

Bad paths, a missing or mismatched checkpoint or dataset, bad options and the like are raised as
the exceptions below with a message naming the problem and the fix; a stage's ``main`` wrapped in
:func:`one_line_errors` prints ``error: <message>`` and exits with code 2. Anything else (a bug)
keeps its traceback, and ``PTA_RLHG_TRACEBACK=1`` shows it for these too.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable

from pipeline.dataset import DatasetError
from policies.checkpoint import CheckpointError

USER_ERRORS = (
    ValueError,
    FileNotFoundError,
    FileExistsError,
    NotADirectoryError,
    CheckpointError,
    DatasetError,
)


def one_line_errors(main: Callable[[], None]) -> Callable[[], None]:
    @functools.wraps(main)
    def wrapped() -> None:
        try:
            main()
        except USER_ERRORS as error:
            if os.environ.get("PTA_RLHG_TRACEBACK"):
                raise
            print(f"error: {error}", file=sys.stderr)
            raise SystemExit(2) from None

    return wrapped
