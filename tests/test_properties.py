"""Property-based tests (hypothesis) over random scenes, rigs and parameters near the edges of their ranges.

* `test_forward_values_and_gradients_finite` (cheap, 150 examples): random surface points with random
  normals (some exactly zero) and a rig of one directional, one point and one area light, Phong with a
  linear sensor or Blinn-Phong with an sRGB one (all four pairings in the slow tier). Every parameter is
  drawn with its edges over-represented: directions exactly along or against a normal, zero vectors, lengths
  1e-3 to 1e3; point lights and area-light centers exactly on a surface point or 1e-4 to 1e3 away;
  attenuation coefficients 0 or 1e-3 to 10; area sides 0 to 1e3; zero normals; intensities 0 to 1e4;
  ``ka, kd, ks`` 0 to 1; shininess 1 to 1e4; exposure 1e-3 to 1e3. The pixel values and the gradient of
  their sum in every light and material parameter must be finite.
* `test_fit_finite` (expensive, 6 examples): a synthesized photo of the hard-case sphere (tests/
  test_hard_cases.py) with a random light at 0 to 180 degrees from the view, its strength relative to an
  ambient term, ``ks``, shininess, noise level and peak brightness (1% to 100% of full scale) near their
  edges, fitted by the default pipeline: it terminates with a status and nothing in the `FitResult` is NaN
  or infinite. It shares the catalogue's compiled programs.
* `test_rasterize_any_camera_finite` (30 examples): the hard-case sphere with zero-area triangles seen by a
  camera inside it, touching it, up to 100 radii away, looking at or past it, with a 1 to 170 degree field
  of view: a finite G-buffer, barycentrics in [0, 1] summing to 1, positive depth, unit (or zero) normals.
* `test_clipped_normal_mean` (100 examples): the residual's clipped-reading mean is finite with finite
  gradients everywhere, within ``[0, upper]``, increasing in the mean, and equal to a direct numerical
  integral of the truncated normal.

Examples are derandomized (the ``lightfit`` hypothesis profile in conftest.py), bounded and without a
deadline. ``tests/slow/test_properties_many.py`` reruns the first three with 2000, 200 and 500 examples.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from test_hard_cases import HardCase, build_mesh, directional, finite_leaves, fitted, in_precision, synthesize

import lightfit as lf
from lightfit.compiler import jit
from lightfit.numerics import clipped_normal_mean
from lightfit.result import STATUS_TEXT

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

FORWARD_EXAMPLES = 150
FIT_EXAMPLES = 6
RASTER_EXAMPLES = 30
N_POINTS = 16


# ---------------------------------------------------------------------------------------- strategies


def edge_float(low: float, high: float, *, log: bool = False):
    """Floats in ``[low, high]`` with both ends over-represented; log-uniform when ``log`` (``low > 0``)."""
    inner = (st.floats(np.log10(low), np.log10(high)).map(lambda x: float(10.0 ** x)) if log
             else st.floats(low, high, allow_nan=False))
    return st.one_of(st.just(low), st.just(high), inner)


def magnitude(low=1e-3, high=1e3):
    """A length: exactly 0, or log-uniform in ``[low, high]`` (ends included)."""
    return st.one_of(st.just(0.0), edge_float(low, high, log=True))


@st.composite
def unit_vectors(draw, normals):
    """A unit vector: random, or exactly along or against one of the surface ``normals``."""
    kind = draw(st.sampled_from(["random", "along", "against"]))
    if kind == "random":
        v = np.asarray(draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3)), np.float64)
        return v / np.linalg.norm(v) if np.linalg.norm(v) > 1e-6 else np.array([0.0, 0.0, 1.0])
    index = draw(st.integers(0, len(normals) - 1))
    return (1.0 if kind == "along" else -1.0) * normals[index]


@dataclasses.dataclass(frozen=True)
class Structure:
    specular_model: str
    srgb: bool


# Compiled structures (specular model, sRGB sensor): two cover all four code paths in CI; the slow tier runs
# all four combinations.
CI_STRUCTURES = (Structure("phong", False), Structure("blinn", True))
ALL_STRUCTURES = tuple(Structure(model, srgb) for model in ("phong", "blinn") for srgb in (False, True))


@st.composite
def forward_cases(draw, structures=CI_STRUCTURES):
    """A random surface, rig, material and sensor (see the module docstring)."""
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    position = rng.uniform(-1.0, 1.0, (N_POINTS, 3))
    normal = rng.normal(size=(N_POINTS, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    normal[rng.random(N_POINTS) < 0.15] = 0.0  # background / degenerate-normal points
    view = rng.normal(size=(N_POINTS, 3))
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    if draw(st.booleans()):
        view[0] = normal[0]  # looking straight down a normal
    albedo = rng.uniform(0.0, 1.0, (N_POINTS, 3))
    surface_normals = normal[np.linalg.norm(normal, axis=1) > 0]

    def rgb(low, high):
        return np.asarray(draw(st.tuples(*[edge_float(low, high)] * 3)))

    def placed():
        """A position exactly on a surface point, or 1e-4 to 1e3 away from one in some direction."""
        anchor = position[draw(st.integers(0, N_POINTS - 1))]
        return anchor + draw(magnitude(1e-4, 1e3)) * draw(unit_vectors(surface_normals))

    directional = lf.DirectionalLight(direction=draw(magnitude()) * draw(unit_vectors(surface_normals)),
                                      intensity=rgb(0.0, 1e4))
    # Each coefficient 0 or 1e-3 to 10 ((0, 0, 0) included: no light). Coefficients like 1e-38 are outside the
    # domain: 1e4 / 1e-38 is not a float32, whatever the shader does (the slow tier found it as inf * 0).
    attenuation = np.asarray(draw(st.tuples(*[magnitude(1e-3, 10.0)] * 3)))
    point = lf.PointLight(position=placed(), intensity=rgb(0.0, 1e4), attenuation=attenuation)
    area = lf.AreaLight(center=placed(), normal=draw(magnitude()) * draw(unit_vectors(surface_normals)),
                        size=np.asarray([draw(magnitude()), draw(magnitude())]), intensity=rgb(0.0, 1e4),
                        samples_per_side=2)
    rig = lf.LightRig([directional, point, area], lf.AmbientLight(rgb(0.0, 1e4)))
    material = lf.Material(ka=rgb(0.0, 1.0), kd=rgb(0.0, 1.0), ks=rgb(0.0, 1.0),
                           shininess=draw(edge_float(1.0, 1e4, log=True)))
    structure = draw(st.sampled_from(structures))
    exposure = draw(edge_float(1e-3, 1e3, log=True))
    surface = lf.Surface(*(jnp.asarray(x, jnp.float32) for x in (position, normal, albedo, view)))
    return surface, rig, material, exposure, structure


@jit(static_argnames=("structure",))
def _values_and_gradients(surface, rig, material, exposure, structure: Structure):
    effects = lf.Effects(light_kinds=("directional", "point", "area"), ambient=True, specular=True,
                         specular_model=structure.specular_model)

    def pixels(rig, material):
        return lf.Sensor(exposure, structure.srgb)(lf.shade_surface(surface, rig, material, effects))

    values = pixels(rig, material)
    return values, jax.grad(lambda r, m: jnp.sum(pixels(r, m)), argnums=(0, 1))(rig, material)


def check_forward(case):
    surface, rig, material, exposure, structure = case
    values, grads = _values_and_gradients(surface, rig, material, jnp.float32(exposure), structure)
    assert not finite_leaves(values), "pixel values"
    assert not finite_leaves(grads), f"gradients: {finite_leaves(grads)}"
    assert np.all((np.asarray(values) >= 0) & (np.asarray(values) <= 1))


@settings(max_examples=FORWARD_EXAMPLES)
@given(forward_cases())
def test_forward_values_and_gradients_finite(case):
    check_forward(case)


# ------------------------------------------------------------------------------------------------- fits


@st.composite
def fit_cases(draw):
    """A hard-case row (one directional light, specular) with its parameters near their edges."""
    polar = draw(st.one_of(st.just(0.0), st.just(89.9), st.just(180.0), st.floats(0.0, 180.0)))
    strength = draw(edge_float(1e-3, 1.0, log=True))
    read_sigma = draw(edge_float(1e-4, 0.05, log=True))
    return HardCase(
        id="property", lights=(directional(polar, draw(st.floats(0.0, 360.0)), strength),),
        ks=draw(edge_float(1e-6, 1.0, log=True)), shininess=draw(edge_float(1.0, 1e4, log=True)),
        ambient=draw(st.one_of(st.just(0.0), edge_float(1e-4, 0.5, log=True))),
        noise=lf.NoiseModel(gain=0.0, read_sigma=read_sigma, bit_depth=32, srgb=False),
        peak=draw(edge_float(0.01, 1.0)))  # brightest clean pixel, as a fraction of full scale


def check_fit(case):
    try:
        with in_precision("float32"):
            synthesize(case, "float32")
    except ValueError:  # fewer usable pixels than the fit takes (nearly all saturated): not a fit case
        event("skipped: fewer usable pixels than the fit takes")
        return
    with in_precision("float32"):
        result = fitted(case, "float32")
    solver_status, _, verdict = result.status.partition("inadequate: ")
    event(f"status: {solver_status.rstrip('; ') or 'converged'}{'; inadequate' if verdict else ''}")
    event("flagged" if result.flags else "no flags")
    # A solver's status, the verdict's "inadequate: ..." (the data contradict the answer: a clear result,
    # never a success), or both ("<solver status>; inadequate: ...").
    assert (solver_status.removesuffix("; ") in set(STATUS_TEXT.values()) if solver_status else verdict), \
        result.status
    assert not (verdict and result.success), result.status
    if verdict:
        assert verdict.startswith(("reduced chi-square", "a start of the search scored")), result.status
    arrays = dict(values=result.values, std=result.std, covariance=result.covariance,
                  correlation=result.correlation, chi2=result.chi2, reduced_chi2=result.reduced_chi2,
                  rig=result.rig, material=result.material)
    bad = {key: finite_leaves(value) for key, value in arrays.items() if finite_leaves(value)}
    assert not bad, f"non-finite in FitResult: {bad}"
    assert all(isinstance(flag, str) and flag for flag in result.flags)


@settings(max_examples=FIT_EXAMPLES)
@given(fit_cases())
def test_fit_finite(case):
    check_fit(case)


# ------------------------------------------------------------------------------------------ geometry


@st.composite
def camera_cases(draw):
    """A camera anywhere: inside the sphere, touching it, far away; looking at it or past it; narrow or
    very wide field of view."""
    eye = draw(unit_vectors(np.eye(3))) * draw(st.one_of(st.just(1.0), edge_float(0.05, 100.0, log=True)))
    target = eye + draw(unit_vectors(np.eye(3))) if draw(st.booleans()) else np.zeros(3)
    up = draw(unit_vectors(np.eye(3)))
    forward = (target - eye) / np.linalg.norm(target - eye)
    if np.linalg.norm(np.cross(forward, up)) < 1e-6:  # look_at rejects an up along the view: pick another
        up = np.array([forward[1], -forward[0], 0.0]) if abs(forward[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    fov = draw(edge_float(1.0, 170.0))
    return lf.Camera.look_at(eye, target, up, fov_y_degrees=fov, width=24, height=24)


@functools.lru_cache(maxsize=1)
def _mesh():
    return build_mesh("degenerate")  # the sphere with zero-area triangles


def check_rasterize(camera):
    gbuffer = lf.rasterize(_mesh(), camera)
    assert not finite_leaves(gbuffer), finite_leaves(gbuffer)
    mask = np.asarray(gbuffer.mask)
    bary = np.asarray(gbuffer.barycentrics)[mask]
    assert np.all((bary >= 0) & (bary <= 1)) and np.allclose(bary.sum(axis=1), 1.0, atol=1e-5)
    assert np.all(np.asarray(gbuffer.depth)[mask] > 0)
    lengths = np.linalg.norm(np.asarray(gbuffer.surface.normal)[mask], axis=1)
    assert np.all((np.abs(lengths - 1) < 1e-4) | (lengths == 0))


@settings(max_examples=RASTER_EXAMPLES)
@given(camera_cases())
def test_rasterize_any_camera_finite(camera):
    check_rasterize(camera)


# ------------------------------------------------------------------------------------- clipped mean


_clipped = jit(jax.vmap(jax.value_and_grad(clipped_normal_mean, argnums=(0, 1))))


@settings(max_examples=100)
@given(mean=st.one_of(st.floats(-1e6, 1e6), st.floats(-2.0, 2.0), st.just(0.0), st.just(1.0)),
       std=st.one_of(st.just(0.0), st.just(float("inf")), st.floats(1e-8, 1e3)))
def test_clipped_normal_mean(mean, std):
    means = jnp.asarray([mean, mean + 1e-3 * max(std, 1e-3)], jnp.float32)
    stds = jnp.full(2, std, jnp.float32)
    values, (d_mean, d_std) = _clipped(means, stds)
    assert not finite_leaves((values, d_mean, d_std))
    values, d_mean = np.asarray(values, np.float64), np.asarray(d_mean, np.float64)
    assert np.all((values >= 0.0) & (values <= 1.0))
    assert np.all(d_mean >= 0.0) and values[1] >= values[0] - 1e-6
    if 1e-3 <= std <= 1.0 and -5.0 <= mean <= 5.0:  # a numerical integral of E[max(X, 0) | X < 1]
        x0 = min(mean, 1.0)
        grid = np.linspace(x0 - 12 * std, 1.0, 200001)
        weight = np.exp(-0.5 * ((grid - x0) / std) ** 2)
        expected = np.sum(np.maximum(grid, 0.0) * weight) / np.sum(weight)
        assert abs(values[0] - expected) <= 2e-4 + 1e-3 * std
