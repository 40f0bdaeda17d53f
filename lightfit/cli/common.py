"""Parsing helpers shared by the subcommands: the one-line-error parser, argument types, common options,
``--precision`` and the checks of an output folder made before any work."""

from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
from pathlib import Path

from lightfit.cli.console import UsageError

PRECISIONS = ("f32", "f64")
SOLVERS = ("lm", "gn", "dogleg", "bfgs")
LINEAR_SOLVERS = ("auto", "structured", "cholesky", "svd", "qr")
ROBUST = ("none", "huber", "cauchy")


# --------------------------------------------------------------------------------------------- parsing


class Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (no usage dump), turned into exit status 2 by `main`."""

    def error(self, message):
        raise UsageError(message)


def parse_rig(text: str) -> tuple[str, ...] | str:
    """``"directional:1,point:2"`` (a count of 1 may be left out: ``"directional,point"``) to the light kinds
    in order: ``("directional", "point", "point")``; ``"auto"`` stays ``"auto"`` (the fit chooses the rig).
    Raises `UsageError` for unknown kinds or bad counts."""
    from lightfit.scene import LIGHT_KINDS

    if text.strip().lower() == "auto":
        return "auto"
    kinds: list[str] = []
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise UsageError(
            f"--rig: expected kind:count[,kind:count...], e.g. directional:1,point:1; got {text!r}")
    for item in items:
        kind, _, count_text = item.partition(":")
        kind = kind.strip().lower()
        if kind not in LIGHT_KINDS:
            raise UsageError(f"--rig: unknown light kind {kind!r} in {item!r}; expected one of "
                             f"{', '.join(sorted(LIGHT_KINDS))}")
        count_text = count_text.strip() or "1"
        if not count_text.isdigit() or int(count_text) < 1:
            raise UsageError(f"--rig: the count in {item!r} must be a whole number >= 1")
        kinds.extend([kind] * int(count_text))
    return tuple(kinds)


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}") from None
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}")
    return value


def add_common_options(parser: argparse.ArgumentParser, *, precision: bool = True) -> None:
    if precision:
        cache = parser.add_mutually_exclusive_group()
        cache.add_argument("--cache-dir", type=Path, default=None, metavar="DIR",
                           help="keep compiled programs in DIR (default: $LIGHTFIT_CACHE_DIR, else "
                                "~/.cache/lightfit/jax): a later command skips the compilation")
        cache.add_argument("--no-cache", action="store_true", help="do not use the compilation cache")
        parser.add_argument("--precision", choices=PRECISIONS, default="f32",
                            help="f32 (default) or f64: float64 throughout (enabled before anything is "
                                 "traced)")
    parser.add_argument("--quiet", "-q", action="store_true",
                        help="print only errors (and --json lines); no progress, reports or summary")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")


def add_solver_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("solver")
    group.add_argument("--solver", choices=SOLVERS, default="lm",
                       help="lm (Levenberg-Marquardt, default), gn (Gauss-Newton), dogleg or bfgs")
    group.add_argument("--linear-solver", choices=LINEAR_SOLVERS, default="auto",
                       help="auto (default: structured for lm, cholesky for gn/dogleg); structured (lm only: "
                            "Levenberg-Marquardt on the normal equations of the structured Jacobian); "
                            "cholesky (lineax normal equations), svd or qr")
    group.add_argument("--max-steps", type=positive_int, default=100, help="solver step cap (default 100)")
    group.add_argument("--starts", type=positive_int, default=4,
                       help="closed-form starts solved in parallel (default 4)")
    group.add_argument("--robust", choices=ROBUST, default=None,
                       help="robust loss on whitened residuals: none (default; huber for a capture with "
                            "rig.per_image), huber or cauchy")
    group.add_argument("--pixel-fraction", type=fraction, default=1.0,
                       help="fit a random fraction of the usable pixels (default 1; with rig.per_image every "
                            "round(1/F)-th pixel)")
    group.add_argument("--seed", type=int, default=0, help="seed of the starts and pixel subsampling")
    group.add_argument("--albedo", choices=("uniform", "per-pixel"), default="uniform",
                       help="a rig.per_image capture's diffuse albedo: uniform (default: the capture's "
                            "material and texture) or per-pixel (fitted per pixel with the lights: a "
                            "textured object)")
    group.add_argument("--shadows", action=argparse.BooleanOptionalAction, default=None,
                       help="force cast shadows on (--shadows) or off (--no-shadows); default: the capture's "
                            "\"shadows\", else on for a non-convex mesh or several objects")


def compilation_cache(args: argparse.Namespace):
    """Turn on JAX's persistent compilation cache for a command that fits or renders (`lightfit.cache`)."""
    from lightfit.cache import default_cache_dir, enable_compilation_cache

    if not hasattr(args, "cache_dir") or args.no_cache:
        return None  # a command without the options (check) compiles nothing worth keeping
    return enable_compilation_cache(args.cache_dir if args.cache_dir is not None else default_cache_dir())


@contextlib.contextmanager
def precision(name: str | None):
    """Run with float64 on (``"f64"``) or off (``"f32"``), restoring the previous setting afterwards (so
    `main` can be called in-process, e.g. from tests, without leaking the setting)."""
    if name is None:
        yield
        return
    import jax

    previous = bool(jax.config.jax_enable_x64)
    jax.config.update("jax_enable_x64", name == "f64")
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)


def prepare_out(out: Path) -> None:
    """Fail before any work when ``out`` cannot hold results: it is a file, or neither it nor its nearest
    existing parent folder accepts a new entry (found by creating and removing a hidden folder there, which
    also catches read-only file systems and folders that permissions would let only another user write).

    Raises:
        UsageError: one line naming ``--out`` and why (exit status 2).
    """
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    existing = Path(os.path.abspath(out))
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"--out {out}: {existing} is not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".lightfit-probe-", dir=existing))
    except OSError as error:
        raise UsageError(f"--out {out}: cannot write in {existing} ({error.strerror or error})") from None
