"""Result folders of ``fit``: names of the files, "may I write here?" checks and atomic publication
(through `lightfit.capture.atomic`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from lightfit.capture.atomic import atomic_folder, write_text
from lightfit.cli.console import PROG, json_safe

RESULT_FILE = "result.json"
REPORT_FILE = "report.txt"
FIT_FIGURE = "fit.png"
CONVERGENCE_FIGURE = "convergence.png"


def is_output_folder(path: Path) -> bool:
    """Whether ``path`` is a folder this command wrote (holds a result.json, directly or one level down)."""
    if (path / RESULT_FILE).is_file():
        return True
    return path.is_dir() and any((child / RESULT_FILE).is_file()
                                 for child in path.iterdir() if child.is_dir())


def occupied(path: Path) -> bool:
    return path.exists() and (not path.is_dir() or any(path.iterdir()))


class OutputExists(Exception):
    """The output folder of a capture exists and ``--overwrite`` was not given (or it is not ours)."""


def check_target(target: Path, overwrite: bool) -> None:
    if not occupied(target):
        return
    if not overwrite:
        raise OutputExists(f"{target}: the output already exists; pass --overwrite to replace it")
    if not target.is_dir() or not is_output_folder(target):
        raise OutputExists(f"{target}: refusing to replace it with --overwrite: it is not a {PROG} output "
                           f"folder (no {RESULT_FILE})")


def publish(target: Path, overwrite: bool, write: Callable[[Path], None]) -> Path:
    """Assemble a folder with ``write(staging)`` in a hidden temporary sibling, then rename it to ``target``
    (replacing an existing output only with ``overwrite``). Nothing partial is ever left at ``target``."""
    with atomic_folder(target) as staging:
        write(staging)
        check_target(target, overwrite)  # last: another process may have written it meanwhile
    return target


def write_result_json(path: Path, data: dict) -> Path:
    """Write ``data`` (made JSON-safe) as capture-style JSON text, atomically."""
    from lightfit.capture.serialize import dumps_json

    return write_text(path, dumps_json(json_safe(data)))
