"""The ``data-synth`` command: write synthetic capture folders.

::

    data-synth make --scene torus --lights 2 --noise 0.01 --seed 3 --out DIR [--size 128] [--views 1]
                    [--bit-depth 8] [--linear] [--kinds directional,point] [--photometric-stereo N] ...
    data-synth suite --out DIR [--tier easy] [--only NAME] [--overwrite]
    data-synth suite --list

``--lights N`` without ``--kinds`` draws each light's kind at random (uniformly from directional, point and
area, from ``--seed``); the kinds are printed with the folder. ``--noise LEVEL`` is the read-noise sigma as
a fraction of full scale; the shot-noise gain is ``10 * LEVEL**2`` (shot noise equals read noise at 10% of
full scale). Bad arguments exit with status 2 and a one-line message; Ctrl-C exits with status 130 and one
line (a capture being written is not left behind).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from data_synth.rigs import LIGHT_KIND_CHOICES
from data_synth.scenes import SCENES


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage dump) that the entrypoint turns into exit status 2."""

    def error(self, message):
        raise _UsageError(message)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _nonnegative_float(text: str) -> float:
    value = float(text)
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return value


def _kinds(text: str) -> tuple[str, ...]:
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    for kind in kinds:
        if kind not in LIGHT_KIND_CHOICES:
            raise argparse.ArgumentTypeError(
                f"unknown light kind {kind!r}; expected {', '.join(LIGHT_KIND_CHOICES)}")
    if not kinds:
        raise argparse.ArgumentTypeError("expected a comma-separated list of light kinds")
    return kinds


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="data-synth", description="Write synthetic capture folders for lightfit.")
    commands = parser.add_subparsers(dest="command", parser_class=_Parser)

    make = commands.add_parser("make", help="write one synthetic capture folder")
    make.add_argument("--scene", required=True, choices=sorted(SCENES), metavar="SCENE",
                      help="one of: " + ", ".join(SCENES))
    make.add_argument("--out", required=True, type=Path, help="capture folder to create")
    make.add_argument("--lights", type=_positive_int, default=None,
                      help="number of random lights, 1-4 (default: random 1-4, or the number of --kinds); "
                           "without --kinds each light's kind is drawn at random (uniformly from "
                           "directional, point, area, by --seed) and printed")
    make.add_argument("--kinds", type=_kinds, default=None,
                      help="light kinds in order, e.g. directional,point (default: random, see --lights)")
    make.add_argument("--noise", type=_nonnegative_float, default=0.005,
                      help="read-noise sigma as a fraction of full scale; shot gain = 10 * noise^2 "
                           "(default 0.005)")
    make.add_argument("--seed", type=int, default=0)
    make.add_argument("--size", type=_positive_int, default=128, help="image width = height in pixels")
    make.add_argument("--views", type=_positive_int, default=1,
                      help="number of cameras on a ring (1: single view)")
    make.add_argument("--arc", type=float, default=360.0,
                      help="arc of the camera ring in degrees (default 360)")
    make.add_argument("--bit-depth", type=int, choices=(8, 16, 32), default=None,
                      help="8 or 16 (PNG) or 32 (float, needs --linear); default 8, or 32 with --linear")
    make.add_argument("--linear", action="store_true", help="linear files (default sRGB)")
    make.add_argument("--ambient", type=_nonnegative_float, default=None,
                      help="ambient relative to the main light (default random 0.02-0.12)")
    make.add_argument("--ks", type=_nonnegative_float, default=None,
                      help="specular coefficient (default random)")
    make.add_argument("--shininess", type=float, default=None,
                      help="Phong exponent (default log-uniform 1-1000)")
    make.add_argument("--exposure", type=float, default=1.0)
    make.add_argument("--peak", type=float, default=0.85, help="brightest pixel as a fraction of full scale")
    make.add_argument("--clip-fraction", type=float, default=None,
                      help="instead of --peak: clip this fraction of the object's pixels")
    make.add_argument("--shading", choices=("pixel", "vertex"), default="pixel")
    make.add_argument("--specular-model", choices=("phong", "blinn"), default="phong")
    make.add_argument("--masks", action="store_true", help="also write coverage masks")
    make.add_argument("--no-shadows", dest="shadows", action="store_false", default=None,
                      help="render without cast shadows (default: with them for a non-convex scene or "
                           "several objects)")
    make.add_argument("--transforms", action="store_true", help="cameras in a NeRF-style transforms.json")
    make.add_argument("--photometric-stereo", type=_positive_int, default=None, metavar="N",
                      help="N folders OUT/light_00.. with one fixed camera and one directional light each")
    make.add_argument("--environment", type=int, choices=(0, 1, 2), default=None, metavar="ORDER",
                      help="also light the object by an SH environment of this order (0, 1, 2): a seeded "
                           "procedural sky unless --environment-image is given; replaces the ambient")
    make.add_argument("--environment-image", type=Path, default=None, metavar="PATH",
                      help="lat-long HDR panorama (float EXR/TIFF; row 0 up, center toward -z) projected "
                           "onto SH of --environment's order (default 2)")
    make.add_argument("--environment-strength", type=_nonnegative_float, default=0.5,
                      help="the environment's mean irradiance relative to a strength-1 light (default 0.5)")
    make.add_argument("--overwrite", action="store_true", help="replace an existing capture folder")

    suite = commands.add_parser("suite", help="write the fixed, named suite of captures")
    suite.add_argument("--out", type=Path, default=None, help="folder to write the captures into")
    suite.add_argument("--tier", action="append", choices=("easy", "realistic", "hard"), default=None,
                       help="only this tier (repeatable)")
    suite.add_argument("--only", action="append", default=None, metavar="NAME",
                       help="only this capture (repeatable)")
    suite.add_argument("--list", action="store_true", help="list the suite and exit")
    suite.add_argument("--overwrite", action="store_true", help="replace existing capture folders")
    return parser


def _make_spec(args):
    from data_synth.suite import CaptureSpec

    bit_depth = args.bit_depth if args.bit_depth is not None else (32 if args.linear else 8)
    if bit_depth == 32 and not args.linear:
        raise _UsageError("--bit-depth 32 (float images) needs --linear")
    if args.kinds is not None and args.lights is not None and args.lights != len(args.kinds):
        raise _UsageError(f"--lights {args.lights} but --kinds lists {len(args.kinds)} lights")
    if args.lights is not None and args.lights > 4:
        raise _UsageError(f"--lights must be 1 to 4, got {args.lights}")
    if args.shininess is not None and not args.shininess > 0:
        raise _UsageError(f"--shininess must be > 0, got {args.shininess}")
    if not args.exposure > 0:
        raise _UsageError(f"--exposure must be > 0, got {args.exposure}")
    if args.clip_fraction is not None and not 0 < args.clip_fraction < 1:
        raise _UsageError(f"--clip-fraction must be in (0, 1), got {args.clip_fraction}")
    if not 0 < args.peak:
        raise _UsageError(f"--peak must be > 0, got {args.peak}")
    if args.size < 8:
        raise _UsageError(f"--size must be at least 8, got {args.size}")
    return CaptureSpec(
        name=args.out.name or "capture", scene=args.scene, tier="custom", n_lights=args.lights,
        kinds=args.kinds,
        ambient=args.ambient, ks=args.ks, shininess=args.shininess, views=args.views, arc_degrees=args.arc,
        size=args.size, noise=args.noise, bit_depth=bit_depth, srgb=not args.linear, exposure=args.exposure,
        peak=None if args.clip_fraction is not None else args.peak, clip_fraction=args.clip_fraction,
        shading=args.shading, specular_model=args.specular_model, seed=args.seed, masks=args.masks,
        cameras_format="transforms" if args.transforms else "scene", shadows=args.shadows,
        environment=(2 if args.environment is None and args.environment_image is not None
                     else args.environment),
        environment_image=None if args.environment_image is None else str(args.environment_image),
        environment_strength=args.environment_strength)


def _describe(folder: Path) -> str:
    from lightfit.capture import read_truth

    truth = read_truth(folder)
    kinds = ", ".join(truth.rig.kinds) or "ambient only"
    return (f"{folder}: {truth.scene}, lights: {kinds}, shininess {float(truth.material.shininess):.3g}, "
            f"clipped {100 * truth.extra.get('clipped_fraction', 0.0):.1f}%")


def _run_make(args) -> int:
    from data_synth.suite import write_photometric_stereo, write_spec

    spec = _make_spec(args)
    if args.photometric_stereo:
        folders = write_photometric_stereo(spec, args.photometric_stereo, args.out, overwrite=args.overwrite)
    else:
        folders = [write_spec(spec, args.out, overwrite=args.overwrite)]
    for folder in folders:
        print(_describe(folder))
    return 0


def _run_suite(args) -> int:
    from data_synth.suite import select, write_suite

    specs = select(args.tier, args.only)
    if args.list:
        for spec in specs:
            print(f"{spec.name:28s} {spec.tier:10s} {spec.scene:16s} {spec.description}")
        return 0
    if args.out is None:
        raise _UsageError("suite: --out is required (or pass --list)")
    start = time.perf_counter()

    def progress(spec, folder):
        print(f"[{time.perf_counter() - start:6.1f}s] {spec.tier:10s} {folder}")

    write_suite(args.out, tiers=args.tier, names=args.only, overwrite=args.overwrite, progress=progress)
    print(f"wrote {len(specs)} captures to {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the command; returns the exit status (2 for bad arguments or inputs, 1 for other failures)."""
    try:
        args = build_parser().parse_args(argv)
        if args.command is None:
            raise _UsageError("expected a command: make or suite (see data-synth --help)")
        return _run_make(args) if args.command == "make" else _run_suite(args)
    except _UsageError as error:
        print(f"data-synth: error: {error}", file=sys.stderr)
        return 2
    except ValueError as error:  # CaptureError and bad values: the message says what is wrong
        print(f"data-synth: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("data-synth: error: interrupted (no partial capture folder was left behind)", file=sys.stderr)
        return 130
    except OSError as error:
        print(f"data-synth: error: {error}", file=sys.stderr)
        return 1


def entrypoint() -> None:
    """Console-script entry point (``[project.scripts] data-synth``)."""
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
