"""Shared test fixtures: small meshes, cameras, float64 on demand, a tolerance helper, hypothesis settings.

Keep it generic (anything one test module needs stays in that module). Fixtures that build objects are
factories, so a test table can ask for the sizes it needs::

    def test_x(icosphere, look_at, assert_close):
        mesh = icosphere(subdivisions=4, radius=0.8)
        camera = look_at((0, 0, 3), width=48, height=32)

The library never changes ``jax.config``; a test that needs float64 takes the ``x64`` fixture, which enables
it for that test only and restores it afterwards (arrays built inside the test are then float64).
"""

from __future__ import annotations

import functools
import os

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

# The lightfit command turns on JAX's persistent compilation cache by default; tests that run it in-process
# stay hermetic (no files under ~/.cache, no global JAX setting left behind). tests/test_engine.py checks
# the cache in subprocesses of its own.
os.environ["LIGHTFIT_CACHE_DIR"] = "off"
jax.config.update("jax_enable_compilation_cache", False)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program after each test module. Each module compiles its own fit structures; kept
    for the whole session, the suite's few hundred XLA CPU executables ended in a segmentation fault inside
    XLA's compiler near the end of the run (twice, in test_shading), with the process close to the kernel's
    memory-map limit (vm.max_map_count 65530)."""
    yield
    jax.clear_caches()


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
