"""Atomic writes, the one helper for files and folders (capture writer, the ``lightfit`` command, plots).

A file is written to a hidden temporary sibling and renamed over its path (``os.replace``); a folder is
assembled in a hidden temporary sibling folder and renamed into place. Readers therefore see the old
content or the new one, never a partial file. Modes follow the user's umask like any ``open()``/``mkdir()``
(``0o666``/``0o777`` less the umask; ``tempfile.mkstemp``/``mkdtemp`` alone would leave them owner-only).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def current_umask() -> int:
    """The process's umask (read without changing it for longer than the call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode a new file gets from ``open()``: ``0o666`` less the umask."""
    return 0o666 & ~current_umask()


def folder_mode() -> int:
    """The mode a new folder gets from ``mkdir()``: ``0o777`` less the umask."""
    return 0o777 & ~current_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix, so writers that pick the format by suffix work) to write
    the file to; when the block ends without an exception it gets the umask's file mode and replaces
    ``path``; otherwise it is deleted."""
    path = Path(path)
    handle, temp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                                         dir=path.parent)
    os.close(handle)
    temp = Path(temp_name)
    try:
        yield temp
        os.chmod(temp, file_mode())
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see `atomic_path`)."""
    path = Path(path)
    with atomic_path(path) as temp:
        temp.write_bytes(data)
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically (see `atomic_path`)."""
    return write_bytes(path, text.encode("utf-8"))


def replace_folder(staging: Path, target: Path) -> None:
    """Put the completed folder ``staging`` at ``target`` by renames, replacing an existing ``target``: the
    old folder is moved aside first and deleted only once the new one is in place, so ``target`` is never
    partial."""
    if target.exists():
        trash = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
        os.replace(target, trash / target.name)
        os.replace(staging, target)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(staging, target)


@contextlib.contextmanager
def atomic_folder(target: str | os.PathLike) -> Iterator[Path]:
    """A hidden temporary folder beside ``target`` (the umask's folder mode) to assemble a folder in; when the
    block ends without an exception it replaces ``target`` (`replace_folder`), otherwise it is deleted. Checks
    that must hold just before the folder appears (e.g. "may I replace it?") go last inside the block."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
    try:
        os.chmod(staging, folder_mode())
        yield staging
        replace_folder(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
