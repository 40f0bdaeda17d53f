"""JAX's persistent compilation cache, for the command line and for long-lived user code.

A fit compiles one program per static structure (`lightfit.engine`); with the persistent cache a fresh
process loads it from disk instead of compiling it again (tens of seconds on a 2-core CPU). The library never
turns it on by itself (it changes global JAX configuration); the ``lightfit`` command does, by default, in
a user cache folder:

* ``$LIGHTFIT_CACHE_DIR`` if set (``off``, ``none``, ``0`` or empty turn the cache off), else
* ``$XDG_CACHE_HOME/lightfit/jax``, else ``~/.cache/lightfit/jax``;
* ``lightfit ... --cache-dir DIR`` moves it and ``--no-cache`` turns it off for one command.

Entries are keyed by JAX on the program, the JAX/XLA version and the device, so a stale entry is never used;
deleting the folder is always safe. Beside the executables, the folder's ``programs/`` keeps the traced
programs themselves (`lightfit.program_store`), so that a fresh process skips tracing too.
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "LIGHTFIT_CACHE_DIR"
PROGRAMS = "programs"  # the subfolder of traced programs
# The words that turn a lightfit environment switch off (this module's, `lightfit.compiler`'s and
# `lightfit.program_store`'s); for ``$LIGHTFIT_CACHE_DIR`` an empty value too.
OFF_WORDS = frozenset({"off", "none", "0", "false", "no"})
_OFF = OFF_WORDS | {""}
# Every program is kept: a fit's many small ones (rasterizer, compaction, eager ops) add up to seconds.
_MIN_COMPILE_SECONDS = 0.0


def default_cache_dir() -> Path | None:
    """Where the command keeps compiled programs, or ``None`` when ``$LIGHTFIT_CACHE_DIR`` turns it off."""
    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lightfit" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None) -> Path | None:
    """Use ``path`` as JAX's persistent compilation cache (created if missing); ``None`` leaves it off.

    Call it before the first compilation of the process: JAX opens the cache once. It also turns on
    lightfit's store of traced programs in the folder's ``programs/`` (`lightfit.program_store`). Returns
    the folder used, or ``None`` (off, or the folder cannot be created: then fits simply compile as usual).
    """
    if path is None:
        return None
    import jax

    from lightfit import program_store

    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", _MIN_COMPILE_SECONDS)
    program_store.use(folder / PROGRAMS)
    return folder
