"""JSON navigation and validation: `Node` (a JSON value with its file and JSON path, for one-line errors that
name both), `load_json`, and `resolve_inside` for file paths that must stay inside the capture folder."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np

from lightfit.capture.types import CaptureError


def show(value: Any, limit: int = 60) -> str:
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


class Node:
    """A JSON value with its file and JSON path, for error messages that say exactly where a problem is."""

    __slots__ = ("value", "path", "file")

    def __init__(self, value: Any, path: str, file: str):
        self.value, self.path, self.file = value, path, file

    def error(self, message: str) -> CaptureError:
        where = f"{self.file}: {self.path}" if self.path else self.file
        return CaptureError(f"{where}: {message}")

    def expected(self, what: str) -> CaptureError:
        return self.error(f"expected {what}, got {show(self.value)}")

    def _child_path(self, key: str | int) -> str:
        if isinstance(key, int):
            return f"{self.path}[{key}]"
        return f"{self.path}.{key}" if self.path else key

    def obj(self) -> dict:
        if not isinstance(self.value, dict):
            raise self.expected("an object")
        return self.value

    def has(self, key: str) -> bool:
        return key in self.obj()

    def get(self, key: str) -> Node | None:
        value = self.obj()
        return Node(value[key], self._child_path(key), self.file) if key in value else None

    def __getitem__(self, key: str) -> Node:
        node = self.get(key)
        if node is None:
            raise Node(None, self._child_path(key), self.file).error("required field is missing")
        return node

    def items(self) -> list[Node]:
        if not isinstance(self.value, list):
            raise self.expected("an array")
        return [Node(v, self._child_path(i), self.file) for i, v in enumerate(self.value)]

    def check_keys(self, allowed: Sequence[str]) -> None:
        unknown = sorted(set(self.obj()) - set(allowed))
        if unknown:
            raise Node(None, self._child_path(unknown[0]), self.file).error(
                f"unknown field; expected one of {sorted(allowed)}")

    def string(self) -> str:
        if not isinstance(self.value, str):
            raise self.expected("a string")
        return self.value

    def choice(self, options: Sequence[str]) -> str:
        if self.value not in options:
            raise self.expected("one of " + ", ".join(repr(o) for o in options))
        return self.value

    def boolean(self) -> bool:
        if not isinstance(self.value, bool):
            raise self.expected("true or false")
        return self.value

    def integer(self, minimum: int | None = None) -> int:
        value = self.value
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool) or (minimum is not None and value < minimum):
            raise self.expected("an integer" + (f" >= {minimum}" if minimum is not None else ""))
        return value

    def number(self, *, positive: bool = False, nonnegative: bool = False) -> float:
        value = self.value
        ok = is_number(value) and math.isfinite(value)
        ok = ok and not (positive and value <= 0) and not (nonnegative and value < 0)
        if not ok:
            condition = " > 0" if positive else " >= 0" if nonnegative else ""
            raise self.expected(f"a finite number{condition}")
        return float(value)

    def array(self, shape: tuple[int, ...], *, nonnegative: bool = False) -> np.ndarray:
        what = ("a number" if not shape else f"an array of {shape[0]} numbers" if len(shape) == 1
                else "a " + "x".join(map(str, shape)) + " array of numbers")
        try:
            array = np.array(self.value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.expected(what) from None
        if array.shape != shape or not _all_numbers(self.value):
            raise self.expected(what)
        if not np.all(np.isfinite(array)):
            raise self.expected(what.replace("numbers", "finite numbers"))
        if nonnegative and np.any(array < 0):
            raise self.expected(what.replace("numbers", "numbers >= 0"))
        return array

    def rgb(self, *, nonnegative: bool = True) -> np.ndarray:
        """A number (gray) or an ``[r, g, b]`` triple."""
        if is_number(self.value):
            return np.full(3, self.number(nonnegative=nonnegative))
        try:
            return self.array((3,), nonnegative=nonnegative)
        except CaptureError:
            condition = " >= 0" if nonnegative else ""
            raise self.expected(f"a number or an [r, g, b] array of finite numbers{condition}") from None

    def direction(self) -> np.ndarray:
        vector = self.array((3,))
        if np.linalg.norm(vector) == 0:
            raise self.expected("a non-zero 3-vector")
        return vector


def _all_numbers(value: Any) -> bool:
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return is_number(value)


def load_json(path: Path, label: str) -> Any:
    if not path.is_file():
        raise CaptureError(f"{label}: file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise CaptureError(f"{label}: cannot read the file ({error})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise CaptureError(
            f"{label}: invalid JSON at line {error.lineno}, column {error.colno}: {error.msg}") from None


def resolve_inside(node: Node, root: Path, base: Path | None = None) -> tuple[Path, str]:
    """Resolve a relative file path from ``node`` against ``base`` (default ``root``); refuse escapes.

    Returns the full path and the path relative to ``root`` (POSIX form).
    """
    text = node.string()
    if not text.strip():
        raise node.expected("a relative file path")
    posix = PurePosixPath(text.replace("\\", "/"))
    if posix.is_absolute() or PureWindowsPath(text).drive or ".." in posix.parts:
        raise node.error(f"refusing path {text!r}: file paths must be relative and stay inside the capture "
                         "folder (no '..', not absolute)")
    base = root if base is None else base
    full = base / Path(*posix.parts)
    try:
        relative = full.resolve().relative_to(root.resolve())
    except ValueError:
        raise node.error(f"refusing path {text!r}: it resolves outside the capture folder") from None
    return full, relative.as_posix()
