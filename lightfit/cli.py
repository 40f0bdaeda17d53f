"""The ``lightfit`` command (also ``python -m lightfit``): fit, render, check and demo captures.

::

    lightfit fit DIR [DIR ...] [--out OUT] [--rig directional:1,point:1] [--solver lm|gn|dogleg|bfgs]
                 [--shared | --per-image] [--precision f32|f64] [--json] [--plots | --no-plots]
                 [--quiet] [--overwrite] [--debug]
    lightfit render DIR --out OUT [--truth] [--overwrite]
    lightfit check DIR [DIR ...]
    lightfit demo [--out OUT] [--size 96]
    lightfit --version

This module owns all file output, printing, progress display, exit codes and the one ``jax.config`` change
(``--precision f64`` turns on float64 for the duration of the command); the library stays quiet.

Exit status: 0 everything succeeded; 1 some fit did not converge or failed at run time (results of the
others are still written); 2 bad command line or bad input (a capture that cannot be read, an output that
exists without ``--overwrite``), reported in one line naming the file and field, without a traceback unless
``--debug``. In a batch the worst status wins (2 over 1 over 0) and every other capture is still processed.

Outputs of ``fit`` (one folder per capture, ``OUT/<capture folder name>/``; with ``--per-image`` one
sub-folder per image, ``OUT/<capture>/<image name>/``):

``result.json``   `lightfit.report.result_to_json` plus ``capture`` (path, name, views), ``versions``
                  (lightfit, jax, optimistix, python), ``options``, ``timing`` (read, fit, output seconds)
``report.txt``    `lightfit.report.fit_report` (errors against ``truth.json`` when the capture has one)
``fit.png``       per view: observed | fitted | residual heat map (whitened by the noise model)
``convergence.png`` the cost after each solver step, log scale

A capture's folder is assembled in a hidden temporary sibling and renamed into place when complete, and
every file is itself written to a temporary name and renamed, so an interrupted run never leaves a partial
``result.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

PROG = "lightfit"
DEFAULT_OUT = "lightfit-out"
RESULT_FILE, REPORT_FILE, FIT_FIGURE, CONVERGENCE_FIGURE = "result.json", "report.txt", "fit.png", "convergence.png"
EXIT_OK, EXIT_FAILED, EXIT_INPUT = 0, 1, 2
_PRECISIONS = ("f32", "f64")
_SOLVERS = ("lm", "gn", "dogleg", "bfgs")
_LINEAR_SOLVERS = ("cholesky", "svd", "qr")
_ROBUST = ("none", "huber", "cauchy")
_FLOAT_SUFFIXES = (".exr", ".tif", ".tiff")


class UsageError(Exception):
    """A bad command line or a bad input that stops the whole command (exit status 2)."""


# --------------------------------------------------------------------------------------------- parsing


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (no usage dump), turned into exit status 2 by `main`."""

    def error(self, message):
        raise UsageError(message)


class _VersionAction(argparse.Action):
    """``--version``, computed only when asked (it imports jax)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def _versions() -> dict[str, str]:
    import importlib.metadata

    import lightfit

    out = {"lightfit": lightfit.__version__}
    for package in ("jax", "jaxlib", "optimistix", "equinox"):
        try:
            out[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            out[package] = "unknown"
    out["python"] = ".".join(map(str, sys.version_info[:3]))
    return out


def version_text() -> str:
    v = _versions()
    return (f"{PROG} {v['lightfit']} (jax {v['jax']}, optimistix {v['optimistix']}, equinox {v['equinox']}, "
            f"python {v['python']})")


def parse_rig(text: str) -> tuple[str, ...]:
    """``"directional:1,point:2"`` (a count of 1 may be left out: ``"directional,point"``) to the light kinds
    in order: ``("directional", "point", "point")``. Raises `UsageError` for unknown kinds or bad counts."""
    from lightfit.scene import LIGHT_KINDS

    kinds: list[str] = []
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise UsageError(f"--rig: expected kind:count[,kind:count...], e.g. directional:1,point:1; got {text!r}")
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


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}") from None
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}")
    return value


def _common(parser: argparse.ArgumentParser, *, precision: bool = True) -> None:
    if precision:
        parser.add_argument("--precision", choices=_PRECISIONS, default="f32",
                            help="f32 (default) or f64: float64 throughout (enabled before anything is traced)")
    parser.add_argument("--quiet", "-q", action="store_true",
                        help="print only errors (and --json lines); no progress, reports or summary")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")


def _solver_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("solver")
    group.add_argument("--solver", choices=_SOLVERS, default="lm",
                       help="lm (Levenberg-Marquardt, default), gn (Gauss-Newton), dogleg or bfgs")
    group.add_argument("--linear-solver", choices=_LINEAR_SOLVERS, default="cholesky",
                       help="for lm/gn/dogleg: cholesky (normal equations, default), svd or qr")
    group.add_argument("--max-steps", type=_positive_int, default=100, help="solver step cap (default 100)")
    group.add_argument("--starts", type=_positive_int, default=4,
                       help="closed-form starts solved in parallel (default 4)")
    group.add_argument("--robust", choices=_ROBUST, default="none",
                       help="robust loss on whitened residuals: none (default), huber or cauchy")
    group.add_argument("--pixel-fraction", type=_fraction, default=1.0,
                       help="fit a random fraction of the usable pixels (default 1)")
    group.add_argument("--seed", type=int, default=0, help="seed of the starts and pixel subsampling")


_FIT_EPILOG = f"""\
outputs (per capture, in OUT/<capture folder name>/; with --per-image one sub-folder per image,
OUT/<capture>/<image name>/, each holding the same four files):
  {RESULT_FILE}      fitted rig, values +/- std errors, covariance, statistics, status, versions, timing
  {REPORT_FILE}       the text report (also printed)
  {FIT_FIGURE}          observed | fitted | residual per view        (not with --no-plots)
  {CONVERGENCE_FIGURE}  cost per solver step, log scale              (not with --no-plots)
An existing OUT/<capture> is kept (an error for that capture) unless --overwrite.

--json prints one JSON object per line on stdout: per capture (per image with --per-image) the content of
{RESULT_FILE}, or {{"capture": ..., "status": "error", "error": ...}}; no reports or summary then.

exit status: 0 all converged; 1 some fit did not converge or failed; 2 bad arguments or input
(the other captures are still fitted and written)."""


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Inverse lighting: recover the lights that lit a known object "
                                            "from its photographs.")
    parser.add_argument("--version", action=_VersionAction, help="print the version and exit")
    commands = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")

    fit = commands.add_parser("fit", help="fit the light rig of one or more capture folders",
                              description="Fit the light rig of each capture folder and write its results.",
                              epilog=_FIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    fit.add_argument("dirs", nargs="+", type=Path, metavar="DIR",
                     help='capture folders (see "The capture folder" in README.md)')
    fit.add_argument("--out", "-o", type=Path, default=Path(DEFAULT_OUT),
                     help=f"output folder (default ./{DEFAULT_OUT})")
    fit.add_argument("--rig", default=None, metavar="KIND:N,...",
                     help="fit these lights instead of the capture's rig, e.g. directional:1,point:1 "
                          "(kinds: directional, point, area)")
    mode = fit.add_mutually_exclusive_group()
    mode.add_argument("--shared", dest="per_image", action="store_false", default=False,
                      help="one rig shared by all images of a capture (default)")
    mode.add_argument("--per-image", dest="per_image", action="store_true",
                      help="an independent fit per image, written to OUT/<capture>/<image name>/")
    fit.add_argument("--batch", action="store_true",
                     help="solve all captures together: one vmapped program per group of equal shape (faster "
                          "for many similar captures; no cost history)")
    fit.add_argument("--json", action="store_true", help="print one JSON object per result per line")
    fit.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                     help=f"write {FIT_FIGURE} and {CONVERGENCE_FIGURE} (default: yes)")
    fit.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    _solver_options(fit)
    _common(fit)
    fit.set_defaults(run=_run_fit)

    render = commands.add_parser("render", help="render a capture's cameras with its initial or true rig",
                                 description="Render every camera of a capture with the forward model and "
                                             "write one image per view, in the capture's format (8/16-bit "
                                             "PNG, or float EXR/TIFF) and color space.")
    render.add_argument("dir", type=Path, metavar="SCENE_DIR", help="capture folder")
    render.add_argument("--out", "-o", type=Path, required=True, help="folder for the images")
    render.add_argument("--truth", action="store_true",
                        help="render truth.json's rig and material (default: the initial guesses of scene.json)")
    render.add_argument("--overwrite", action="store_true", help="replace existing images")
    _common(render)
    render.set_defaults(run=_run_render)

    check = commands.add_parser("check", help="validate capture folders without fitting",
                                description="Read and validate each capture folder (scene.json, mesh, "
                                            "images, masks, cameras, truth.json) and say what is wrong. "
                                            "Exit status 0 when all are valid, 2 otherwise.")
    check.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="capture folders")
    _common(check, precision=False)
    check.set_defaults(run=_run_check)

    demo = commands.add_parser("demo", help="synthesize a small capture, fit it and show the report",
                               description="Synthesize a sphere lit by one directional light and ambient "
                                           "(the bundled example's kind of scene) with data_synth, fit it, "
                                           "print the report and where the pictures are.")
    demo.add_argument("--out", "-o", type=Path, default=None,
                      help="folder for the capture and results (default: a new temporary folder)")
    demo.add_argument("--size", type=_positive_int, default=96, help="image width = height (default 96)")
    demo.add_argument("--seed", type=int, default=1, help="seed of the synthetic scene (default 1)")
    demo.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                      help="write the pictures (default: yes)")
    demo.add_argument("--overwrite", action="store_true", help="replace an existing demo in --out")
    _common(demo)
    demo.set_defaults(run=_run_demo)
    return parser


# ------------------------------------------------------------------------------------------ console


class _Console:
    """Where output goes. Progress (rich) only when stdout and stderr are terminals and not ``--quiet``;
    reports and tables on stdout, errors on stderr."""

    def __init__(self, *, quiet: bool = False, debug: bool = False, json_lines: bool = False):
        self.quiet, self.debug, self.json_lines = quiet, debug, json_lines
        self.interactive = not quiet and _isatty(sys.stdout) and _isatty(sys.stderr)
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
        print(json.dumps(_json_safe(data), allow_nan=False, separators=(",", ":")), flush=True)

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

        progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TimeElapsedColumn(), console=Console(), transient=True)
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


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _json_safe(value: Any) -> Any:
    """Plain JSON values: numpy scalars and arrays to Python, non-finite floats to ``None``, paths to text."""
    import numpy as np

    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


# -------------------------------------------------------------------------------------------- precision


@contextlib.contextmanager
def _precision(name: str | None):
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


# ----------------------------------------------------------------------------------------- atomic output


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _write_text(path: Path, text: str) -> Path:
    """Write a text file atomically (temporary file in the same folder, then ``os.replace``), readable as a
    normal file (``0o666`` less the umask; ``mkstemp`` alone would leave it private)."""
    handle, temp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(text)
        os.chmod(temp, 0o666 & ~_umask())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise
    return path


def _write_json(path: Path, data: dict) -> Path:
    from lightfit.capture import dumps_json

    return _write_text(path, dumps_json(_json_safe(data)))


def _is_output_folder(path: Path) -> bool:
    """Whether ``path`` is a folder this command wrote (holds a result.json, directly or one level down)."""
    if (path / RESULT_FILE).is_file():
        return True
    return path.is_dir() and any((child / RESULT_FILE).is_file() for child in path.iterdir() if child.is_dir())


def _occupied(path: Path) -> bool:
    return path.exists() and (not path.is_dir() or any(path.iterdir()))


class OutputExists(Exception):
    """The output folder of a capture exists and ``--overwrite`` was not given (or it is not ours)."""


def _check_target(target: Path, overwrite: bool) -> None:
    if not _occupied(target):
        return
    if not overwrite:
        raise OutputExists(f"{target}: the output already exists; pass --overwrite to replace it")
    if not target.is_dir() or not _is_output_folder(target):
        raise OutputExists(f"{target}: refusing to replace it with --overwrite: it is not a {PROG} output folder "
                           f"(no {RESULT_FILE})")


def _publish(target: Path, overwrite: bool, write: Callable[[Path], None]) -> Path:
    """Assemble a folder with ``write(staging)`` in a hidden temporary sibling, then rename it to ``target``
    (replacing an existing output only with ``overwrite``). Nothing partial is ever left at ``target``."""
    from lightfit.capture import replace_folder

    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
    try:
        os.chmod(staging, 0o777 & ~_umask())
        write(staging)
        _check_target(target, overwrite)
        replace_folder(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return target


# ------------------------------------------------------------------------------------------------ fit


@dataclasses.dataclass
class FitSettings:
    """What `fit` does with each capture (from the command line)."""

    out: Path
    rig: tuple[str, ...] | None = None
    per_image: bool = False
    batch: bool = False
    plots: bool = True
    overwrite: bool = False
    precision: str = "f32"
    solver: str = "lm"
    linear_solver: str = "cholesky"
    max_steps: int = 100
    starts: int = 4
    robust: str | None = None
    pixel_fraction: float = 1.0
    seed: int = 0

    @classmethod
    def from_args(cls, args, out: Path) -> FitSettings:
        robust = getattr(args, "robust", "none")
        return cls(out=out, rig=parse_rig(args.rig) if getattr(args, "rig", None) is not None else None,
                   per_image=getattr(args, "per_image", False), batch=getattr(args, "batch", False),
                   plots=args.plots, overwrite=args.overwrite,
                   precision=args.precision, solver=getattr(args, "solver", "lm"),
                   linear_solver=getattr(args, "linear_solver", "cholesky"),
                   max_steps=getattr(args, "max_steps", 100), starts=getattr(args, "starts", 4),
                   robust=None if robust == "none" else robust,
                   pixel_fraction=getattr(args, "pixel_fraction", 1.0), seed=getattr(args, "seed", 0))

    def options(self):
        from lightfit.fit import FitOptions

        # The cost history (for convergence.png, also saved in result.json) is recorded only with the plots:
        # it steps the solver once more in Python.
        return FitOptions(solver=self.solver, linear_solver=self.linear_solver, max_steps=self.max_steps,
                          n_starts=self.starts, robust=self.robust, pixel_fraction=self.pixel_fraction,
                          seed=self.seed, record_history=self.plots)


@dataclasses.dataclass
class Outcome:
    """What happened to one capture of a batch.

    Attributes:
        path: the capture folder as given.
        name: its output name (``OUT/<name>``).
        state: ``"converged"``, ``"not converged"``, ``"failed"`` (run-time error) or ``"invalid"`` (bad input
            or existing output).
        message: the error, for failed/invalid.
        results: ``(view name or None, FitResult)`` pairs.
        seconds: wall time for this capture.
        out_dir: where its outputs are (``None`` if nothing was written).
    """

    path: Path
    name: str
    state: str
    message: str = ""
    results: list = dataclasses.field(default_factory=list)
    seconds: float = 0.0
    out_dir: Path | None = None

    @property
    def exit_code(self) -> int:
        return {"converged": EXIT_OK, "not converged": EXIT_FAILED, "failed": EXIT_FAILED}.get(self.state, EXIT_INPUT)


def _output_names(dirs: Sequence[Path]) -> list[str]:
    """One distinct output name per capture: the folder's name, ``-2``, ``-3``... for repeats."""
    names, used = [], set()
    for path in dirs:
        base = Path(os.path.abspath(path)).name or "capture"
        name, k = base, 2
        while name in used:
            name, k = f"{base}-{k}", k + 1
        used.add(name)
        names.append(name)
    return names


def _read_truth(path: Path, console: _Console):
    """The capture's truth.json, if it has one and it is readable (a warning otherwise)."""
    from lightfit.capture import TRUTH_FILE, CaptureError, read_truth

    if not (path / TRUTH_FILE).is_file():
        return None
    try:
        return read_truth(path)
    except CaptureError as error:
        console.warn(f"{error} (truth.json ignored)")
        return None


def _light_summary(result) -> tuple[list[str], list[str]]:
    """Per light: its geometry with uncertainty, and its intensity (for the summary table)."""
    import numpy as np

    from lightfit.scene import AreaLight, DirectionalLight, PointLight

    geometry, intensity = [], []

    def vec(values):
        return "(" + ", ".join(f"{v:.3f}" for v in np.asarray(values, dtype=np.float64).tolist()) + ")"

    for index, light in enumerate(result.rig.lights):
        if isinstance(light, DirectionalLight):
            sigma = result.direction_std_deg[index]
            u = f"lights[{index}].direction.u"
            free = u in result.names and bool(result.constrained[result.names.index(u)])
            shown = f" ± {sigma:.2g}°" if sigma is not None and free and math.isfinite(sigma) else ""
            geometry.append(f"{vec(light.direction)}{shown}")
        elif isinstance(light, PointLight):
            geometry.append(f"at {vec(light.position)}")
        elif isinstance(light, AreaLight):
            geometry.append(f"area {vec(light.center)}")
        intensity.append(vec(light.intensity))
    ambient = np.asarray(result.rig.ambient.intensity)
    if "ambient.intensity.r" in result.names or np.any(ambient > 0):
        geometry.append("ambient")
        intensity.append(vec(ambient))
    return geometry, intensity


def _result_extra(capture, path: Path, name: str, view, settings: FitSettings, timing: dict) -> dict:
    from lightfit.capture import FORMAT_VERSION

    return {
        "capture": {"path": os.path.abspath(path), "name": name, "format_version": FORMAT_VERSION,
                    "view": None if view is None else view.name,
                    "views": [v.name for v in capture.views] if view is None else [view.name],
                    "rig_kinds": list(settings.rig or capture.rig_kinds),
                    "rig_overridden": settings.rig is not None},
        "options": {"solver": settings.solver, "linear_solver": settings.linear_solver,
                    "max_steps": settings.max_steps, "starts": settings.starts, "robust": settings.robust,
                    "pixel_fraction": settings.pixel_fraction, "seed": settings.seed,
                    "per_image": settings.per_image, "precision": settings.precision},
        "versions": _versions(),
        "timing": timing,
    }


def _report_text(result, path: Path, view, truth) -> str:
    from lightfit.report import fit_report

    where = os.path.abspath(path) + ("" if view is None else f"  (image {view.name})")
    return f"capture: {where}\n" + fit_report(result, truth=None if truth is None else truth.rig) + "\n"


def _write_result_folder(folder: Path, capture, result, views, extra: dict, report: str, title: str,
                         plots: bool, started: float, console: _Console | None = None) -> dict:
    """The four files of one result (result.json last); returns the result.json content. A figure that
    cannot be drawn is a warning (and ``plots_error`` in result.json), not a lost fit."""
    from lightfit.report import result_to_json

    folder.mkdir(parents=True, exist_ok=True)
    _write_text(folder / REPORT_FILE, report)
    if plots:
        start = time.perf_counter()
        try:
            from lightfit import plots as figures

            figures.save_fit_figure(folder / FIT_FIGURE, figures.view_panels(capture, result, views), title=title)
            figures.save_convergence_figure(folder / CONVERGENCE_FIGURE, result.history,
                                            title=f"{title}: {result.solver}, {result.status}")
        except Exception as error:  # noqa: BLE001 - keep the fit, say what went wrong with the picture
            extra["plots_error"] = f"{type(error).__name__}: {error}"
            if console is not None:
                console.warn(f"{folder.name}: the figures were not written ({extra['plots_error']})")
        extra["timing"]["plots_s"] = time.perf_counter() - start
    extra["timing"]["total_s"] = time.perf_counter() - started
    data = _json_safe(result_to_json(result, extra=extra))
    _write_json(folder / RESULT_FILE, data)  # last: a folder with a result.json is complete
    return data


@dataclasses.dataclass
class Prefit:
    """A capture already read and fitted as part of a ``--batch`` solve (the result, or the setup error)."""

    capture: Any
    fitted: Any
    read_s: float
    fit_s: float


def fit_capture(path: Path, name: str, settings: FitSettings, console: _Console,
                prefit: Prefit | None = None) -> Outcome:
    """Read, fit and write one capture (or only write, given a `Prefit`); never raises for bad input or a
    failed fit (see `Outcome`)."""
    import lightfit
    from lightfit.capture import CaptureError, read_capture
    from lightfit.scene import InvalidSceneError

    start = time.perf_counter()
    target = settings.out / name

    def finish(state: str, message: str = "", exc: BaseException | None = None, **kw) -> Outcome:
        if message:
            console.error(message, exc=exc)
        return Outcome(path, name, state, message, seconds=time.perf_counter() - start, **kw)

    try:
        _check_target(target, settings.overwrite)
    except OutputExists as error:
        return finish("invalid", str(error))
    if prefit is None:
        try:
            capture = read_capture(path)
        except CaptureError as error:
            return finish("invalid", str(error), error)
        read_s = time.perf_counter() - start
        kinds = settings.rig if settings.rig is not None else capture.rig_kinds
        fit_start = time.perf_counter()
        try:
            fitted = lightfit.fit(capture, kinds=kinds, options=settings.options(), per_image=settings.per_image)
        except Exception as error:  # noqa: BLE001 - reported below; the batch goes on
            fitted = error
        fit_s = time.perf_counter() - fit_start
    else:
        capture, fitted, read_s, fit_s = prefit.capture, prefit.fitted, prefit.read_s, prefit.fit_s
    if isinstance(fitted, (CaptureError, InvalidSceneError)):
        return finish("invalid", f"{path}: {fitted}", fitted)
    if isinstance(fitted, Exception):  # a failed fit is reported and the batch goes on
        return finish("failed", f"{path}: the fit failed: {type(fitted).__name__}: {fitted}", fitted)
    truth = _read_truth(path, console)
    if settings.per_image:
        pairs = list(zip(capture.views, fitted))
    else:
        pairs = [(None, fitted)]

    records: list[tuple[Any, Any, dict, str]] = []

    def write(staging: Path) -> None:
        for view, result in pairs:
            folder = staging if view is None else staging / view.name
            timing = {"read_s": read_s, "fit_s": fit_s if view is None else result.time_s,
                      "batch_fit_s": fit_s}
            extra = _result_extra(capture, path, name, view, settings, timing)
            report = _report_text(result, path, view, truth)
            title = name if view is None else f"{name} / {view.name}"
            views = capture.views if view is None else [view]
            data = _write_result_folder(folder, capture, result, views, extra, report, title, settings.plots,
                                        start, console)
            records.append((view, result, data, report))

    try:
        _publish(target, settings.overwrite, write)
    except OutputExists as error:
        return finish("invalid", str(error))
    except (CaptureError, InvalidSceneError) as error:
        return finish("invalid", f"{path}: {error}", error)
    except Exception as error:  # noqa: BLE001 - e.g. a full disk: this capture fails, the batch goes on
        return finish("failed", f"{path}: writing the results failed: {type(error).__name__}: {error}", error)

    for view, result, data, report in records:
        if console.json_lines:
            console.json(data)
        else:
            console.out(report)
    state = "converged" if all(result.success for _, result in pairs) else "not converged"
    if state != "converged":
        bad = [f"{name}" + ("" if view is None else f"/{view.name}") + f": {result.status}"
               for view, result in pairs if not result.success]
        console.error("did not converge: " + "; ".join(bad))
    return Outcome(path, name, state, results=[(None if v is None else v.name, r) for v, r in pairs],
                   seconds=time.perf_counter() - start, out_dir=target)


def _summary_rows(outcomes: Sequence[Outcome]) -> list[tuple[str, str, str, str, str, str]]:
    rows = []
    for outcome in outcomes:
        if not outcome.results:
            status = "input error" if outcome.state == "invalid" else outcome.state
            rows.append((outcome.name, status, "-", "-", "-", f"{outcome.seconds:.1f} s"))
            continue
        for view, result in outcome.results:
            geometry, intensity = _light_summary(result)
            label = outcome.name if view is None else f"{outcome.name}/{view}"
            rows.append((label, result.status, "\n".join(geometry), "\n".join(intensity), str(result.ndata),
                         f"{result.time_s:.1f} s"))
    return rows


_SUMMARY_HEADER = ("capture", "status", "direction ± σ / position", "intensity (r, g, b)", "n", "time")


def _print_summary(outcomes: Sequence[Outcome], console: _Console) -> None:
    if console.quiet or console.json_lines:
        return
    rows = _summary_rows(outcomes)
    if console.interactive:
        from rich import box
        from rich.console import Console
        from rich.table import Table

        table = Table(title="lightfit fit: summary", title_justify="left", box=box.SIMPLE_HEAD)
        for index, header in enumerate(_SUMMARY_HEADER):
            table.add_column(header, justify="right" if index >= 4 else "left", no_wrap=index != 0)
        styles = {"converged": "green", "input error": "red", "failed": "red"}
        for row in rows:
            table.add_row(*row, style=styles.get(row[1], "yellow"))
        Console().print(table)
        return
    flat = [tuple(cell.replace("\n", "; ") for cell in row) for row in [_SUMMARY_HEADER, *rows]]
    widths = [max(len(row[i]) for row in flat) for i in range(len(_SUMMARY_HEADER))]
    lines = ["summary:"]
    for row in flat:
        lines.append("  ".join(cell.ljust(width) if i < 4 else cell.rjust(width)
                               for i, (cell, width) in enumerate(zip(row, widths))).rstrip())
    console.out("\n".join(lines))


def _solve_together(dirs: Sequence[Path], names: Sequence[str], settings: FitSettings,
                    console: _Console) -> dict[int, Prefit]:
    """``--batch``: read every capture, then fit all readable ones in one `lightfit.fit_captures` call
    (vmapped groups of equal shape). Unreadable or existing outputs are left to `fit_capture` to report."""
    import lightfit
    from lightfit.capture import CaptureError, read_capture

    read: dict[int, tuple[Any, float]] = {}
    with console.progress(len(dirs), "reading") as progress:
        for index, (path, name) in enumerate(zip(dirs, names)):
            progress.step(f"reading {name}")
            start = time.perf_counter()
            try:
                _check_target(settings.out / name, settings.overwrite)
                read[index] = (read_capture(Path(path)), time.perf_counter() - start)
            except (CaptureError, OutputExists):
                pass  # fit_capture reads it again and reports the error in batch order
            progress.advance()
    order = sorted(read)
    if not order:
        return {}
    start = time.perf_counter()
    with console.progress(1, "fitting") as progress:
        progress.step(f"fitting {len(order)} captures as one batch")
        fitted = lightfit.fit_captures([read[i][0] for i in order], kinds=settings.rig,
                                       options=settings.options())
        progress.advance()
    share = (time.perf_counter() - start) / len(order)
    return {i: Prefit(read[i][0], result, read[i][1], share) for i, result in zip(order, fitted)}


def fit_batch(dirs: Sequence[Path], settings: FitSettings, console: _Console,
              names: Sequence[str] | None = None) -> list[Outcome]:
    """Fit every capture of ``dirs``; each bad or failing one is reported and the others go on. With
    ``settings.batch`` the captures are solved together (one vmapped program per group of equal shape)."""
    names = _output_names(dirs) if names is None else list(names)
    prefits = _solve_together(dirs, names, settings, console) if settings.batch else {}
    outcomes = []
    with console.progress(len(dirs), "fitting") as progress:
        for number, (path, name) in enumerate(zip(dirs, names), start=1):
            progress.step(f"{'writing' if prefits else 'fitting'} {name} ({number}/{len(dirs)})")
            outcome = fit_capture(Path(path), name, settings, console, prefits.get(number - 1))
            if console.json_lines and outcome.state in ("invalid", "failed"):
                console.json({"capture": os.path.abspath(path), "name": name, "status": "error",
                              "success": False, "error": outcome.message})
            outcomes.append(outcome)
            progress.advance()
    return outcomes


def _exit_code(outcomes: Sequence[Outcome]) -> int:
    return max((outcome.exit_code for outcome in outcomes), default=EXIT_OK)


def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")


def _run_fit(args, console: _Console) -> int:
    settings = FitSettings.from_args(args, args.out)
    settings.options()  # bad option combinations are usage errors, before anything is read
    if settings.batch and settings.per_image:
        raise UsageError("--batch and --per-image cannot be combined (--per-image already solves a capture's "
                         "images as one batch)")
    _prepare_out(args.out)
    outcomes = fit_batch(args.dirs, settings, console)
    _print_summary(outcomes, console)
    written = [o for o in outcomes if o.out_dir is not None]
    if written and not console.json_lines:
        console.out(f"results: {os.path.abspath(args.out)}" + (f" ({len(written)} of {len(outcomes)} captures)"
                                                               if len(written) != len(outcomes) else ""))
    return _exit_code(outcomes)


# --------------------------------------------------------------------------------------------- render


def _run_render(args, console: _Console) -> int:
    import cv2
    import numpy as np

    from lightfit.capture import CaptureError, float_image_suffix, read_capture, read_truth, write_image
    from lightfit.effects import Effects
    from lightfit.render import render
    from lightfit.scene import Scene

    capture = read_capture(args.dir)
    if args.truth:
        truth = read_truth(args.dir)
        rig, material = truth.rig, truth.material
    else:
        rig, material = capture.initial_rig, capture.material
        if rig is None:
            missing = [i for i, spec in enumerate(capture.rig_spec) if spec.init is None]
            raise CaptureError(f"{capture.root / 'scene.json'}: rig.lights[{missing[0]}].init: missing; rendering "
                               "needs an initial guess for every light (or pass --truth to render truth.json)")
    scene = Scene(capture.mesh, material, rig=rig)
    effects = Effects.of(scene, shading=capture.shading, specular_model=capture.specular_model)
    bit_depth = capture.noise.bit_depth

    def suffix(view) -> str:  # the photo's own format where this OpenCV can write it
        own = Path(view.file).suffix.lower()
        if bit_depth != 32:
            return ".png"
        return own if own in _FLOAT_SUFFIXES and cv2.haveImageWriter(f"x{own}") else float_image_suffix()

    out: Path = args.out
    _prepare_out(out)
    targets = [out / f"{view.name}{suffix(view)}" for view in capture.views]
    existing = [t for t in targets if t.exists()]
    if existing and not args.overwrite:
        raise UsageError(f"{existing[0]}: exists; pass --overwrite to replace it")
    out.mkdir(parents=True, exist_ok=True)
    with console.progress(len(targets), "rendering") as progress:
        for view, target in zip(capture.views, targets):
            progress.step(f"rendering {view.name}")
            image = np.asarray(render(scene, view.camera, sensor=capture.sensor, effects=effects))
            write_image(target, image.astype(np.float32), bit_depth=bit_depth)
            progress.advance()
    which = "truth.json's rig" if args.truth else "the initial rig"
    console.out(f"rendered {len(targets)} view(s) of {args.dir} with {which} to {out}: "
                + ", ".join(t.name for t in targets))
    return EXIT_OK


# ---------------------------------------------------------------------------------------------- check


def usable_pixel_counts(capture) -> list[int]:
    """Per view: pixels a fit would use (covered by the mesh, inside the mask, not saturated)."""
    import numpy as np

    from lightfit.raster import rasterize

    return [int(np.count_nonzero(np.asarray(rasterize(capture.mesh, view.camera).mask, bool) & view.usable))
            for view in capture.views]


def _describe(capture, counts: Sequence[int]) -> str:
    views = capture.views
    sizes = sorted({f"{v.camera.width}x{v.camera.height}" for v in views})
    depth = {8: "8-bit", 16: "16-bit", 32: "float"}[capture.noise.bit_depth]
    lights = " + ".join(capture.rig_kinds) or "no lights"
    if capture.ambient:
        lights += " + ambient"
    return (f"{len(views)} view{'s' if len(views) != 1 else ''} {', '.join(sizes)}, "
            f"{'sRGB' if capture.sensor.srgb else 'linear'} {depth}, rig: {lights}, "
            f"{sum(counts)} usable pixels")


def check_capture(path: Path) -> str:
    """Validate one capture folder as `fit` would read it; returns a one-line description.

    Raises:
        CaptureError: what is wrong, naming the file and field.
    """
    from lightfit.capture import TRUTH_FILE, CaptureError, read_capture, read_truth

    capture = read_capture(path)
    counts = usable_pixel_counts(capture)
    for view, count in zip(capture.views, counts):
        if count == 0:
            raise CaptureError(f"{capture.root / view.file}: no usable pixels: the mesh covers none of the image's "
                               "unmasked, unsaturated pixels")
    description = _describe(capture, counts)
    if (Path(path) / TRUTH_FILE).is_file():
        truth = read_truth(path)
        if truth.rig.kinds != capture.rig_kinds:
            description += f"; truth.json has lights {', '.join(truth.rig.kinds)}"
        else:
            description += "; truth.json ok"
    return description


def _run_check(args, console: _Console) -> int:
    from lightfit.capture import CaptureError
    from lightfit.scene import InvalidSceneError

    status = EXIT_OK
    with console.progress(len(args.dirs), "checking") as progress:
        for path in args.dirs:
            progress.step(f"checking {path}")
            try:
                console.out(f"ok: {path}: {check_capture(path)}")
            except (CaptureError, InvalidSceneError) as error:
                console.error(str(error), exc=error)
                status = EXIT_INPUT
            progress.advance()
    return status


# ----------------------------------------------------------------------------------------------- demo


def demo_spec(size: int = 96, seed: int = 1):
    """The demo scene: a Phong sphere (ks 0.3, n 32) lit by one directional light 30 degrees off the view and
    a little ambient, sRGB 8-bit with shot + read noise (0.5% of full scale) -- like examples/sphere_1light."""
    from data_synth import CaptureSpec, LightPlacement

    return CaptureSpec("demo_sphere", "sphere", lights=(LightPlacement("directional", 30.0, 20.0),), ambient=0.05,
                       ks=0.3, shininess=32.0, noise=0.005, size=size, seed=seed,
                       description="lightfit demo: sphere, 1 directional + ambient")


def _run_demo(args, console: _Console) -> int:
    from data_synth import write_spec

    out = Path(tempfile.mkdtemp(prefix="lightfit-demo-")) if args.out is None else args.out
    _prepare_out(out)
    spec = demo_spec(args.size, args.seed)
    capture_dir = out / spec.name
    results = out / "results"
    if _occupied(capture_dir) and not args.overwrite:
        raise UsageError(f"{capture_dir}: exists; pass --overwrite to replace the demo")
    console.out(f"synthesizing {spec.description} ({args.size}x{args.size}) into {capture_dir}")
    write_spec(spec, capture_dir, overwrite=args.overwrite)
    settings = FitSettings(out=results, plots=args.plots, overwrite=args.overwrite, precision=args.precision)
    outcomes = fit_batch([capture_dir], settings, console, names=[spec.name])
    outcome = outcomes[0]
    if outcome.out_dir is not None:
        files = [outcome.out_dir / name for name in (RESULT_FILE, REPORT_FILE)]
        if args.plots:
            files += [outcome.out_dir / FIT_FIGURE, outcome.out_dir / CONVERGENCE_FIGURE]
        console.out("the capture:  " + str(capture_dir))
        console.out("the results:  " + ", ".join(str(f) for f in files))
        console.out(f"try:          {PROG} fit {capture_dir} --out {results} --overwrite")
    return _exit_code(outcomes)


# ----------------------------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); returns the exit status (see the module
    docstring). Safe to call repeatedly in one process (tests do): the precision setting is restored."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    console = _Console(debug=debug)
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exit_:  # --help, --version
            return int(exit_.code or 0) if not isinstance(exit_.code, str) else EXIT_INPUT
        if args.command is None:
            raise UsageError(f"expected a command: fit, render, check or demo (see {PROG} --help)")
        console = _Console(quiet=args.quiet, debug=args.debug, json_lines=getattr(args, "json", False))
        with _precision(getattr(args, "precision", None)):
            return args.run(args, console)
    except UsageError as error:
        console.error(str(error), exc=error)
        return EXIT_INPUT
    except ValueError as error:  # CaptureError / InvalidSceneError: the message names the file and field
        console.error(str(error), exc=error)
        return EXIT_INPUT
    except KeyboardInterrupt as error:
        console.error("interrupted (no partial results were left behind)", exc=error)
        return 130
    except OSError as error:
        console.error(f"{type(error).__name__}: {error}", exc=error)
        return EXIT_FAILED
    except Exception as error:  # noqa: BLE001 - the one place that turns a bug into a message
        console.error(f"{type(error).__name__}: {error} (run with --debug for the traceback)", exc=error)
        return EXIT_FAILED


def entrypoint() -> None:
    """Console-script entry point (``[project.scripts] lightfit``)."""
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
