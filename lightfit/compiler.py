"""How lightfit's programs are compiled: one place for the XLA compiler options, and the ``jit`` that applies
them (a drop-in for ``jax.jit``, used by every jitted function of the package).

Why options at all: on XLA's CPU backend a fit is compile-bound. The engine program of a 64² one-light fit
takes ~20 s of XLA compilation on a 2-core CPU and ~0.1 s per run, and every new static structure (light
kinds, effects, free parameters, options, precision, pixel bucket) compiles its own. XLA:CPU's MLIR fusion
emitters spend much of that time generating and optimizing kernel IR, on two threads; its classic (LLVM IR)
emitters, ``xla_cpu_use_fusion_emitters=False``, compile the same program in less than half the CPU time
(38.3 -> 17.6 s on one core; 20-22 -> 14-17 s wall on two idle cores) with runs as fast
(`benchmarks/results/suite_time_cpu.md`, session 7). The option is a CPU codegen choice: other backends
ignore it.

The options are settled once, at the first call of a lightfit program (importing lightfit neither starts a
backend nor fixes anything before the user has configured JAX): a trivial program is compiled with them on the
default backend, and a jaxlib that does not know one of them gets none, i.e. plain ``jax.jit`` behaviour,
never an error. ``LIGHTFIT_XLA_OPTIONS`` chooses: ``default`` (the default), ``off`` (XLA's defaults), or
``fast-compile`` (`FAST_COMPILE_OPTIONS`, for every call whatever its size: LLVM's lowest optimization level
too, which cuts the CPU time of compiling the 64² engine program from ~9 to ~5.5 s and makes its runs 3-4x
slower, 18-21 -> 58-90 ms on a 2-core CPU; for work that compiles more than it runs, such as the test suite).
The persistent compilation cache and `lightfit.program_store` key a program on its options too, so a cached
program is never one compiled with other options.
"""

from __future__ import annotations

import functools
import inspect
import os
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from lightfit import program_store
from lightfit.cache import OFF_WORDS

OPTIONS_ENV = "LIGHTFIT_XLA_OPTIONS"
# The options lightfit's programs are compiled with (XLA DebugOptions fields, by name).
DEFAULT_OPTIONS: dict[str, Any] = {"xla_cpu_use_fusion_emitters": False}
# ``LIGHTFIT_XLA_OPTIONS=fast-compile``: the same, and no LLVM optimization of the generated kernels.
FAST_COMPILE_OPTIONS: dict[str, Any] = {**DEFAULT_OPTIONS, "xla_backend_optimization_level": 0}
_DEFAULT_WORDS = {"", "default", "on", "1", "true", "yes"}


def supported(options: dict[str, Any]) -> bool:
    """Whether this jaxlib compiles a program with ``options`` (tried on a trivial one, default backend)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=options).lower(np.float32(0)).compile()
    except (TypeError, ValueError, RuntimeError):  # jit without the argument, or "No such compile option"
        return False
    return True


@functools.cache
def compiler_options() -> dict[str, Any]:
    """The options every lightfit program is compiled with, as ``$LIGHTFIT_XLA_OPTIONS`` chooses:
    `DEFAULT_OPTIONS` (unset or ``default``) or `FAST_COMPILE_OPTIONS` (``fast-compile``) where this jaxlib
    supports them, else none (``{}``, also for ``off``). Settled once per process."""
    choice = os.environ.get(OPTIONS_ENV, "default").strip().lower()
    if choice in OFF_WORDS:
        return {}
    if choice in _DEFAULT_WORDS:
        wanted = DEFAULT_OPTIONS
    elif choice == "fast-compile":
        wanted = FAST_COMPILE_OPTIONS
    else:
        raise ValueError(f"${OPTIONS_ENV}: expected 'default', 'fast-compile' or 'off', got {choice!r}")
    return dict(wanted) if supported(wanted) else {}


try:  # whether no transformation is tracing: JAX accepts compiler options only on a top-level jit
    from jax._src.core import trace_state_clean as _trace_state_clean
except ImportError:  # pragma: no cover - a JAX without it: judge by the arguments
    _trace_state_clean = None


def _at_top_level(args, kwargs) -> bool:
    if _trace_state_clean is not None:
        return _trace_state_clean()
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves((args, kwargs)))


# A program with an array argument of at least this many elements is compiled with XLA's defaults instead of
# `DEFAULT_OPTIONS`: the fusion emitters' kernels run faster on large arrays, and there the run, not the
# compile, is what a user waits for. The engine program of a one-light fit, 2-core CPU, same process:
# 64² (5k residuals) 22 vs 24 ms per fit (XLA's defaults vs classic emitters), 128² 45 vs 50 ms, 256² (86k
# residuals) 94 vs 124 ms, 512² 224 vs 276 ms; compiling it takes ~1.6x the CPU time with the defaults
# (15.5-18.1 vs 8.8-10.4 CPU s at 64²). 2^16 elements: between 128² and 256² of pixels x channels.
LARGE_ARRAY = 1 << 16


def options_for(args, kwargs) -> dict[str, Any]:
    """The compiler options of a call with these arguments: `compiler_options`, or none (XLA's defaults)
    when one of its arrays has `LARGE_ARRAY` elements or more (except under ``fast-compile``, which asks
    for fast compilation whatever the size)."""
    options = compiler_options()
    if not options or options == FAST_COMPILE_OPTIONS:
        return options
    if any(getattr(leaf, "size", 0) >= LARGE_ARRAY for leaf in jax.tree_util.tree_leaves((args, kwargs))
           if hasattr(leaf, "shape")):
        return {}
    return options


class _LazyJit:
    """``jax.jit(fun, **kwargs)`` with the compiler options of each call (`options_for`), each variant made at
    its first use (call, ``lower``, ...; attributes such as ``lower`` are those of the `compiler_options`
    variant).

    Called under another transformation (inside a user's ``jax.jit``, ``grad`` or ``vmap``) it is the plain
    ``jax.jit(fun, **kwargs)``: JAX takes compiler options only on the outermost jit, and the outer program's
    compilation is the one that counts."""

    def __init__(self, fun: Callable, kwargs: dict[str, Any]):
        functools.update_wrapper(self, fun)
        self._fun, self._kwargs = fun, kwargs
        self._plain = jax.jit(fun, **kwargs)
        self._variants: dict[tuple, Any] = {(): self._plain}  # sorted option items -> jax.jit
        static = kwargs.get("static_argnames", ())
        self._static = frozenset((static,) if isinstance(static, str) else static)
        # Which calls `lightfit.program_store` may serve: keyword-addressable arguments, no other jit option.
        self._signature = inspect.signature(fun)
        self._storable = set(kwargs) <= {"static_argnames"} and all(
            p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) for p in self._signature.parameters.values())

    def _with(self, options: dict[str, Any]):
        key = tuple(sorted(options.items()))
        jitted = self._variants.get(key)
        if jitted is None:
            jitted = self._variants[key] = jax.jit(self._fun, **self._kwargs, compiler_options=options)
        return jitted

    def _compiled(self):
        return self._with(compiler_options())

    def __call__(self, *args, **kwargs):
        if not _at_top_level(args, kwargs):
            return self._plain(*args, **kwargs)
        options = options_for(args, kwargs)
        if self._storable and program_store.folder() is not None:
            # The program store's program of this call (traced once per key, ever), where it has one.
            bound = self._signature.bind(*args, **kwargs)
            bound.apply_defaults()
            static = tuple((k, v) for k, v in bound.arguments.items() if k in self._static)
            dynamic = {k: v for k, v in bound.arguments.items() if k not in self._static}
            out = program_store.run(self._fun, static, dynamic, options)
            if out is not program_store.NOT_STORED:
                return out
        return self._with(options)(*args, **kwargs)

    def _cache_size(self) -> int:
        """Programs compiled so far, over every variant."""
        return sum(jitted._cache_size() for jitted in self._variants.values())

    def clear_cache(self) -> None:
        for jitted in self._variants.values():
            jitted.clear_cache()

    def __getattr__(self, name: str):  # lower, trace, eval_shape, ...
        if name.startswith("__") or name in {"_fun", "_kwargs", "_variants", "_plain", "_static",
                                             "_signature", "_storable"}:
            raise AttributeError(name)
        return getattr(self._compiled(), name)


def jit(fun: Callable | None = None, **kwargs):
    """``jax.jit`` with lightfit's `compiler_options`: ``@jit``, ``@jit(static_argnames=...)`` or
    ``jit(fun, ...)``; the same keyword arguments as ``jax.jit``."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    return _LazyJit(fun, kwargs)
