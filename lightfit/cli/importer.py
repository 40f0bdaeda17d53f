"""``lightfit import diligent DIR --out CAPTURE``: convert another layout into a lightfit capture folder.

``diligent``: a DiLiGenT photometric-stereo object folder (`lightfit.capture.diligent`: normals and lights
converted once from DiLiGenT's frame, x right, y up, z toward the camera, to lightfit's OpenCV frame, x right,
y down, z forward: ``v = diag(1, -1, -1) v_diligent``).
"""

from __future__ import annotations

from pathlib import Path

from lightfit.cli.common import add_common_options
from lightfit.cli.console import EXIT_OK, Console

FORMATS = ("diligent",)


def add_parser(commands) -> None:
    """Register ``import`` on the subcommand set ``commands``."""
    command = commands.add_parser("import", help="convert another layout (DiLiGenT) into a capture folder",
                                  description="Read a folder in another layout and write a lightfit "
                                              "capture folder (scene.json, images, geometry, truth.json).")
    command.add_argument("format", choices=FORMATS, help="the source layout")
    command.add_argument("source", type=Path, metavar="DIR", help="the source folder")
    command.add_argument("--out", type=Path, required=True, metavar="CAPTURE", help="capture folder to write")
    command.add_argument("--overwrite", action="store_true", help="replace an existing capture folder")
    add_common_options(command, precision=False)
    command.set_defaults(run=run)


def run(args, console: Console) -> int:
    from lightfit.capture.diligent import import_diligent

    path = import_diligent(args.source, args.out, overwrite=args.overwrite)
    console.out(f"imported {args.source} ({args.format}) to {path}")
    return EXIT_OK
