"""The ``lightfit`` command line: the parser of every subcommand, `main` and the console-script entry point.

Exit status: 0 everything succeeded; 1 some fit did not converge or failed at run time (results of the
others are still written); 2 bad command line or bad input (a capture that cannot be read, an output that
exists without ``--overwrite`` or cannot be written), reported in one line naming the file and field,
without a traceback unless ``--debug``; 130 interrupted (Ctrl-C). In a batch the worst status wins (2 over 1
over 0) and every other capture is still processed.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from lightfit.cli import check, demo, fit, importer, render
from lightfit.cli.common import Parser, compilation_cache, precision
from lightfit.cli.console import EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPTED, PROG, Console, UsageError
from lightfit.cli.version import VersionAction

SUBCOMMANDS = (fit, render, check, demo, importer)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog=PROG, description="Inverse lighting: recover the lights that lit a known object "
                                           "from its photographs.")
    parser.add_argument("--version", action=VersionAction, help="print the version and exit")
    commands = parser.add_subparsers(dest="command", parser_class=Parser, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.add_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); returns the exit status (see the module
    docstring). Safe to call repeatedly in one process (tests do): the precision setting is restored."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    console = Console(debug=debug)
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exit_:  # --help, --version
            return int(exit_.code or 0) if not isinstance(exit_.code, str) else EXIT_INPUT
        if args.command is None:
            raise UsageError(f"expected a command: fit, render, check, demo or import (see {PROG} --help)")
        console = Console(quiet=args.quiet, debug=args.debug, json_lines=getattr(args, "json", False))
        compilation_cache(args)
        with precision(getattr(args, "precision", None)):
            return args.run(args, console)
    except UsageError as error:
        console.error(str(error), exc=error)
        return EXIT_INPUT
    except ValueError as error:  # CaptureError / InvalidSceneError: the message names the file and field
        console.error(str(error), exc=error)
        return EXIT_INPUT
    except KeyboardInterrupt as error:
        console.error("interrupted (no partial results were left behind)", exc=error)
        return EXIT_INTERRUPTED
    except OSError as error:
        console.error(f"{type(error).__name__}: {error}", exc=error)
        return EXIT_FAILED
    except Exception as error:  # noqa: BLE001 - the one place that turns a bug into a message
        console.error(f"{type(error).__name__}: {error} (run with --debug for the traceback)", exc=error)
        return EXIT_FAILED


def entrypoint() -> None:
    """Console-script entry point (``[project.scripts] lightfit``)."""
    sys.exit(main())
