"""``lightfit demo``: synthesize a small sphere capture with data_synth, fit it, print the report and where
the capture and pictures are (a new temporary folder unless ``--out``; it is kept, and the command says
where, because it holds the pictures)."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from lightfit.cli.common import add_common_options, positive_int, prepare_out
from lightfit.cli.console import PROG, Console, UsageError
from lightfit.cli.fit import FitSettings, exit_code, fit_batch
from lightfit.cli.output import CONVERGENCE_FIGURE, FIT_FIGURE, REPORT_FILE, RESULT_FILE, occupied


def add_parser(commands) -> None:
    """Register ``demo`` on the subcommand set ``commands``."""
    demo = commands.add_parser("demo", help="synthesize a small capture, fit it and show the report",
                               description="Synthesize a sphere lit by one directional light and ambient "
                                           "(the bundled example's kind of scene) with data_synth, fit it, "
                                           "print the report and where the pictures are.")
    demo.add_argument("--out", "-o", type=Path, default=None,
                      help="folder for the capture and results (default: a new temporary folder, kept and "
                           "named in the output)")
    demo.add_argument("--size", type=positive_int, default=96, help="image width = height (default 96)")
    demo.add_argument("--seed", type=int, default=1, help="seed of the synthetic scene (default 1)")
    demo.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                      help="write the pictures (default: yes)")
    demo.add_argument("--overwrite", action="store_true", help="replace an existing demo in --out")
    add_common_options(demo)
    demo.set_defaults(run=run)


def demo_spec(size: int = 96, seed: int = 1):
    """The demo scene: a Phong sphere (ks 0.3, n 32) lit by one directional light 30 degrees off the view
    and a little ambient, sRGB 8-bit with shot + read noise (0.5% of full scale), like
    examples/sphere_1light."""
    from data_synth import CaptureSpec, LightPlacement

    return CaptureSpec("demo_sphere", "sphere", lights=(LightPlacement("directional", 30.0, 20.0),),
                       ambient=0.05, ks=0.3, shininess=32.0, noise=0.005, size=size, seed=seed,
                       description="lightfit demo: sphere, 1 directional + ambient")


def run(args, console: Console) -> int:
    from data_synth import write_spec

    if args.out is None:
        out = Path(tempfile.mkdtemp(prefix="lightfit-demo-"))
        console.out(f"demo folder: {out} (a new temporary folder; it is kept: delete it when done)")
    else:
        out = args.out
        prepare_out(out)
    spec = demo_spec(args.size, args.seed)
    capture_dir = out / spec.name
    results = out / "results"
    if occupied(capture_dir) and not args.overwrite:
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
    return exit_code(outcomes)
