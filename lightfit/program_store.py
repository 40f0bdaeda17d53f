"""Traced programs kept on disk, so that a fresh process skips tracing as well as compiling.

JAX's persistent compilation cache (`lightfit.cache`) stores compiled executables, but a fresh process still
traces every program in Python and lowers it to StableHLO before it can look one up: for a fit's engine
program that is ~3-6 s on a 2-core CPU, most of a warm first fit. The store keeps the lowered program
itself (``jax.export``, serialized) next to the compilation cache; a later process with the same program
key deserializes it in milliseconds, and its compilation is a hit of the persistent cache.

A stored program is keyed on everything its tracing depends on: the function (module and name), its static
arguments, the structure, shapes and dtypes of its array arguments, the source of its package (every
``.py`` file), the versions of JAX, jaxlib, equinox, optimistix and lineax, the backend and device kind,
lightfit's compiler options and the JAX settings that change a trace (x64, matmul precision, promotion
rules). A key that cannot be formed (a static argument that does not pickle) or a program that cannot be
exported (a host callback, an effect) is simply traced as usual; a stored file that cannot be read is
replaced. Deleting the folder is always safe.

The store is on only where it was turned on (`use`; `lightfit.cache.enable_compilation_cache` does it,
beside JAX's cache, unless ``$LIGHTFIT_PROGRAM_STORE`` is ``off``): a library user or a test that patches
lightfit's functions in its process never gets a program traced from other code.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import io
import logging
import os
import pickle
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any, Callable

import jax

from lightfit.cache import OFF_WORDS

_log = logging.getLogger(__name__)
STORE_ENV = "LIGHTFIT_PROGRAM_STORE"  # "off" keeps the store off (the compilation cache stays on)
_FORMAT = 1  # of a stored file; part of the key
_SUFFIX = ".program"
_folder: Path | None = None
_memo: dict = {}  # (function, folder, static, input structure, specs) -> StoredProgram or None, this process


def use(folder: str | os.PathLike | None) -> Path | None:
    """Keep traced programs in ``folder`` (created if missing) from now on; ``None`` turns the store off.
    Returns the folder used, or ``None`` (off, the folder cannot be created, or no ``flatbuffers``, which
    ``jax.export`` serializes with: then every program is traced as usual)."""
    global _folder
    _memo.clear()
    if folder is None or importlib.util.find_spec("flatbuffers") is None \
            or os.environ.get(STORE_ENV, "on").strip().lower() in OFF_WORDS:
        _folder = None
        return None
    path = Path(folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        _folder = None
        return None
    _folder = path
    return path


def folder() -> Path | None:
    """The folder in use, or ``None`` when the store is off."""
    return _folder


# ------------------------------------------------------------------------------------------ pickling

@functools.cache
def _module_sentinels() -> tuple:
    """Objects a pytree definition holds by identity: equinox marks a module without wrapper fields by one
    sentinel object, and its unflatten compares with ``is``, so a pickled copy of a definition must get the
    same object back. Found through a module's own flattening (public API), not equinox's internals."""
    import equinox as eqx

    class _Probe(eqx.Module):
        value: Any

    _, aux = jax.tree_util.tree_structure(_Probe(0.0)).node_data()
    return tuple(item for item in aux if item is not None and type(item).__name__ == "_Missing")


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        for index, sentinel in enumerate(_module_sentinels()):
            if obj is sentinel:
                return ("sentinel", index)
        return None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        kind, index = pid
        if kind != "sentinel":
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")
        return _module_sentinels()[index]


def _dumps(obj) -> bytes:
    buffer = io.BytesIO()
    _Pickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buffer.getvalue()


def _loads(data: bytes):
    return _Unpickler(io.BytesIO(data)).load()


# ------------------------------------------------------------------------------------------ the key

@functools.cache
def _source_digest(package: str) -> str:
    """SHA-256 of every ``.py`` file of ``package`` (its path and contents), in path order."""
    module = sys.modules.get(package)
    files = getattr(module, "__file__", None)
    digest = hashlib.sha256()
    if files is None:
        return "unknown"
    root = Path(files).parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "absent"


@functools.cache
def _environment(package: str, options_key: str) -> tuple:
    device = jax.devices()[0]
    settings = tuple((name, str(getattr(jax.config, name, None))) for name in (
        "jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
        "jax_numpy_dtype_promotion", "jax_default_prng_impl", "jax_threefry_partitionable"))
    return (_FORMAT, package, _source_digest(package), _source_digest("lightfit"),
            tuple(_version(name) for name in ("jax", "jaxlib", "equinox", "optimistix", "lineax")),
            platform.python_version(), jax.default_backend(), device.device_kind, options_key, settings)


def _spec(leaf) -> jax.ShapeDtypeStruct:
    aval = jax.typeof(leaf)
    return jax.ShapeDtypeStruct(aval.shape, aval.dtype, weak_type=aval.weak_type)


# ------------------------------------------------------------------------------------------ programs

class StoredProgram:
    """A program read from (or just written to) the store: its jitted call on the flat array arguments and
    the pytree definition of its output."""

    def __init__(self, exported, out_tree, name: str, compiler_options: dict):
        def run(*leaves):
            return exported.call(*leaves)

        # The name JAX's trace and compile events and profiles report: the function's, marked as stored.
        run.__name__ = run.__qualname__ = f"stored_{name}"
        self._jitted = jax.jit(run, compiler_options=compiler_options) if compiler_options else jax.jit(run)
        self._out_tree = out_tree

    def __call__(self, leaves):
        return jax.tree_util.tree_unflatten(self._out_tree, self._jitted(*leaves))


NOT_STORED = object()  # `run`'s answer for a call the store does not serve


def run(fun: Callable, static: tuple, dynamic: dict, compiler_options: dict):
    """``fun(**dynamic, **dict(static))`` by its stored program (read from the store, or traced, exported
    and written now), for ``static`` (name, value) pairs and ``dynamic`` arguments (name -> pytree of
    arrays); `NOT_STORED` when the store is off or cannot serve this call (the caller then jits as usual)."""
    store = _folder
    if store is None:
        return NOT_STORED
    leaves, in_tree = jax.tree_util.tree_flatten(dynamic)
    try:
        specs = tuple(_spec(leaf) for leaf in leaves)
        memo_key = (fun, store, static, in_tree, specs)
        program = _memo[memo_key]
    except KeyError:
        _memo[memo_key] = program = _program(fun, static, in_tree, specs, store, compiler_options)
    except Exception as error:  # noqa: BLE001 - a leaf that is no array, an unhashable static argument
        _log.debug("program store: not stored %s: %s", fun.__qualname__, error)
        return NOT_STORED
    if program is None:
        return NOT_STORED
    try:
        return program(leaves)
    except Exception as error:  # noqa: BLE001 - e.g. arrays on a device it was not exported for: trace as usual
        _log.debug("program store: %s failed, traced instead: %s", fun.__qualname__, error)
        _memo[memo_key] = None
        return NOT_STORED


def _program(fun: Callable, static: tuple, in_tree, specs: tuple, store: Path,
             compiler_options: dict) -> StoredProgram | None:
    try:
        package = fun.__module__.split(".")[0]
        key = _dumps((fun.__module__, fun.__qualname__, static, in_tree,
                      tuple((s.shape, str(s.dtype), s.weak_type) for s in specs),
                      _environment(package, repr(sorted(compiler_options.items())))))
    except Exception as error:  # noqa: BLE001 - a static argument that does not pickle: trace as usual
        _log.debug("program store: no key for %s: %s", fun.__qualname__, error)
        return None
    path = store / f"{fun.__qualname__}-{hashlib.sha256(key).hexdigest()[:40]}{_SUFFIX}"
    stored = _read(path, len(specs))
    if stored is None:
        stored = _export(fun, static, in_tree, specs)
        if stored is None:
            return None
        _write(path, *stored[1:])
    exported, out_tree = stored[:2]
    return StoredProgram(exported, out_tree, fun.__name__, compiler_options)


def _read(path: Path, num_inputs: int):
    try:
        data = _loads(path.read_bytes())
    except FileNotFoundError:
        return None
    except Exception as error:  # noqa: BLE001 - a truncated or foreign file: replaced by a fresh export
        _log.debug("program store: unreadable %s: %s", path, error)
        return None
    try:
        exported = jax.export.deserialize(data["exported"])
        out_tree = data["out_tree"]
        if len(exported.in_avals) != num_inputs or out_tree.num_leaves != len(exported.out_avals):
            raise ValueError("the stored program does not match the call")
        jax.tree_util.tree_unflatten(out_tree, [None] * out_tree.num_leaves)
    except Exception as error:  # noqa: BLE001 - as above
        _log.debug("program store: unusable %s: %s", path, error)
        return None
    return exported, out_tree


def _export(fun: Callable, static: tuple, in_tree, specs: tuple):
    """Trace ``fun`` once on the flat arguments (static ones closed over) and export the lowered program."""
    out_tree = []

    def flat(*leaves):
        arguments = jax.tree_util.tree_unflatten(in_tree, leaves)
        outputs, tree = jax.tree_util.tree_flatten(fun(**arguments, **dict(static)))
        out_tree.append(tree)
        return outputs

    flat.__name__ = flat.__qualname__ = fun.__name__
    try:
        exported = jax.export.export(jax.jit(flat))(*specs)
        serialized = exported.serialize()
    except Exception as error:  # noqa: BLE001 - a callback, an effect, no flatbuffers: trace as usual
        _log.debug("program store: %s not exported: %s", fun.__qualname__, error)
        return None
    return exported, out_tree[0], serialized


def _write(path: Path, out_tree, serialized: bytes) -> None:
    from lightfit.capture.atomic import write_bytes  # here: lightfit.capture imports the package itself

    try:
        write_bytes(path, _dumps({"exported": serialized, "out_tree": out_tree}))  # the umask's mode
    except (OSError, pickle.PicklingError, TypeError, AttributeError) as error:  # or no pickle
        _log.debug("program store: not written %s: %s", path, error)
