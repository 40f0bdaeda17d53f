"""The command's console: where reports, JSON lines, warnings, errors and progress bars go, and the exit
codes every subcommand shares."""

from __future__ import annotations

import contextlib
import json
import math
import sys
import traceback
from pathlib import Path
from typing import Any

PROG = "lightfit"
EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(Exception):
    """A bad command line or a bad input that stops the whole command (exit status 2)."""


class Console:
    """Where output goes. Progress (rich) only when stdout and stderr are terminals and not ``--quiet``;
    reports and tables on stdout, errors on stderr."""

    def __init__(self, *, quiet: bool = False, debug: bool = False, json_lines: bool = False):
        self.quiet, self.debug, self.json_lines = quiet, debug, json_lines
        self.interactive = not quiet and isatty(sys.stdout) and isatty(sys.stderr)
        self._live = None  # the rich console of a running progress display

    def out(self, text: str = "") -> None:
        """A report or message for people (not with --quiet or --json)."""
        if self.quiet or self.json_lines:
            return
        if self._live is not None:  # above the progress bar, unwrapped, no markup (reports contain "[[")
            self._live.print(text, markup=False, highlight=False, soft_wrap=True)
        else:
            print(text, flush=True)

    def json(self, data: dict) -> None:
        print(json.dumps(json_safe(data), allow_nan=False, separators=(",", ":")), flush=True)

    def error(self, message: str, *, exc: BaseException | None = None) -> None:
        if self.debug and exc is not None:
            traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)
        print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)

    def warn(self, message: str) -> None:
        if not self.quiet:
            print(f"{PROG}: warning: {message}", file=sys.stderr, flush=True)

    @contextlib.contextmanager
    def progress(self, total: int, what: str):
        """A rich progress bar over a batch; ``step(description)`` names the current item, ``advance()`` ends
        it. A no-op when not interactive."""
        if not self.interactive:
            yield _NoProgress()
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
        )

        progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                            MofNCompleteColumn(), TimeElapsedColumn(), console=Console(), transient=True)
        with progress:
            self._live = progress.console
            try:
                task = progress.add_task(what, total=total)
                yield _RichProgress(progress, task)
            finally:
                self._live = None


class _NoProgress:
    def step(self, description: str) -> None:
        pass

    def advance(self) -> None:
        pass


class _RichProgress:
    def __init__(self, progress, task):
        self._progress, self._task = progress, task

    def step(self, description: str) -> None:
        self._progress.update(self._task, description=description)

    def advance(self) -> None:
        self._progress.advance(self._task)


def isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def json_safe(value: Any) -> Any:
    """Plain JSON values: numpy scalars and arrays to Python, non-finite floats to ``None``, paths to text."""
    import numpy as np

    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value
