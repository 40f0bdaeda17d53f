"""The ``lightfit`` command (also ``python -m lightfit``): fit, render, check and demo captures.

::

    lightfit fit DIR [DIR ...] [--out OUT] [--rig directional:1,point:1] [--solver lm|gn|dogleg|bfgs]
                 [--shared | --per-image] [--precision f32|f64] [--json] [--plots | --no-plots]
                 [--quiet] [--overwrite] [--debug] [--cache-dir DIR | --no-cache]
    lightfit render DIR [--out OUT] [--result RESULT_JSON | --truth | --initial] [--overwrite]
    lightfit check DIR [DIR ...]
    lightfit demo [--out OUT] [--size 96]
    lightfit --version

This package owns all file output, printing, progress display, exit codes and the one ``jax.config`` change
(``--precision f64`` turns on float64 for the duration of the command); the library stays quiet.

Modules: ``command`` (parser, `main`, `entrypoint`, exit codes), one module per subcommand (``fit``,
``render``, ``check``, ``demo``, ``version``), ``summary`` (fit's summary table), and the shared helpers
``console`` (output, progress, errors), ``common`` (argument types, common options, ``--precision``, output
folder checks) and ``output`` (result folders, written through `lightfit.capture.atomic`).
"""

from lightfit.cli.command import build_parser, entrypoint, main

__all__ = ["build_parser", "entrypoint", "main"]
