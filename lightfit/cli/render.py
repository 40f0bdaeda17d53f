"""``lightfit render DIR``: the forward model on its own, one image per camera of a capture, in the
capture's bit depth and color space.

Which rig and material light it: ``--result FILE`` (a ``result.json`` written by ``lightfit fit``), or
``--truth`` (``truth.json``), or ``--initial`` (``scene.json``'s initial guesses); by default the truth
when the capture has one, else the initial guesses. The command says which it used.
"""

from __future__ import annotations

from pathlib import Path

from lightfit.cli.common import add_common_options, prepare_out
from lightfit.cli.console import EXIT_OK, Console, UsageError

DEFAULT_OUT = "lightfit-render"
FLOAT_SUFFIXES = (".exr", ".tif", ".tiff")


def add_parser(commands) -> None:
    """Register ``render`` on the subcommand set ``commands``."""
    render = commands.add_parser(
        "render", help="render a capture's cameras with a fitted, true or initial rig",
        description="Render every camera of a capture with the forward model and write one image per view, "
                    "in the capture's format (8/16-bit PNG, or float EXR/TIFF) and color space. Lit by "
                    "--result's fitted rig and material, or --truth, or --initial; by default truth.json "
                    "when the capture has one, else scene.json's initial guesses.")
    render.add_argument("dir", type=Path, metavar="SCENE_DIR", help="capture folder")
    render.add_argument("--out", "-o", type=Path, default=Path(DEFAULT_OUT),
                        help=f"folder for the images (default ./{DEFAULT_OUT})")
    which = render.add_mutually_exclusive_group()
    which.add_argument("--result", type=Path, default=None, metavar="RESULT_JSON",
                       help="render the rig and material of a result.json written by `lightfit fit`")
    which.add_argument("--truth", action="store_true", help="render truth.json's rig and material")
    which.add_argument("--initial", action="store_true",
                       help="render scene.json's initial guesses (rig.lights[i].init) and material")
    render.add_argument("--overwrite", action="store_true", help="replace existing images")
    add_common_options(render)
    render.set_defaults(run=run)


def lighting(capture, args):
    """``(rig, material, description)`` to render ``capture`` with, as chosen by ``args`` (see the module
    docstring).

    Raises:
        CaptureError: a missing or broken truth.json / result.json, or a missing initial guess.
    """
    from lightfit.capture import (
        SCENE_FILE,
        TRUTH_FILE,
        CaptureError,
        material_from_json,
        material_to_json,
        read_truth,
        rig_from_json,
    )
    from lightfit.capture.nodes import Node, load_json

    if args.result is not None:
        label = str(args.result)
        top = Node(load_json(args.result, label), "", label)
        rig = rig_from_json(top["rig"].obj(), file=label, path="rig")
        fitted = top["material"].obj() if top.has("material") else {}
        material = material_from_json({**material_to_json(capture.material), **fitted}, file=label,
                                      path="material")
        if rig.kinds != capture.rig_kinds:
            raise CaptureError(f"{label}: rig: the result has lights {rig.kinds}, the capture "
                               f"{capture.rig_kinds}")
        return rig, material, f"the fitted rig and material of {args.result}"
    has_truth = (capture.root / TRUTH_FILE).is_file()
    if args.truth or (has_truth and not args.initial):
        truth = read_truth(capture.root)
        return truth.rig, truth.material, f"{TRUTH_FILE}'s rig and material"
    if capture.initial_rig is None:
        missing = [i for i, spec in enumerate(capture.rig_spec) if spec.init is None]
        raise CaptureError(f"{capture.root / SCENE_FILE}: rig.lights[{missing[0]}].init: missing; rendering "
                           "the initial rig needs an initial guess for every light (or pass --result "
                           "result.json from `lightfit fit`)")
    return capture.initial_rig, capture.material, f"{SCENE_FILE}'s initial guesses"


def run(args, console: Console) -> int:
    import cv2
    import numpy as np

    from lightfit.capture import float_image_suffix, read_capture, write_image
    from lightfit.effects import Effects
    from lightfit.render import render_gbuffer

    out: Path = args.out
    prepare_out(out)
    capture = read_capture(args.dir)
    rig, material, which = lighting(capture, args)
    effects = Effects.of_lighting(rig, material, albedo=capture.albedo_source, shading=capture.shading,
                                  specular_model=capture.specular_model)
    bit_depth = capture.noise.bit_depth

    def suffix(view) -> str:  # the photo's own format where this OpenCV can write it
        own = Path(view.file).suffix.lower()
        if bit_depth != 32:
            return ".png"
        return own if own in FLOAT_SUFFIXES and cv2.haveImageWriter(f"x{own}") else float_image_suffix()

    targets = [out / f"{view.name}{suffix(view)}" for view in capture.views]
    existing = [t for t in targets if t.exists()]
    if existing and not args.overwrite:
        raise UsageError(f"{existing[0]}: exists; pass --overwrite to replace it")
    out.mkdir(parents=True, exist_ok=True)
    with console.progress(len(targets), "rendering") as progress:
        for view, target in zip(capture.views, targets, strict=True):
            progress.step(f"rendering {view.name}")
            image = np.asarray(render_gbuffer(capture.gbuffer(view), rig, material, capture.sensor, effects))
            write_image(target, image.astype(np.float32), bit_depth=bit_depth)
            progress.advance()
    console.out(f"rendered {len(targets)} view(s) of {args.dir} with {which} to {out}: "
                + ", ".join(t.name for t in targets))
    return EXIT_OK
