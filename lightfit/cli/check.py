"""``lightfit check DIR [DIR ...]``: read and validate capture folders exactly as ``fit`` reads them
(scene.json, mesh, images, masks, cameras, truth.json), without fitting."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from lightfit.cli.common import add_common_options
from lightfit.cli.console import EXIT_INPUT, EXIT_OK, Console


def add_parser(commands) -> None:
    """Register ``check`` on the subcommand set ``commands``."""
    check = commands.add_parser("check", help="validate capture folders without fitting",
                                description="Read and validate each capture folder (scene.json, mesh, "
                                            "images, masks, cameras, truth.json) and say what is wrong. "
                                            "Exit status 0 when all are valid, 2 otherwise.")
    check.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="capture folders")
    add_common_options(check, precision=False)
    check.set_defaults(run=run)


def usable_pixel_counts(capture) -> list[int]:
    """Per view: pixels a fit would use (covered by the mesh, inside the mask, not saturated)."""
    import numpy as np

    return [int(np.count_nonzero(np.asarray(capture.gbuffer(view).mask, bool) & view.usable))
            for view in capture.views]


def describe(capture, counts: Sequence[int]) -> str:
    views = capture.views
    sizes = sorted({f"{v.camera.width}x{v.camera.height}" for v in views})
    depth = {8: "8-bit", 16: "16-bit", 32: "float"}[capture.noise.bit_depth]
    lights = " + ".join(capture.rig_kinds) or "no lights"
    if capture.environment is not None:
        lights += f" + SH environment (order {capture.environment})"
    elif capture.ambient:
        lights += " + ambient"
    return (f"{len(views)} view{'s' if len(views) != 1 else ''} {', '.join(sizes)}, "
            f"{'sRGB' if capture.sensor.srgb else 'linear'} {depth}, rig: {lights}, "
            f"{sum(counts)} usable pixels")


def check_capture(path: Path) -> str:
    """Validate one capture folder as `fit` would read it; returns a one-line description.

    Raises:
        CaptureError: what is wrong, naming the file and field.
    """
    from lightfit.capture import CaptureError, read_capture, read_truth_if_present

    capture = read_capture(path)
    truth = read_truth_if_present(path)  # the same call as `fit`'s: the same verdict and message
    counts = usable_pixel_counts(capture)
    for view, count in zip(capture.views, counts, strict=True):
        if count == 0:
            raise CaptureError(f"{capture.root / view.file}: no usable pixels: the mesh covers none of the "
                               "image's unmasked, unsaturated pixels")
    description = describe(capture, counts)
    if truth is not None:
        if truth.rig.kinds != capture.rig_kinds:
            description += f"; truth.json has lights {', '.join(truth.rig.kinds)}"
        else:
            description += "; truth.json ok"
    return description


def run(args, console: Console) -> int:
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
