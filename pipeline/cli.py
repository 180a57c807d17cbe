"""Command-line entry points: the project's own errors as one line, not a traceback.

Bad paths, a missing or mismatched checkpoint or dataset, bad options and the like are raised as
the exceptions below with a message naming the problem and the fix; a stage's ``main`` wrapped in
:func:`one_line_errors` prints ``error: <message>`` and exits with code 2. Anything else (a bug)
keeps its traceback, and ``PTA_RLHG_TRACEBACK=1`` shows it for these too.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

import draccus

from pipeline.dataset import DatasetError
from policies.checkpoint import CheckpointError

T = TypeVar("T")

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


def parse_with_defaults(
    config_class: type[T], defaults: Callable[[T], dict], args: Sequence[str] | None = None
) -> T:
    """Parse a stage's command line over defaults that depend on its own options (a scenario's
    recipe, ``pipeline.recipes``): ``defaults`` maps the config parsed over the class defaults
    to a nested dict of fields, and the command line is parsed again over those, so an option
    given on the command line still wins."""
    first = draccus.parse(config_class=config_class, args=args)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "defaults.json"
        path.write_text(json.dumps(defaults(first)))
        return draccus.parse(config_class=config_class, config_path=path, args=args)
