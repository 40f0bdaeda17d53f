"""``lightfit fit DIR [DIR ...]``: read, fit and write each capture; a bad or failing capture is reported in
one line and the batch goes on.

Outputs (one folder per capture, ``OUT/<capture folder name>/``; with ``--per-image`` one sub-folder per
image, ``OUT/<capture>/<image name>/``):

``result.json``   `lightfit.result_to_json` plus ``capture`` (path, name, views), ``versions``
                  (lightfit, jax, optimistix, python), ``options``, ``timing`` (read, fit, output seconds)
``report.txt``    `lightfit.fit_report` (errors against ``truth.json`` when the capture has one)
``fit.png``       per view: observed | fitted | residual heat map (whitened by the noise model)
``convergence.png`` the cost after each solver step, log scale
``albedo.png``    with ``--albedo per-pixel`` (a ``rig.per_image`` capture): the fitted albedo multiplier map,
                  16-bit linear (its scale and meaning in ``result.json``'s ``albedo``)
``environment.json``, ``environment.png``, ``environment.exr`` (or ``.tiff``)  with ``--export-env`` and an
                  SH environment in the rig: coefficients, ARCore's 27-float layout, lat-long images
                  (`lightfit.capture.environment`)

A capture's folder is assembled in a hidden temporary sibling and renamed into place when complete, and
every file is itself written to a temporary name and renamed, so an interrupted run never leaves a partial
``result.json``. The output folder is checked for writability before anything is fitted.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lightfit.capture.atomic import write_text
from lightfit.cli.common import (
    add_common_options,
    add_solver_options,
    parse_rig,
    prepare_out,
)
from lightfit.cli.console import EXIT_FAILED, EXIT_INPUT, EXIT_OK, Console, UsageError, json_safe
from lightfit.cli.output import (
    CONVERGENCE_FIGURE,
    FIT_FIGURE,
    REPORT_FILE,
    RESULT_FILE,
    OutputExists,
    check_target,
    publish,
    write_result_json,
)
from lightfit.cli.summary import print_summary
from lightfit.cli.version import versions

DEFAULT_OUT = "lightfit-out"

FIT_EPILOG = f"""\
outputs (per capture, in OUT/<capture folder name>/; with --per-image one sub-folder per image,
OUT/<capture>/<image name>/, each holding the same four files):
  {RESULT_FILE}      fitted rig, values +/- std errors, covariance, statistics, status, versions, timing
  {REPORT_FILE}       the text report (also printed)
  {FIT_FIGURE}          observed | fitted | residual per view        (not with --no-plots)
  {CONVERGENCE_FIGURE}  cost per solver step, log scale              (not with --no-plots)
An existing OUT/<capture> is kept (an error for that capture) unless --overwrite.

--json prints one JSON object per line on stdout: per capture (per image with --per-image) the content of
{RESULT_FILE}, or {{"capture": ..., "status": "error", "error": ...}}; no reports or summary then.

exit status: 0 all converged and adequate; 1 some fit did not converge, is inadequate or failed;
2 bad arguments or input (the other captures are still fitted and written)."""


@dataclasses.dataclass
class FitSettings:
    """What `fit` does with each capture (from the command line)."""

    out: Path
    rig: tuple[str, ...] | str | None = None  # "auto": the fit chooses the rig
    per_image: bool = False
    batch: bool = False
    plots: bool = True
    overwrite: bool = False
    precision: str = "f32"
    solver: str = "lm"
    linear_solver: str = "auto"
    max_steps: int = 100
    starts: int = 4
    robust: str | None = None
    per_image_robust: str | None = "huber"  # the loss of a rig.per_image capture (`fit_per_image_capture`)
    albedo: str = "uniform"  # a rig.per_image capture's albedo model (`lightfit.photometric.PerImageOptions`)
    pixel_fraction: float = 1.0
    seed: int = 0
    shadows: bool | None = None
    export_env: bool = False

    @classmethod
    def from_args(cls, args, out: Path) -> FitSettings:
        robust = getattr(args, "robust", None)  # None: not given (each fit's default)
        return cls(out=out, rig=parse_rig(args.rig) if getattr(args, "rig", None) is not None else None,
                   per_image=getattr(args, "per_image", False), batch=getattr(args, "batch", False),
                   plots=args.plots, overwrite=args.overwrite,
                   precision=args.precision, solver=getattr(args, "solver", "lm"),
                   linear_solver=getattr(args, "linear_solver", "auto"),
                   max_steps=getattr(args, "max_steps", 100), starts=getattr(args, "starts", 4),
                   robust=None if robust in (None, "none") else robust,
                   per_image_robust="huber" if robust is None else (None if robust == "none" else robust),
                   pixel_fraction=getattr(args, "pixel_fraction", 1.0), seed=getattr(args, "seed", 0),
                   shadows=getattr(args, "shadows", None), export_env=getattr(args, "export_env", False),
                   albedo=getattr(args, "albedo", "uniform").replace("-", "_"))

    def options(self):
        from lightfit import FitOptions

        # The cost history (for convergence.png, also saved in result.json) is recorded only with the plots:
        # it steps the solver once more in Python.
        return FitOptions(solver=self.solver, linear_solver=self.linear_solver, max_steps=self.max_steps,
                          n_starts=self.starts, robust=self.robust, pixel_fraction=self.pixel_fraction,
                          seed=self.seed, record_history=self.plots, shadows=self.shadows)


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
        codes = {"converged": EXIT_OK, "not converged": EXIT_FAILED, "failed": EXIT_FAILED}
        return codes.get(self.state, EXIT_INPUT)


def output_names(dirs: Sequence[Path]) -> list[str]:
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


def result_extra(capture, path: Path, name: str, view, settings: FitSettings, timing: dict) -> dict:
    from lightfit.capture import FORMAT_VERSION

    return {
        "capture": {"path": os.path.abspath(path), "name": name, "format_version": FORMAT_VERSION,
                    "view": None if view is None else view.name,
                    "views": [v.name for v in capture.views] if view is None else [view.name],
                    "rig_kinds": ("auto" if settings.rig == "auto"
                                  else list(settings.rig or capture.rig_kinds)),
                    "rig_overridden": settings.rig is not None,
                    "per_image_lights": bool(capture.per_image_lights)},
        "options": {"solver": settings.solver, "linear_solver": settings.linear_solver,
                    "max_steps": settings.max_steps, "starts": settings.starts,
                    "robust": (settings.per_image_robust if shared_material_fit(capture, settings)
                               else settings.robust),
                    "pixel_fraction": settings.pixel_fraction, "seed": settings.seed,
                    "per_image": settings.per_image, "precision": settings.precision,
                    "shadows": settings.shadows, "albedo": settings.albedo},
        "versions": versions(),
        "timing": timing,
    }


def report_text(result, path: Path, view, truth) -> str:
    from lightfit.report import fit_report

    where = os.path.abspath(path) + ("" if view is None else f"  (image {view.name})")
    rig = None if truth is None else truth.rig
    note = ""
    if truth is not None and result.light_views:  # one light per image: compare with each image's true light
        rig, note = per_image_truth_rig(result, truth)
    return f"capture: {where}\n{note}" + fit_report(result, truth=rig) + "\n"


def per_image_truth_rig(result, truth):
    """The true per-image lights (``truth.json`` ``extra.per_image_lights``) in the fit's gauge: every true
    intensity times one least-squares scale per color channel (only albedo x intensity is identifiable), and
    a line saying so; ``(None, "")`` when the truth has no per-image lights."""
    import numpy as np

    from lightfit.capture.diligent import PER_IMAGE_TRUTH_KEY, per_image_truth
    from lightfit.scene import AmbientLight, DirectionalLight, LightRig

    if not truth.extra.get(PER_IMAGE_TRUTH_KEY):
        return None, ""
    lights = per_image_truth(truth)
    true = np.array([np.asarray(light.intensity, np.float64) for light in lights])
    fitted = np.array([np.asarray(light.intensity, np.float64) for light in result.rig.lights])
    if true.shape != fitted.shape:
        return LightRig(lights, AmbientLight(0.0)), ""
    scale = np.sum(fitted * true, axis=0) / np.maximum(np.sum(true * true, axis=0), 1e-300)
    gauged = [DirectionalLight(light.direction, scale * np.asarray(light.intensity, np.float64))
              for light in lights]
    note = ("truth: per-image lights; true intensities x (" + ", ".join(f"{x:.4g}" for x in scale)
            + ") per channel (the gauge: the fit's intensities are albedo x intensity)\n")
    return LightRig(gauged, AmbientLight(0.0)), note


def write_result_folder(folder: Path, capture, result, views, extra: dict, report: str, title: str,
                         plots: bool, started: float, console: Console | None = None) -> dict:
    """The four files of one result (result.json last); returns the result.json content. A figure that
    cannot be drawn is a warning (and ``plots_error`` in result.json), not a lost fit."""
    from lightfit.report import result_to_json

    folder.mkdir(parents=True, exist_ok=True)
    write_text(folder / REPORT_FILE, report)
    if result.albedo is not None:
        extra["albedo"] = write_albedo(folder / ALBEDO_FILE, result.albedo)
    if plots:
        start = time.perf_counter()
        try:
            from lightfit import plots as figures

            if result.light_views:  # one light per image: each view with its own light
                panels = per_light_panels(capture, result, views)
                if len(views) > len(panels):
                    title = f"{title} (first {len(panels)} of {len(views)} views)"
            else:
                panels = figures.view_panels(capture, result, views)
            figures.save_fit_figure(folder / FIT_FIGURE, panels, title=title)
            figures.save_convergence_figure(folder / CONVERGENCE_FIGURE, result.history,
                                            title=f"{title}: {result.solver}, {result.status}")
        except Exception as error:  # noqa: BLE001 - keep the fit, say what went wrong with the picture
            extra["plots_error"] = f"{type(error).__name__}: {error}"
            if console is not None:
                console.warn(f"{folder.name}: the figures were not written ({extra['plots_error']})")
        extra["timing"]["plots_s"] = time.perf_counter() - start
    extra["timing"]["total_s"] = time.perf_counter() - started
    data = json_safe(result_to_json(result, extra=extra))
    write_result_json(folder / RESULT_FILE, data)  # last: a folder with a result.json is complete
    return data


ALBEDO_FILE = "albedo.png"


def write_albedo(path: Path, albedo) -> dict:
    """A per-pixel albedo fit's ``(H, W, 3)`` multiplier map (``nan`` where not fitted) as a 16-bit linear
    PNG, scaled so that its largest value is the top code; returns what ``result.json`` says of it."""
    import numpy as np

    from lightfit.capture.images import write_image

    fitted = np.all(np.isfinite(albedo), axis=-1)
    top = float(np.max(albedo[fitted])) if fitted.any() else 1.0
    write_image(path, np.where(fitted[..., None], albedo / top, 0.0), bit_depth=16)
    return {"file": path.name, "pixels": int(fitted.sum()), "scale": 1.0 / top,
            "meaning": "diffuse albedo multiplier on the material's kd (geometric mean 1 over the fitted "
                       "pixels), times scale, as 16-bit linear codes / 65535; 0 where not fitted"}


def export_environment(folder: Path, result) -> None:
    """``--export-env``: the fitted SH environment's files (`lightfit.capture.write_environment`)."""
    from lightfit.capture import write_environment
    from lightfit.report import environment_json

    write_environment(folder, result.rig.environment, std=environment_json(result)["coefficients_std"])


def shared_material_fit(capture, settings: FitSettings) -> bool:
    """Whether ``capture`` is fitted by the per-image-lights solver: it declares ``rig.per_image`` (one
    directional light per image, shared material) and ``--per-image`` (independent fits) was not asked."""
    return bool(capture.per_image_lights) and not settings.per_image


def fit_per_image_capture(capture, settings: FitSettings):
    """A ``rig.per_image`` capture: every image's light and the shared specular material fitted jointly
    (`lightfit.photometric.fit_capture_per_image`), as a `FitResult` (`per_image_fit_result`). The loss is
    ``settings.per_image_robust`` (Huber unless ``--robust none``); ``--pixel-fraction F`` keeps every
    ``round(1 / F)``-th usable pixel; ``--max-steps`` caps each LM solve; ``--albedo per-pixel`` fits a
    diffuse albedo per pixel (a textured object) instead of the capture's uniform one."""
    from lightfit.photometric import PerImageOptions, fit_capture_per_image, per_image_fit_result
    from lightfit.scene import InvalidSceneError

    if settings.rig is not None:
        raise InvalidSceneError("rig.per_image: the capture fits one directional light per image; --rig "
                                "cannot change it")
    options = PerImageOptions(robust=settings.per_image_robust, max_steps=settings.max_steps,
                              albedo=settings.albedo)
    stride = max(1, round(1.0 / settings.pixel_fraction))
    result = fit_capture_per_image(capture, options=options, pixel_stride=stride)
    return per_image_fit_result(result, [view.name for view in capture.views], precision=settings.precision)


def per_light_panels(capture, result, views):
    """``fit.png`` panels of a per-image-lights result: each view rendered with its own light only (at most
    `lightfit.plots.MAX_ROWS` views; the rest are said in the title)."""
    from lightfit import plots as figures
    from lightfit.scene import LightRig

    panels = []
    for view in views[:figures.MAX_ROWS]:
        k = list(capture.views).index(view)
        own = dataclasses.replace(result, rig=LightRig([result.rig.lights[k]], result.rig.ambient))
        panels.extend(figures.view_panels(capture, own, [view]))
    return panels


@dataclasses.dataclass
class Prefit:
    """A capture already read and fitted as part of a ``--batch`` solve (the result, or the setup error)."""

    capture: Any
    truth: Any
    fitted: Any
    read_s: float
    fit_s: float


def fit_capture(path: Path, name: str, settings: FitSettings, console: Console,
                prefit: Prefit | None = None) -> Outcome:
    """Read, fit and write one capture (or only write, given a `Prefit`); never raises for bad input or a
    failed fit (see `Outcome`)."""
    import lightfit
    from lightfit.capture import CaptureError, read_capture, read_truth_if_present
    from lightfit.scene import InvalidSceneError

    start = time.perf_counter()
    target = settings.out / name

    def finish(state: str, message: str = "", exc: BaseException | None = None, **kw) -> Outcome:
        if message:
            console.error(message, exc=exc)
        return Outcome(path, name, state, message, seconds=time.perf_counter() - start, **kw)

    try:
        check_target(target, settings.overwrite)
    except OutputExists as error:
        return finish("invalid", str(error))
    if prefit is None:
        try:  # truth.json too, before the work: `lightfit check` reads both the same way
            capture, truth = read_capture(path), read_truth_if_present(path)
        except CaptureError as error:
            return finish("invalid", str(error), error)
        read_s = time.perf_counter() - start
        kinds = settings.rig if settings.rig is not None else capture.rig_kinds
        fit_start = time.perf_counter()
        try:
            if shared_material_fit(capture, settings):
                fitted = fit_per_image_capture(capture, settings)
            else:
                fitted = lightfit.fit(capture, kinds=kinds, options=settings.options(),
                                      per_image=settings.per_image)
        except Exception as error:  # noqa: BLE001 - reported below; the batch goes on
            fitted = error
        fit_s = time.perf_counter() - fit_start
    else:
        capture, truth, fitted = prefit.capture, prefit.truth, prefit.fitted
        read_s, fit_s = prefit.read_s, prefit.fit_s
        start -= read_s + fit_s  # this capture's shares of the batch's reading and fitting count in its total
    if isinstance(fitted, (CaptureError, InvalidSceneError)):
        return finish("invalid", f"{path}: {fitted}", fitted)
    if isinstance(fitted, Exception):  # a failed fit is reported and the batch goes on
        return finish("failed", f"{path}: the fit failed: {type(fitted).__name__}: {fitted}", fitted)
    if settings.per_image:
        pairs = list(zip(capture.views, fitted, strict=True))
    else:
        pairs = [(None, fitted)]

    records: list[tuple[Any, Any, dict, str]] = []

    def write(staging: Path) -> None:
        for view, result in pairs:
            folder = staging if view is None else staging / view.name
            timing = {"read_s": read_s, "fit_s": fit_s if view is None else result.time_s,
                      "batch_fit_s": fit_s}
            extra = result_extra(capture, path, name, view, settings, timing)
            report = report_text(result, path, view, truth)
            title = name if view is None else f"{name} / {view.name}"
            views = capture.views if view is None else [view]
            if settings.export_env and result.rig.environment is not None:
                export_environment(folder, result)
            data = write_result_folder(folder, capture, result, views, extra, report, title, settings.plots,
                                        start, console)
            records.append((view, result, data, report))

    try:
        publish(target, settings.overwrite, write)
    except OutputExists as error:
        return finish("invalid", str(error))
    except (CaptureError, InvalidSceneError) as error:
        return finish("invalid", f"{path}: {error}", error)
    except Exception as error:  # noqa: BLE001 - e.g. a full disk: this capture fails, the batch goes on
        return finish("failed", f"{path}: writing the results failed: {type(error).__name__}: {error}", error)

    for _, _, data, report in records:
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

def solve_together(dirs: Sequence[Path], names: Sequence[str], settings: FitSettings,
                    console: Console) -> dict[int, Prefit]:
    """``--batch``: read every capture, then fit all readable ones in one `lightfit.fit_captures` call
    (vmapped groups of equal shape). Unreadable or existing outputs are left to `fit_capture` to report."""
    import lightfit
    from lightfit.capture import CaptureError, read_capture, read_truth_if_present

    read: dict[int, tuple[Any, Any, float]] = {}
    with console.progress(len(dirs), "reading") as progress:
        for index, (path, name) in enumerate(zip(dirs, names, strict=True)):
            progress.step(f"reading {name}")
            start = time.perf_counter()
            try:
                check_target(settings.out / name, settings.overwrite)
                capture, truth = read_capture(Path(path)), read_truth_if_present(Path(path))
                if not shared_material_fit(capture, settings):  # a rig.per_image capture is its own solve
                    read[index] = (capture, truth, time.perf_counter() - start)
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
    return {i: Prefit(read[i][0], read[i][1], result, read[i][2], share)
            for i, result in zip(order, fitted, strict=True)}


def fit_batch(dirs: Sequence[Path], settings: FitSettings, console: Console,
              names: Sequence[str] | None = None) -> list[Outcome]:
    """Fit every capture of ``dirs``; each bad or failing one is reported and the others go on. With
    ``settings.batch`` the captures are solved together (one vmapped program per group of equal shape)."""
    names = output_names(dirs) if names is None else list(names)
    prefits = solve_together(dirs, names, settings, console) if settings.batch else {}
    outcomes = []
    with console.progress(len(dirs), "fitting") as progress:
        for number, (path, name) in enumerate(zip(dirs, names, strict=True), start=1):
            progress.step(f"{'writing' if prefits else 'fitting'} {name} ({number}/{len(dirs)})")
            outcome = fit_capture(Path(path), name, settings, console, prefits.get(number - 1))
            if console.json_lines and outcome.state in ("invalid", "failed"):
                console.json({"capture": os.path.abspath(path), "name": name, "status": "error",
                              "success": False, "error": outcome.message})
            outcomes.append(outcome)
            progress.advance()
    return outcomes


def exit_code(outcomes: Sequence[Outcome]) -> int:
    return max((outcome.exit_code for outcome in outcomes), default=EXIT_OK)


def run(args, console: Console) -> int:
    settings = FitSettings.from_args(args, args.out)
    settings.options()  # bad option combinations are usage errors, before anything is read
    if settings.batch and settings.per_image:
        raise UsageError("--batch and --per-image cannot be combined (--per-image already solves a capture's "
                         "images as one batch)")
    if settings.rig == "auto" and settings.per_image:
        raise UsageError("--rig auto chooses one rig per capture; it cannot be combined with --per-image")
    prepare_out(args.out)
    outcomes = fit_batch(args.dirs, settings, console)
    print_summary(outcomes, console)
    written = [o for o in outcomes if o.out_dir is not None]
    if written and not console.json_lines:
        some = f" ({len(written)} of {len(outcomes)} captures)" if len(written) != len(outcomes) else ""
        console.out(f"results: {os.path.abspath(args.out)}{some}")
    return exit_code(outcomes)



def add_parser(commands) -> None:
    """Register ``fit`` on the subcommand set ``commands``."""
    fit = commands.add_parser("fit", help="fit the light rig of one or more capture folders",
                              description="Fit the light rig of each capture folder and write its results.",
                              epilog=FIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    fit.add_argument("dirs", nargs="+", type=Path, metavar="DIR",
                     help='capture folders (see "The capture folder" in README.md)')
    fit.add_argument("--out", "-o", type=Path, default=Path(DEFAULT_OUT),
                     help=f"output folder (default ./{DEFAULT_OUT})")
    fit.add_argument("--rig", default=None, metavar="KIND:N,...",
                     help="fit these lights instead of the capture's rig, e.g. directional:1,point:1 "
                          "(kinds: directional, point, area), or 'auto': choose the number and kinds of "
                          "lights (directional, point; up to 4) by likelihood-ratio tests")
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
    fit.add_argument("--export-env", action="store_true",
                     help="when the rig has an SH environment, also write environment.json (coefficients, "
                          "ARCore's 27-float layout), environment.png (lat-long, for viewing) and "
                          "environment.exr/.tiff (float lat-long radiance)")
    add_solver_options(fit)
    add_common_options(fit)
    fit.set_defaults(run=run)
