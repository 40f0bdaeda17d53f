"""Hard cases: a catalogue of scenes at the edges of the model, each a row of one table.

Every row is rendered with lightfit's forward model, given camera noise with `data_synth.noise`, and fitted
through the default pipeline (`lightfit.fit_observations`: closed-form init, 4 starts, Levenberg–Marquardt,
Cholesky). For every row:

* forward values and gradients (in every light and material parameter, on the fit's pixels) are finite;
* the fit terminates with a status and nothing in the `FitResult` is NaN or infinite;
* every identifiability flag matches a pattern the row expects or allows, and the expected ones are there
  (an unexpected flag, such as "the model does not explain the photos", fails the row);
* every parameter that no flag disowns is within ``ERROR_MULTIPLE`` reported standard errors of the truth
  (directions: the angle within ``ERROR_MULTIPLE`` times the RMS angular standard error).

The scene: a unit icosphere (642 vertices, 1280 faces, plus 40 unreferenced chord-midpoint vertices that the
degenerate-mesh row uses, so that every row has the same vertex count) seen from ``VIEW`` at 48 x 48 pixels
(32 x 32 for the low-resolution row), Phong ``kd = ka = 0.6, ks = 0.3``, true shininess 32 unless the row
says otherwise, fitted from an initial shininess of 20. Brightness is normalized so that the brightest clean
pixel is at 0.85 of full scale (or as the row says). Default noise: Gaussian read noise ``sigma = 0.005``,
float images. Each fit uses ``N_PIXELS`` foreground pixels drawn with a fixed seed through the observation
mask, so rows of one light-kind structure share their compiled programs (CI time).

Rows run in float32; the ``[f64-...]`` rows repeat a subset in float64 (``jax.enable_x64`` as a context for
that test only: `in_precision`); tests/slow repeats every row in float64. Polar angles are measured from
``VIEW``, which is the surface normal at the view center of the sphere. Point-light attenuation and area-light
size, normal and samples are known inputs of a fit (held), so the true lights serve as its templates.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import lightfit as lf
from data_synth.noise import apply_noise
from data_synth.rigs import direction_at, unit
from lightfit.compiler import jit
from lightfit.fitting import prepare
from lightfit.result import STATUS_TEXT
from lightfit.uncertainty import assess

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

VIEW = unit((0.2, 0.3, 1.0))  # from the object toward the camera; the normal at the view center
EYE = 3.2 * VIEW
N_PIXELS = 400
ERROR_MULTIPLE = 4.0
INITIAL_SHININESS = 20.0
STATUSES = set(STATUS_TEXT.values()) | {"non-finite values met"}

READ = lf.NoiseModel(gain=0.0, read_sigma=0.005, bit_depth=32, srgb=False)  # Gaussian read noise, floats
QUANTIZED = lf.NoiseModel(gain=0.0, read_sigma=0.0, bit_depth=8, srgb=False)  # 8-bit rounding, nothing else
PRECISE = lf.NoiseModel(gain=0.0, read_sigma=1e-4, bit_depth=32, srgb=False)  # 1e-4 read noise, floats
CAMERA_8BIT = lf.NoiseModel(gain=2.5e-4, read_sigma=0.005, bit_depth=8, srgb=True)  # shot + read, sRGB 8-bit

# Flag patterns (lightfit.uncertainty words them).
BEHIND = "behind the object"
NO_SHININESS = "shininess not constrained"
COINCIDE = "nearly coincide"
FAR = "distance is not constrained"
UNDETECTED = "is not detected"


# ---------------------------------------------------------------------------------------------- lights


def directional(polar, azimuth=0.0, strength=1.0):
    return lambda: lf.DirectionalLight(direction=direction_at(VIEW, polar, azimuth), intensity=strength)


def opposite_view():
    return lambda: lf.DirectionalLight(direction=-VIEW, intensity=1.0)


def along_view():
    return lambda: lf.DirectionalLight(direction=VIEW, intensity=1.0)


def point(polar, distance, azimuth=0.0):
    """A point light ``distance`` from the center (object radius 1), inverse-square, ~unit irradiance."""
    position = direction_at(VIEW, polar, azimuth) * distance
    return lambda: lf.PointLight(position=position, intensity=distance ** 2)


def area(polar, distance, side, azimuth=0.0):
    direction = direction_at(VIEW, polar, azimuth)
    return lambda: lf.AreaLight(center=direction * distance, normal=-direction, size=(side, side),
                                intensity=1.0, samples_per_side=3)


# ------------------------------------------------------------------------------------------------ table


@dataclasses.dataclass(frozen=True)
class HardCase:
    """One row. ``expect``: flag patterns that must appear; ``allow``: patterns that may; ``held``: patterns
    that must appear in ``FitResult.held``. ``peak``/``clip_fraction``: the brightness target."""

    id: str
    lights: tuple
    ks: float = 0.3
    shininess: float = 32.0
    size: int = 48
    mesh: str = "sphere"
    noise: lf.NoiseModel = READ
    peak: float | None = 0.85
    clip_fraction: float | None = None
    exposure: float = 1.0
    ambient: float = 0.05
    expect: tuple[str, ...] = ()
    allow: tuple[str, ...] = ()
    held: tuple[str, ...] = ()
    edge_band: int = 1


CASES = [
    HardCase("grazing_85deg", (directional(85.0, 90.0),)),
    HardCase("grazing_88deg", (directional(88.0, 30.0),)),
    HardCase("grazing_89.9deg", (directional(89.9, 200.0),)),
    HardCase("light_exactly_behind", (opposite_view(),), peak=None, expect=(BEHIND,), allow=(NO_SHININESS,)),
    # Without a terminator only the rim's grazing pixels tell the light from the ambient: keep them (the
    # default 1-px silhouette band, FitOptions.edge_band, is for real photos' mixed edge pixels, which this
    # point-sampled render does not have; without them light and ambient correlate at ~0.99).
    HardCase("light_along_view_no_terminator", (along_view(),), edge_band=0),
    HardCase("shininess_1", (directional(30.0, 20.0),), shininess=1.0),
    HardCase("shininess_1e4", (directional(30.0, 20.0),), shininess=1e4, expect=(NO_SHININESS,)),
    HardCase("ks_zero", (directional(30.0, 20.0),), ks=0.0, held=("shininess is not identifiable",)),
    HardCase("ks_tiny_1e-7", (directional(30.0, 20.0),), ks=1e-7, expect=(NO_SHININESS,)),
    HardCase("dark_peak_1pct", (directional(30.0, 20.0),), peak=0.01, exposure=0.25, noise=CAMERA_8BIT,
             allow=(NO_SHININESS,)),
    HardCase("saturated_30pct", (directional(30.0, 20.0),), peak=None, clip_fraction=0.3, noise=CAMERA_8BIT,
             allow=(NO_SHININESS,)),
    HardCase("quantized_8bit_only", (directional(30.0, 20.0),), noise=QUANTIZED),
    # No ambient light and read noise of 1e-4 of full scale: a floor on the reported intensities must stay
    # below what such a photo resolves (it did not: "inadequate", reduced chi-square 1.72).
    HardCase("no_ambient_read_noise_1e-4", (directional(30.0, 20.0),), ambient=0.0, noise=PRECISE),
    HardCase("low_resolution_32px", (directional(30.0, 20.0),), size=32),
    HardCase("two_lights_1deg_apart", (directional(30.0, 20.0, 1.0), directional(31.0, 20.0, 0.8)),
             expect=(COINCIDE,), allow=(UNDETECTED,)),
    HardCase("point_light_0.05_above_surface", (point(20.0, 1.05),), allow=(NO_SHININESS,)),
    HardCase("point_light_1000_radii_away", (point(30.0, 1000.0),), expect=(FAR,)),
    HardCase("area_light_zero_size", (area(30.0, 3.5, 0.0),), peak=None, expect=(f"{BEHIND}|{UNDETECTED}",),
             allow=(NO_SHININESS,)),
    HardCase("area_light_1000_wide", (area(30.0, 3.5, 1000.0),)),
    HardCase("mesh_degenerate_triangles", (directional(30.0, 20.0),), mesh="degenerate"),
    HardCase("mesh_flipped_normals", (directional(30.0, 20.0),), mesh="flipped"),
]
FLOAT64_CASES = ("grazing_89.9deg", "light_exactly_behind")
ROWS = [pytest.param(case, "float32", id=case.id) for case in CASES] + [
    pytest.param(case, "float64", id=f"f64-{case.id}") for case in CASES if case.id in FLOAT64_CASES]


# ------------------------------------------------------------------------------------------------ scene


def icosphere(subdivisions: int) -> lf.Mesh:
    """A unit trimesh icosphere with exact normals (tests/conftest.py has the same; a module of tests/slow
    importing this one would see tests/slow/conftest.py under the name ``conftest``)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    vertices = np.asarray(sphere.vertices, np.float64)
    return lf.Mesh.from_arrays(vertices, np.asarray(sphere.faces), vertex_normals=vertices)


@functools.lru_cache(maxsize=4)
def _sphere_arrays():
    base = icosphere(3)
    vertices = np.asarray(base.vertices, np.float64)
    faces = np.asarray(base.faces, np.int64)
    # Chord midpoints of 40 edges, inside the sphere: only the degenerate mesh references them.
    a, b = faces[::32, 0], faces[::32, 1]
    midpoints = 0.5 * (vertices[a] + vertices[b])
    return np.concatenate([vertices, midpoints]), faces, (a, b, len(vertices) + np.arange(len(a)))


def build_mesh(kind: str) -> lf.Mesh:
    """The sphere; ``"degenerate"`` adds zero-area triangles, ``"flipped"`` flips some normals and windings.
    Every variant has the same vertices (so the same compiled fit)."""
    vertices, faces, (a, b, mid) = _sphere_arrays()
    normals = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    if kind == "degenerate":
        repeated = np.stack([faces[::5, 0], faces[::5, 0], faces[::5, 1]], axis=1)  # two equal corners
        collinear = np.stack([a, mid, b], axis=1)  # an edge and its chord midpoint: distinct, collinear
        single = np.stack([b, b, b], axis=1)  # all three corners equal
        faces = np.concatenate([faces, repeated, collinear, single])
    elif kind == "flipped":
        normals = np.where((vertices[:, 0] > 0.4)[:, None], -normals, normals)  # a band of inward normals
        flip = vertices[faces].mean(axis=1)[:, 1] > 0.5
        faces = np.where(flip[:, None], faces[:, ::-1], faces)  # and a cap wound clockwise
    return lf.Mesh.from_arrays(vertices, faces, vertex_normals=normals)


def _scaled(light, factor):
    return eqx.tree_at(lambda li: li.intensity, light, light.intensity * factor)


@dataclasses.dataclass(frozen=True, eq=False)
class Capture:
    mesh: lf.Mesh
    camera: lf.Camera
    material: lf.Material  # the truth
    rig: lf.LightRig  # the truth
    pixels: np.ndarray  # stored values in [0, 1] (sRGB-encoded when the noise model says so)
    mask: np.ndarray  # the N_PIXELS pixels the fit uses
    gbuffer: lf.GBuffer  # compacted to those pixels (one shape for every row)
    effects: lf.Effects


@functools.lru_cache(maxsize=64)
def synthesize(case: HardCase, dtype: str) -> Capture:
    """Render, normalize the brightness, add noise, pick the fit's pixels. Call inside the dtype's context."""
    mesh = build_mesh(case.mesh)
    camera = lf.Camera.look_at(EYE, width=case.size, height=case.size, fov_y_degrees=40.0)
    material = lf.Material(ka=0.6, kd=0.6, ks=case.ks, shininess=case.shininess)
    rig = lf.LightRig([make() for make in case.lights], lf.AmbientLight(case.ambient))
    effects = lf.Effects.of(lf.Scene(mesh, material, rig=rig))
    gbuffer = lf.rasterize(mesh, camera)
    assert str(gbuffer.surface.position.dtype) == dtype
    radiance = np.asarray(lf.shade(gbuffer, rig, material, effects), np.float64)
    covered = np.asarray(gbuffer.mask)
    if case.peak is not None or case.clip_fraction is not None:
        values = (case.exposure * radiance.max(axis=2))[covered]
        if case.peak is not None:
            reference = values.max() / case.peak
        else:
            reference = np.quantile(values, 1.0 - case.clip_fraction)
        reference = reference if reference > 0 else 1.0  # a black photo stays black
        rig = lf.LightRig([_scaled(light, 1.0 / reference) for light in rig.lights],
                          lf.AmbientLight(rig.ambient.intensity / reference))
        radiance = radiance / reference
    clean = np.clip(case.exposure * radiance, 0.0, 1.0)
    stored = apply_noise(clean, case.noise, np.random.default_rng(1234))
    top = 2 ** case.noise.bit_depth - 1 if case.noise.bit_depth != 32 else 1.0
    pixels = stored.astype(np.float64) / top
    usable = np.flatnonzero(covered & ~np.any(pixels >= 1.0, axis=-1))
    chosen = np.random.default_rng(0).choice(usable, size=N_PIXELS, replace=False)
    mask = np.zeros(covered.size, bool)
    mask[chosen] = True
    compact, _ = gbuffer.compact(np.sort(chosen))
    return Capture(mesh, camera, material, rig, pixels.astype(dtype), mask.reshape(covered.shape), compact,
                   effects)


@functools.lru_cache(maxsize=64)
def fitted(case: HardCase, dtype: str) -> lf.FitResult:
    capture = synthesize(case, dtype)
    initial = lf.Material(ka=capture.material.ka, kd=capture.material.kd, ks=capture.material.ks,
                          shininess=INITIAL_SHININESS)
    # Point attenuation and area size, normal and samples are known (held): the true lights carry them.
    templates = tuple(capture.rig.lights) if any(k != "directional" for k in capture.rig.kinds) else None
    observation = lf.Observation(capture.camera, capture.pixels, mask=capture.mask)
    return lf.fit_observations(capture.mesh, initial, [observation], kinds=capture.rig.kinds,
                               sensor=lf.Sensor(case.exposure, case.noise.srgb), noise=case.noise,
                               ambient=True, fit_shininess=True, templates=templates,
                               options=lf.FitOptions(edge_band=case.edge_band))


def in_precision(dtype):
    """float64 for one test (``jax.enable_x64`` restores the setting on exit); float32 leaves it alone."""
    return jax.enable_x64(True) if dtype == "float64" else contextlib.nullcontext()


# -------------------------------------------------------------------------------------------- checks


@jit(static_argnames=("effects",))
def _image_and_gradients(gbuffer, rig, material, sensor, effects):
    def total(rig, material):
        return jnp.sum(lf.render_gbuffer(gbuffer, rig, material, sensor, effects))

    image = lf.render_gbuffer(gbuffer, rig, material, sensor, effects)
    return image, jax.grad(total, argnums=(0, 1))(rig, material)


def finite_leaves(tree) -> list[str]:
    """Paths of the floating-point leaves of ``tree`` that are not all finite."""
    bad = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        leaf = np.asarray(leaf)
        if np.issubdtype(leaf.dtype, np.floating) and not np.all(np.isfinite(leaf)):
            bad.append(jax.tree_util.keystr(path))
    return bad


@pytest.mark.parametrize("case, dtype", ROWS)
def test_forward_and_gradients_finite(case, dtype):
    with in_precision(dtype):
        capture = synthesize(case, dtype)
        sensor = lf.Sensor(case.exposure, case.noise.srgb)
        effects = dataclasses.replace(capture.effects, specular=True, ambient=True)  # what a fit traces
        image, grads = _image_and_gradients(capture.gbuffer, capture.rig, capture.material, sensor, effects)
    assert not finite_leaves(image), "pixel values"
    assert not finite_leaves(grads), f"gradients: {finite_leaves(grads)}"
    assert np.any(np.asarray(image) > 0)


def truth_vector(result: lf.FitResult, rig: lf.LightRig, material: lf.Material) -> dict[str, float]:
    """True natural value of each fitted entry that has one (direction tilts are compared as angles)."""
    truth = {}
    for index, light in enumerate(rig.lights):
        prefix = f"lights[{index}]"
        if light.kind != "directional":
            where = light.position if light.kind == "point" else light.center
            truth.update({f"{prefix}.position.{c}": float(v)
                          for c, v in zip("xyz", np.asarray(where), strict=True)})
        truth.update({f"{prefix}.intensity.{c}": float(v)
                      for c, v in zip("rgb", np.asarray(light.intensity), strict=True)})
    truth.update({f"ambient.intensity.{c}": float(v)
                  for c, v in zip("rgb", np.asarray(rig.ambient.intensity), strict=True)})
    truth["material.shininess"] = float(material.shininess)
    return {name: truth[name] for name in result.names if name in truth}


def disowned(flags: tuple[str, ...], names) -> set[str]:
    """The entries a flag says are not constrained (a whole light, or the shininess)."""
    out = set()
    for flag in flags:
        light = re.match(r"lights\[(\d+)\]", flag)
        if NO_SHININESS in flag:
            out.add("material.shininess")
        elif COINCIDE in flag:  # the split between lights is not constrained (their sum is: see the test)
            out.update(name for name in names if name.startswith("lights["))
        elif light and (UNDETECTED in flag or BEHIND in flag or FAR in flag):
            out.update(name for name in names if name.startswith(f"lights[{light.group(1)}]."))
    return out


@pytest.mark.parametrize("case, dtype", ROWS)
def test_fit_terminates_flags_and_errors(case, dtype):
    with in_precision(dtype):
        capture = synthesize(case, dtype)
        result = fitted(case, dtype)
    # Terminates with a status; nothing non-finite anywhere.
    assert result.status in STATUSES
    arrays = dict(values=result.values, std=result.std, covariance=result.covariance,
                  correlation=result.correlation, chi2=result.chi2, reduced_chi2=result.reduced_chi2,
                  cost=result.cost, direction_std=[s for s in result.direction_std_deg if s is not None],
                  rig=result.rig, material=result.material)
    bad = {key: finite_leaves(value) for key, value in arrays.items() if finite_leaves(value)}
    assert not bad, f"non-finite in FitResult: {bad}"
    assert result.precision == dtype
    # Identifiability in words: the expected flags are there and nothing else is.
    flags = result.flags
    for pattern in case.expect:
        assert any(re.search(pattern, flag) for flag in flags), f"missing flag /{pattern}/: {flags}"
    for flag in flags:
        assert any(re.search(p, flag) for p in case.expect + case.allow), f"unexpected flag: {flag}"
    for pattern in case.held:
        assert any(re.search(pattern, text) for text in result.held), f"missing /{pattern}/: {result.held}"
    # Where identifiable, the error is within ERROR_MULTIPLE standard errors.
    skip = disowned(flags, result.names)
    for name, true_value in truth_vector(result, capture.rig, capture.material).items():
        k = result.names.index(name)
        if name in skip:
            continue
        assert result.constrained[k], f"{name} not constrained and no flag says so: {flags}"
        error = abs(result.values[k] - true_value)
        assert error <= ERROR_MULTIPLE * result.std[k], (
            f"{name}: fitted {result.values[k]:.6g} +- {result.std[k]:.3g}, true {true_value:.6g} "
            f"({error / result.std[k]:.1f} standard errors)")
    for index, (light, fit_light) in enumerate(zip(capture.rig.lights, result.rig.lights, strict=True)):
        if light.kind != "directional" or f"lights[{index}].direction.u" in skip:
            continue
        angle = float(lf.angle_between_deg(light.direction, fit_light.direction))
        std = result.direction_std_deg[index]
        assert angle <= ERROR_MULTIPLE * std, f"lights[{index}] direction off {angle:.3g} deg (std {std:.3g})"
    if any(COINCIDE in flag for flag in flags):
        # Only the lights' combined intensity is constrained: check it per channel with its standard error.
        covariance = result.correlation * np.outer(result.std, result.std)
        for c, channel in zip("rgb", range(3), strict=True):
            block = [result.names.index(f"lights[{i}].intensity.{c}") for i in range(len(capture.rig.lights))]
            total = result.values[block].sum()
            true_total = sum(float(np.asarray(light.intensity)[channel]) for light in capture.rig.lights)
            std = float(np.sqrt(covariance[np.ix_(block, block)].sum()))
            assert abs(total - true_total) <= ERROR_MULTIPLE * std, f"sum of intensity.{c}: {total}"


def test_non_finite_solution_is_reported_not_propagated():
    """A solution the residuals cannot evaluate (here an infinite shininess, which makes ``1 ** inf`` in the
    lobe NaN) comes back as a status and a flag, with a `FitResult` free of NaN and Inf."""
    case = CASES[0]
    capture = synthesize(case, "float32")
    effects, free, _ = prepare(capture.mesh, capture.material, kinds=capture.rig.kinds)
    observation = lf.Observation(capture.camera, capture.pixels, mask=capture.mask)
    problem, _ = lf.build_problem(capture.mesh, capture.material, [observation], effects, lf.Sensor(),
                                  case.noise)
    broken = eqx.tree_at(lambda m: m.shininess, capture.material, jnp.asarray(jnp.inf, jnp.float32))
    result = assess(problem, free, capture.rig, broken, options=lf.FitOptions(), status_index=0, steps=1,
                    starts=1, start_time=0.0)
    assert result.status == "non-finite values met" and not result.success
    assert any("not finite" in flag for flag in result.flags)
    arrays = (result.values, result.std, result.covariance, result.correlation, result.chi2, result.rig,
              result.material)
    assert not finite_leaves(arrays), finite_leaves(arrays)
