"""Shared test fixtures: small meshes, cameras, float64 on demand, a tolerance helper, hypothesis settings.

Keep it generic (anything one test module needs stays in that module). Fixtures that build objects are
factories, so a test table can ask for the sizes it needs::

    def test_x(icosphere, look_at, assert_close):
        mesh = icosphere(subdivisions=4, radius=0.8)
        camera = look_at((0, 0, 3), width=48, height=32)

The library never changes ``jax.config``; a test that needs float64 takes the ``x64`` fixture, which enables
it for that test only and restores it afterwards (arrays built inside the test are then float64).

Writing fast tests
------------------
Most of the suite's time is XLA compilation: tracing, lowering and compiling one program per distinct static
structure (image size bucket, light kinds and counts, effects, solver options, dtype), tens of seconds each
for a whole fit on a 2-core CPU, while running one takes milliseconds. So:

* reuse structures: fit the same scene structure (pixel bucket, light kinds and their static attributes such
  as an area light's sample grid, free parameters, options) in the tests of a module, build problems once in
  a module-scoped fixture, and vary *values* (directions, intensities, noise levels and encodings, seeds),
  not shapes. Most of the suite's fits are in the smallest pixel bucket (`lightfit.problem.pixel_bucket`: at
  most 1024 pixels, e.g. a unit sphere at 40^2 seen from 3 units with a 45 deg field of view, or three views
  of 24^2), so a new fit there with the default options usually loads its program from the persistent cache
  instead of compiling it; a claim about precision is then stated in reported standard errors;
* a new `FitOptions` field value, dtype, light count or `Effects` is a new program: parametrize over the
  values a claim needs, not over every combination (the full sweep goes to tests/slow, marked ``slow``,
  with a CI-tier sibling that checks the same property on fewer cases);
* a subprocess compiles everything again (a minimum of ~20 s per fit): only where the claim is about a
  process (exit status, the command line, device count, the on-disk cache);
* the end of the run prints each module's compile time (``XLA compilation by module``): check yours.

The default run (README, CI) spreads modules over worker processes (pytest-xdist, ``--dist loadfile``: a
module stays in one process, so its tests share compiled programs) and keeps JAX's persistent compilation
cache in a temporary folder shared by the workers for that run only (``LIGHTFIT_TEST_JAX_CACHE`` names
another folder, e.g. to keep it between local runs, or ``off``): a program compiled by one module or worker
is loaded, not compiled, by the next. Tracing and lowering still happen in every process.
"""

from __future__ import annotations

import atexit
import functools
import os
import resource
import shutil
import tempfile
import threading

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, settings

import lightfit as lf

# Hypothesis: reproducible (derandomized), bounded, no per-example deadline (the first example compiles).
settings.register_profile(
    "lightfit",
    derandomize=True,
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
settings.load_profile("lightfit")

# ------------------------------------------------------------------------------- compilation cache

# JAX's persistent compilation cache, for this test run only: a temporary folder made by the first process
# (the xdist controller, or the only process) and inherited by xdist's workers through the environment, so
# a program compiled by one worker or module is loaded from disk by the others (and by the next module after
# `_release_compiled_programs`). Removed at the end by the process that made it. ``LIGHTFIT_TEST_JAX_CACHE``
# set beforehand names another folder (kept), or ``off``. Entries are keyed by JAX on the program, the
# JAX/XLA version and the flags, so a hit is the same executable a compilation would give. It must be
# configured before the first compilation of the process (JAX decides once whether to use it), so here, at
# import. The lightfit command's own cache setting (`lightfit.cache`) stays off: in-process CLI tests leave
# no global JAX setting behind and write nothing under ~/.cache; tests/test_cli.py checks the command's
# cache in subprocesses with folders of their own.
CACHE_ENV = "LIGHTFIT_TEST_JAX_CACHE"
os.environ["LIGHTFIT_CACHE_DIR"] = "off"

# The suite compiles far more than it runs (each program runs a few times), so its programs, in-process and
# in the command's subprocesses, are compiled with ``LIGHTFIT_XLA_OPTIONS=fast-compile`` (`lightfit.compiler`:
# no LLVM optimization of the kernels; same programs, ~40% less compile time, a third less suite time on
# 2 cores). Set it beforehand to test another choice; tests/test_compiler.py checks that the shipped default
# options give the same fit.
os.environ.setdefault("LIGHTFIT_XLA_OPTIONS", "fast-compile")
if CACHE_ENV not in os.environ:
    _made_cache = tempfile.mkdtemp(prefix="lightfit-test-jax-cache-")
    os.environ[CACHE_ENV] = _made_cache
    atexit.register(shutil.rmtree, _made_cache, ignore_errors=True)
if os.environ[CACHE_ENV].strip().lower() in {"", "off", "0", "none", "no", "false"}:
    jax.config.update("jax_enable_compilation_cache", False)
else:
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", os.environ[CACHE_ENV])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # the many small programs add up
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program after each test module. Each module compiles its own fit structures; kept
    for the whole session, the suite's few hundred XLA CPU executables ended in a segmentation fault inside
    XLA's compiler near the end of the run (twice, in test_shading), with the process close to the kernel's
    memory-map limit (vm.max_map_count 65530). With the persistent cache, a later module that needs one of
    them again loads it from disk instead of compiling it."""
    yield
    jax.clear_caches()


# ---------------------------------------------------------------------------- compile-time accounting

# Seconds of tracing (outermost traces only: nested jits are inside their caller's), lowering and XLA
# compilation, the number of programs compiled and of persistent-cache hits, per test (setup included, so a
# module-scoped fixture's programs count for the first test that uses it). Reported at the end of the run
# per module (`pytest_terminal_summary`); under xdist each worker attaches its numbers to the test's report
# and the controller adds them up.
_TRACE, _LOWER, _COMPILE = ("/jax/core/compile/jaxpr_trace_duration",
                            "/jax/core/compile/jaxpr_to_mlir_module_duration",
                            "/jax/core/compile/backend_compile_duration")
_HITS = "/jax/compilation_cache/cache_hits"
_counts = {"trace_s": 0.0, "lower_s": 0.0, "compile_s": 0.0, "programs": 0, "cache_hits": 0}
_trace_depth = threading.local()


def _on_scalar(event, value, **kwargs):
    if event == _TRACE:
        _trace_depth.value = getattr(_trace_depth, "value", 0) + 1


def _on_duration(event, duration, **kwargs):
    if event == _TRACE:
        _trace_depth.value = getattr(_trace_depth, "value", 1) - 1
        if _trace_depth.value == 0:
            _counts["trace_s"] += duration
    elif event == _LOWER:
        _counts["lower_s"] += duration
    elif event == _COMPILE:
        _counts["compile_s"] += duration
        _counts["programs"] += 1


def _on_event(event, **kwargs):
    if event == _HITS:
        _counts["cache_hits"] += 1


jax.monitoring.register_scalar_listener(_on_scalar)
jax.monitoring.register_event_duration_secs_listener(_on_duration)
jax.monitoring.register_event_listener(_on_event)


def _cpu_seconds() -> float:
    """CPU seconds of this process (all threads) and of its finished subprocesses (user + system)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    item._jax_counts_before = dict(_counts)
    item._jax_cpu_before = _cpu_seconds()
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if call.when == "teardown" and hasattr(item, "_jax_counts_before"):
        spent = {key: _counts[key] - item._jax_counts_before[key] for key in _counts}
        spent["cpu_s"] = _cpu_seconds() - item._jax_cpu_before
        report.user_properties.append(("jax_compile", spent))


_by_module: dict[str, dict[str, float]] = {}


def pytest_runtest_logreport(report):
    for name, spent in report.user_properties:
        if name == "jax_compile" and report.when == "teardown":
            module = _by_module.setdefault(report.nodeid.split("::")[0], {"tests": 0})
            module["tests"] += 1
            for key, value in spent.items():
                module[key] = module.get(key, 0) + value


def pytest_terminal_summary(terminalreporter):
    if not _by_module:
        return
    rows = sorted(_by_module.items(), key=lambda row: -row[1].get("cpu_s", 0.0))
    total = {key: sum(row.get(key, 0) for _, row in rows) for key in ("tests", "cpu_s", "trace_s", "lower_s",
                                                                       "compile_s", "programs", "cache_hits")}
    write = terminalreporter.write_line
    terminalreporter.section("XLA compilation by module (CPU s of the test processes; trace/lower/compile: "
                             "wall s; hits: programs loaded from the persistent cache)")
    write(f"{'module':<40} {'tests':>5} {'cpu_s':>8} {'trace_s':>8} {'lower_s':>8} {'compile_s':>9} "
          f"{'programs':>8} {'hits':>5}")
    for name, row in [*rows, ("total", total)]:
        get = row.get
        write(f"{name:<40} {get('tests', 0):>5} {get('cpu_s', 0):>8.1f} {get('trace_s', 0):>8.1f} "
              f"{get('lower_s', 0):>8.1f} {get('compile_s', 0):>9.1f} {get('programs', 0):>8} "
              f"{get('cache_hits', 0):>5}")


# ------------------------------------------------------------------------------------------- precision


@pytest.fixture
def x64():
    """Enable float64 for the duration of one test (``jax.enable_x64`` context), then restore the setting."""
    with jax.enable_x64(True):
        yield


# ---------------------------------------------------------------------------------------------- meshes


@functools.lru_cache(maxsize=16)
def _icosphere_arrays(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices, dtype=np.float64), np.asarray(sphere.faces, dtype=np.int64)


def make_icosphere(
    subdivisions: int = 4, radius: float = 1.0, center=(0.0, 0.0, 0.0), vertex_colors=None
) -> lf.Mesh:
    """A trimesh icosphere (``20 * 4**subdivisions`` faces) as a `lightfit.Mesh`; exact unit normals."""
    unit, faces = _icosphere_arrays(subdivisions)
    vertices = radius * unit + np.asarray(center, dtype=np.float64)
    return lf.Mesh.from_arrays(vertices, faces, vertex_normals=unit, vertex_colors=vertex_colors)


def make_quad(corners, **kwargs) -> lf.Mesh:
    """Two triangles over four ``corners`` ``(4, 3)`` given counter-clockwise seen from the front side."""
    corners = np.asarray(corners, dtype=np.float64)
    return lf.Mesh.from_arrays(corners, np.array([[0, 1, 2], [0, 2, 3]]), **kwargs)


@pytest.fixture(scope="session")
def icosphere():
    """Factory: ``icosphere(subdivisions=4, radius=1.0, center=(0, 0, 0), vertex_colors=None) -> Mesh``."""
    return make_icosphere


@pytest.fixture(scope="session")
def quad():
    """Factory: ``quad(corners (4, 3), **Mesh.from_arrays kwargs) -> Mesh`` (two CCW triangles)."""
    return make_quad


# --------------------------------------------------------------------------------------------- cameras


@pytest.fixture(scope="session")
def look_at():
    """Factory: `lightfit.Camera.look_at` with small defaults: 48 x 40 px, 40 degree vertical view angle."""

    def make(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), *, width=48, height=40, fov_y_degrees=40.0):
        return lf.Camera.look_at(eye, target, up, width=width, height=height, fov_y_degrees=fov_y_degrees)

    return make


# ------------------------------------------------------------------------------------------ tolerances


def assert_close(actual, expected, *, rtol: float, atol: float, where=None, what: str = "value"):
    """``|actual - expected| <= atol + rtol * |expected|`` elementwise (on ``where`` only, if given), with a
    message naming the worst element. Tolerances are required: every comparison states its own."""
    actual = np.asarray(actual, dtype=np.float64)
    expected = np.asarray(expected, dtype=np.float64)
    actual, expected = np.broadcast_arrays(actual, expected)
    if where is not None:
        where = np.broadcast_to(
            np.asarray(where, dtype=bool).reshape(np.shape(where) + (1,) * (actual.ndim - np.ndim(where))),
            actual.shape,
        )
        actual, expected = actual[where], expected[where]
    assert actual.size > 0, f"{what}: nothing to compare"
    assert np.all(np.isfinite(actual)), f"{what}: {np.count_nonzero(~np.isfinite(actual))} non-finite values"
    error = np.abs(actual - expected)
    excess = error - (atol + rtol * np.abs(expected))
    worst = int(np.argmax(excess))
    assert excess.flat[worst] <= 0, (
        f"{what}: {np.count_nonzero(excess > 0)}/{excess.size} elements out of tolerance (rtol={rtol}, "
        f"atol={atol}); worst: actual {actual.flat[worst]:.9g} vs expected {expected.flat[worst]:.9g} "
        f"(|error| {error.flat[worst]:.3g}); max |error| {error.max():.3g}"
    )


@pytest.fixture(name="assert_close", scope="session")
def assert_close_fixture():
    """The `assert_close` helper: ``assert_close(actual, expected, rtol=..., atol=..., where=mask)``."""
    return assert_close


def all_finite(tree) -> bool:
    """True when every floating-point leaf of a pytree is finite."""
    return all(
        bool(np.all(np.isfinite(np.asarray(leaf))))
        for leaf in jax.tree_util.tree_leaves(tree)
        if np.issubdtype(np.asarray(leaf).dtype, np.floating)
    )


@pytest.fixture(name="all_finite", scope="session")
def all_finite_fixture():
    """The `all_finite` helper: ``all_finite(pytree) -> bool`` over its floating-point leaves."""
    return all_finite
