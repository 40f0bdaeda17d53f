"""Shading: values against an independent NumPy Phong (tests/reference.py), per-vertex vs per-pixel, sensor,
and gradients in every light and material parameter (central differences in float64, finite at hard points).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from jax.flatten_util import ravel_pytree

import lightfit as lf
from lightfit.compiler import jit

# Eager shading would compile every primitive on first use; one jit per (shape, effects) is much cheaper.
shade = jit(lf.shade, static_argnames="effects")
shade_surface = jit(lf.shade_surface, static_argnames="effects")

MATERIAL = dict(ka=(0.3, 0.4, 0.5), kd=(0.7, 0.6, 0.5), ks=(0.4, 0.5, 0.6), shininess=25.0)

# Light rigs, built lazily so that the arrays take the dtype of the test (float32 or, under x64, float64).
RIGS = {
    "ambient": lambda: lf.LightRig([], lf.AmbientLight((0.3, 0.2, 0.1))),
    "directional": lambda: lf.LightRig(
        [lf.DirectionalLight(direction=(0.3, 0.6, 1.0), intensity=(1.0, 0.8, 0.6))]
    ),  # not unit: normalized on use
    "point": lambda: lf.LightRig(
        [lf.PointLight(position=(1.2, 0.8, 1.5), intensity=(4.0, 3.0, 2.0), attenuation=(0.5, 0.3, 0.8))]
    ),
    "area": lambda: lf.LightRig(
        [
            lf.AreaLight(
                center=(0.5, 1.5, 1.5),
                normal=(-0.3, -1.0, -1.0),
                size=(0.8, 0.4),
                intensity=(6.0, 5.0, 4.0),
                samples_per_side=4,
            )
        ]
    ),
    "area-overhead": lambda: lf.LightRig(  # nearly vertical normal: the other in-plane axis convention
        [
            lf.AreaLight(
                center=(0.2, 2.0, 0.5),
                normal=(0.0, -1.0, -0.1),
                size=(0.6, 1.2),
                intensity=3.0,
                samples_per_side=3,
            )
        ]
    ),
    "several": lambda: lf.LightRig(
        [
            lf.DirectionalLight(direction=(0.3, 0.6, 1.0), intensity=(1.0, 0.8, 0.6)),
            lf.DirectionalLight(direction=(-1.0, 0.2, 0.5), intensity=0.4),
            lf.PointLight(position=(-0.8, -0.9, 1.6), intensity=(2.0, 2.5, 3.0), attenuation=(1.0, 0.0, 0.5)),
            lf.AreaLight(
                center=(0.5, 1.5, 1.5),
                normal=(-0.3, -1.0, -1.0),
                size=(0.8, 0.4),
                intensity=2.0,
                samples_per_side=2,
            ),
        ],
        lf.AmbientLight(0.15),
    ),
}


def reference_radiance(surface: lf.Surface, rig: lf.LightRig, material: lf.Material, effects: lf.Effects):
    return ref.phong(
        surface.position,
        surface.normal,
        surface.view_dir,
        surface.albedo,
        ka=material.ka,
        kd=material.kd,
        ks=material.ks,
        shininess=material.shininess,
        ambient=rig.ambient.intensity,
        lights=rig.lights,
        model=effects.specular_model,
        specular=effects.specular,
    )


@pytest.fixture(scope="module")
def sphere(icosphere):
    """An icosphere with vertex colors, its G-buffer from the front-right, and the camera (float32)."""
    unit = np.asarray(icosphere(3).vertex_normals)
    mesh = icosphere(3, vertex_colors=0.6 + 0.4 * unit[:, [1, 2, 0]] ** 2)
    camera = lf.Camera.look_at((0.8, 0.6, 2.6), width=48, height=40)
    return mesh, camera, lf.rasterize(mesh, camera)


# --------------------------------------------------------------------------------- values vs reference


@pytest.mark.parametrize("model", ["phong", "blinn"])
@pytest.mark.parametrize("rig_name", list(RIGS))
def test_per_pixel_shading_matches_numpy_reference(rig_name, model, sphere, assert_close):
    mesh, _, gbuffer = sphere
    rig, material = RIGS[rig_name](), lf.Material(**MATERIAL)
    effects = lf.Effects.of(lf.Scene(mesh, material, rig=rig), specular_model=model)
    assert effects.specular and effects.ambient == (rig_name in ("ambient", "several"))
    radiance = np.asarray(shade(gbuffer, rig, material, effects))
    expected = reference_radiance(gbuffer.surface, rig, material, effects)
    mask = np.asarray(gbuffer.mask)
    assert expected[mask].max() > 0.05, "the reference must see light for the comparison to mean anything"
    assert_close(radiance, expected, rtol=2e-4, atol=2e-6, where=mask, what=f"{rig_name}/{model} radiance")
    assert np.all(radiance[~mask] == 0)


@pytest.mark.parametrize("model", ["phong", "blinn"])
def test_per_vertex_shading_matches_numpy_gouraud(model, sphere, assert_close):
    mesh, _, gbuffer = sphere
    rig, material = RIGS["several"](), lf.Material(**MATERIAL)
    effects = lf.Effects.of(lf.Scene(mesh, material, rig=rig), shading="vertex", specular_model=model)
    radiance = np.asarray(shade(gbuffer, rig, material, effects))
    at_vertices = reference_radiance(gbuffer.vertex_surface, rig, material, effects)
    expected = ref.gouraud(at_vertices, gbuffer.vertex_ids, gbuffer.barycentrics)
    mask = np.asarray(gbuffer.mask)
    assert_close(radiance, expected, rtol=2e-4, atol=2e-6, where=mask, what="gouraud radiance")


def test_render_matches_analytic_sphere(icosphere, assert_close):
    """End to end: `lightfit.render` of an icosphere vs the reference formula on the exact ray-sphere hit,
    then the reference sRGB sensor. The tolerance covers the subdivision-4 mesh's normal error (< 0.3 deg)."""
    mesh = icosphere(4)
    camera = lf.Camera.look_at((0.0, 0.5, 3.0), width=64, height=48)
    scene = lf.Scene(
        mesh,
        lf.Material(ka=0.5, kd=0.7, ks=0.3, shininess=10.0),
        [
            lf.DirectionalLight(direction=(0.5, 0.7, 1.0), intensity=0.8),
            lf.PointLight(position=(-1.0, 0.5, 2.0), intensity=3.0),
        ],
        lf.AmbientLight(0.1),
    )
    sensor = lf.Sensor(exposure=0.9, srgb=True)
    image = np.asarray(lf.render(scene, camera, sensor=sensor))
    hit = ref.ray_sphere(camera, (0, 0, 0), 1.0)
    view = ref._unit(np.asarray(camera.center) - hit["position"])
    radiance = ref.phong(
        hit["position"],
        hit["normal"],
        view,
        np.ones(3),
        ka=0.5,
        kd=0.7,
        ks=0.3,
        shininess=10.0,
        ambient=0.1,
        lights=scene.lights,
    )
    expected = ref.sensor(radiance, exposure=0.9, srgb=True)
    from scipy import ndimage

    inside = ndimage.binary_erosion(hit["mask"], iterations=2)
    assert_close(image, expected, rtol=0, atol=1.5e-2, where=inside, what="sRGB image")
    assert np.abs(image - expected)[inside].mean() < 2e-3
    assert np.all(image[~ndimage.binary_dilation(hit["mask"])] == 0)


# ------------------------------------------------------------------------------------------- sensor

SENSOR_CASES = [(1.0, False), (0.5, False), (4.0, False), (1.0, True), (0.3, True), (2.5, True)]


@pytest.mark.parametrize(
    "exposure, srgb", SENSOR_CASES, ids=[f"e{e}-{'srgb' if s else 'lin'}" for e, s in SENSOR_CASES]
)
def test_sensor_matches_reference(exposure, srgb, assert_close):
    knees = np.array([0.0031308, 0.0031308 * (1 + 1e-4), 0.04045, 1.0]) / exposure
    radiance = np.concatenate([np.linspace(-0.1, 3.0, 301), knees]).astype(np.float32)
    radiance = np.stack([radiance, radiance[::-1], 0.5 * radiance], -1)
    pixels = np.asarray(lf.Sensor(exposure=exposure, srgb=srgb)(jnp.asarray(radiance)))
    expected = ref.sensor(radiance, exposure=exposure, srgb=srgb)
    assert_close(pixels, expected, rtol=1e-5, atol=2e-7, what="pixel value")
    clipped = pixels[exposure * radiance >= 1.0]
    assert clipped.size > 0 and np.all(clipped == clipped[0]), "clipped pixels must all read full scale"
    assert abs(float(clipped[0]) - 1.0) <= 1e-7  # float32 sRGB: 1.055 * 1 - 0.055 = 1 - 2**-24
    assert np.all(pixels[radiance <= 0] == 0.0)
    assert pixels.min() >= 0 and pixels.max() <= 1


def test_srgb_round_trip_and_finite_gradient(assert_close):
    x = jnp.linspace(0.0, 1.0, 1001)
    round_trip = jit(lambda x: lf.srgb_to_linear(lf.linear_to_srgb(x)))
    assert_close(round_trip(x), x, rtol=1e-5, atol=1e-6, what="round trip")
    slope = jit(jax.vmap(jax.grad(lf.linear_to_srgb)))(x)
    assert np.all(np.isfinite(np.asarray(slope))) and float(slope[0]) == pytest.approx(12.92)


@pytest.mark.parametrize("exposure, srgb, clipping", [(3.0, True, True), (0.3, False, False)])
def test_render_gbuffer_is_sensor_of_shade(exposure, srgb, clipping, sphere, assert_close):
    mesh, _, gbuffer = sphere
    rig, material = RIGS["several"](), lf.Material(**MATERIAL)
    effects = lf.Effects.of(lf.Scene(mesh, material, rig=rig))
    image = np.asarray(
        lf.render_gbuffer(gbuffer, rig, material, lf.Sensor(exposure=exposure, srgb=srgb), effects)
    )
    radiance = reference_radiance(gbuffer.surface, rig, material, effects)
    expected = ref.sensor(radiance, exposure=exposure, srgb=srgb)
    mask = np.asarray(gbuffer.mask)
    assert_close(image, expected, rtol=2e-4, atol=2e-6, where=mask, what="pixels")
    assert (exposure * radiance[mask] > 1).any() == clipping


# ---------------------------------------------------------------------------- per-vertex vs per-pixel


def test_gouraud_equals_phong_shading_on_flat_lambertian_quad(quad, assert_close):
    """Constant normal, directional light, no specular: both modes are linear in the albedo and must agree;
    switching specular on (a non-linear term) must break the agreement on the same quad."""
    corners = np.array([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], dtype=float)
    colors = np.array([(1.0, 0.2, 0.1), (0.1, 1.0, 0.2), (0.2, 0.1, 1.0), (0.9, 0.9, 0.1)])
    mesh = quad(corners, vertex_colors=colors)
    camera = lf.Camera.look_at((0.5, 0.3, 2.5), width=40, height=32)
    gbuffer = lf.rasterize(mesh, camera)
    mask = np.asarray(gbuffer.mask)
    rig = lf.LightRig(
        [lf.DirectionalLight(direction=(0.4, 0.3, 1.0), intensity=(0.9, 1.0, 1.1))], lf.AmbientLight(0.2)
    )
    diffuse = lf.Material(ka=0.3, kd=0.8, ks=0.0)
    pixel, vertex = (
        np.asarray(
            shade(gbuffer, rig, diffuse, lf.Effects.of(lf.Scene(mesh, diffuse, rig=rig), shading=mode))
        )
        for mode in ("pixel", "vertex")
    )
    assert mask.sum() > 400 and pixel[mask].std() > 0.05
    assert_close(vertex, pixel, rtol=1e-5, atol=1e-6, where=mask, what="gouraud vs phong shading")
    shiny = lf.Material(ka=0.3, kd=0.8, ks=0.8, shininess=30.0)
    pixel, vertex = (
        np.asarray(shade(gbuffer, rig, shiny, lf.Effects.of(lf.Scene(mesh, shiny, rig=rig), shading=mode)))
        for mode in ("pixel", "vertex")
    )
    assert np.abs(pixel - vertex)[mask].max() > 0.05


@pytest.mark.parametrize("model", ["phong", "blinn"])
def test_highlight_between_vertices_only_per_pixel(model, icosphere):
    """A sharp highlight at a face center of a coarse mesh: per-pixel shading shows it, per-vertex shading
    (which lights only the vertices, ~ 18 deg from the face center) misses it."""
    mesh = icosphere(1)
    face = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[7]]
    axis = face.mean(0) / np.linalg.norm(face.mean(0))
    camera = lf.Camera.look_at(4.0 * axis, width=48, height=48, up=(0.3, 1.0, 0.1))
    gbuffer = lf.rasterize(mesh, camera)
    rig = lf.LightRig([lf.DirectionalLight(direction=axis, intensity=1.0)])
    material = lf.Material(ka=0.0, kd=0.0, ks=1.0, shininess=50.0)
    peak = {}
    for mode in ("pixel", "vertex"):
        effects = lf.Effects(
            light_kinds=("directional",), ambient=False, specular=True, specular_model=model, shading=mode
        )
        peak[mode] = float(np.asarray(shade(gbuffer, rig, material, effects)).max())
    assert peak["pixel"] > 0.8
    assert peak["vertex"] < 0.01


# -------------------------------------------------------------------------------------- gradients


def _weighted_sum(data, rig, material, weights, shade_fn, effects):
    return jnp.sum(weights * shade_fn(data, rig, material, effects))


# A module-level jit with the shading function and the effects static: cases of one structure share a program.
_loss_gradient = jit(jax.grad(_weighted_sum, argnums=(1, 2)), static_argnames=("shade_fn", "effects"))


def _gradient_and_central_differences(shade_fn, data, rig, material, effects, step):
    """``d loss / d (rig, material)`` by ``jax.grad`` and by central differences, both flattened, for
    ``loss = sum(weights * shade_fn(data, rig, material, effects))`` with fixed weights in [0.5, 1.5]."""
    flat, unravel = ravel_pytree((rig, material))
    shape = jax.eval_shape(functools.partial(shade_fn, effects=effects), data, rig, material).shape
    weights = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, shape), flat.dtype)
    x0 = np.asarray(flat)
    steps = step * np.maximum(1.0, np.abs(x0))
    # Every perturbed point (+step, -step per parameter) evaluated by one compiled program: `lax.map` runs
    # the same per-point loss in sequence (no batching, so each value is what a single call returns).
    perturbed = np.repeat(x0[None], 2 * x0.size, axis=0)
    perturbed[0::2][np.arange(x0.size), np.arange(x0.size)] += steps
    perturbed[1::2][np.arange(x0.size), np.arange(x0.size)] -= steps
    evaluate = jit(lambda data, points: jax.lax.map(
        lambda x: _weighted_sum(data, *unravel(x), weights, shade_fn=shade_fn, effects=effects), points))
    values = np.asarray(evaluate(data, jnp.asarray(perturbed)))
    numeric = (values[0::2] - values[1::2]) / (2 * steps)
    grad = _loss_gradient(data, rig, material, weights, shade_fn=shade_fn, effects=effects)
    return np.asarray(ravel_pytree(grad)[0]), numeric, flat


@pytest.fixture(scope="module")
def sphere64(icosphere):
    """A compacted float64 G-buffer of a sphere (vertex colors on), built with x64 enabled."""
    with jax.enable_x64(True):
        unit = np.asarray(icosphere(3).vertex_normals)
        mesh = icosphere(3, vertex_colors=0.6 + 0.4 * unit[:, [1, 2, 0]] ** 2)
        gbuffer = lf.rasterize(mesh, lf.Camera.look_at((0.8, 0.6, 2.6), width=32, height=32))
        assert gbuffer.surface.position.dtype == jnp.float64
        return mesh, gbuffer.compact()[0]


# "several" holds every light kind; "area-overhead" covers the other in-plane axis convention of area lights.
GRADIENT_CASES = [
    ("several", "phong", "pixel"),
    ("several", "blinn", "vertex"),
    ("area-overhead", "blinn", "pixel"),
]


@pytest.mark.parametrize(
    "rig_name, model, shading", GRADIENT_CASES, ids=["-".join(c) for c in GRADIENT_CASES]
)
def test_gradients_match_central_differences(rig_name, model, shading, sphere64, x64, assert_close):
    _, gbuffer = sphere64
    rig, material = RIGS[rig_name](), lf.Material(**MATERIAL)
    rig = lf.LightRig(rig.lights, lf.AmbientLight((0.1, 0.2, 0.3)))
    # Trace every term so that every parameter has a gradient (ambient and specular included).
    effects = lf.Effects(
        light_kinds=rig.kinds, ambient=True, specular=True, specular_model=model, shading=shading
    )
    grad, numeric, flat = _gradient_and_central_differences(lf.shade, gbuffer, rig, material, effects, 1e-6)
    assert flat.dtype == jnp.float64
    scale = np.abs(numeric).max()
    assert_close(grad, numeric, rtol=1e-5, atol=1e-7 * scale, what="d loss / d (rig, material)")
    # Every parameter matters here: a gradient that is identically zero would point at a missing term.
    assert np.count_nonzero(np.abs(numeric) > 1e-9 * scale) == flat.size


# Hard points. One surface point at the origin with N = +z, seen along V, lit by a rig of fixed structure
# (ambient, directional, point, area); a case changes only *values* (view, light parameters, shininess), so
# all cases share one compiled program per specular model and precision. Angles are measured from N.
def _unit_at(degrees, azimuth=0.0):
    a, b = np.deg2rad(degrees), np.deg2rad(azimuth)
    return np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)])


HARD_DEFAULTS = dict(
    view=_unit_at(10),
    direction=_unit_at(40, 180),
    position=(0.5, 0.4, 2.0),
    area_normal=(0.0, -0.3, -1.0),
    area_size=(0.5, 0.5),
    shininess=25.0,
    ambient=0.1,
)
# name: (overrides of HARD_DEFAULTS, central differences valid (smooth there), float32 value rtol). float32
# x^n has a relative error ~ n * eps, hence ~1e-3 at n = 1e4.
HARD_CASES = {
    "grazing-light-89.9": (dict(view=_unit_at(20), direction=_unit_at(89.9, 180)), True, 1e-4),
    "grazing-view-89.9": (dict(view=_unit_at(89.9), direction=_unit_at(30, 180)), True, 1e-4),
    "mirror-n1": (dict(view=_unit_at(30), direction=_unit_at(30, 180), shininess=1.0), True, 1e-4),
    "mirror-n1e4": (dict(view=_unit_at(30), direction=_unit_at(30, 180), shininess=1e4), True, 2e-3),
    "near-mirror-n1e4": (dict(view=_unit_at(30.4), direction=_unit_at(30, 180), shininess=1e4), True, 3e-3),
    "light-behind": (dict(direction=(0.0, 0.0, -1.0), position=(0.0, 0.0, -1.0)), True, 1e-4),
    "zero-ambient": (dict(ambient=0.0), True, 1e-4),
    "zero-direction": (dict(direction=(0.0, 0.0, 0.0)), False, 1e-4),
    "light-opposite-view": (dict(view=_unit_at(60), direction=-_unit_at(60)), False, 1e-4),
    # Singular (distance 0, 1 / 0): lightfit's fallback is "no contribution"; the reference skips that light.
    "point-at-surface": (dict(position=(0.0, 0.0, 0.0)), False, 1e-4),
    "area-zero-normal": (dict(area_normal=(0.0, 0.0, 0.0)), False, 1e-4),
    "area-zero-size": (dict(area_size=(0.0, 0.0)), False, 1e-4),
}


def _hard_case(case, dtype):
    """``(surface, rig, material)`` for a hard case, in ``dtype``."""
    values = {**HARD_DEFAULTS, **HARD_CASES[case][0]}

    def arr(x):
        return jnp.asarray(np.asarray(x, dtype=np.float64), dtype)

    surface = lf.Surface(
        position=arr([(0.0, 0.0, 0.0)]),
        normal=arr([(0.0, 0.0, 1.0)]),
        albedo=arr([(0.9, 0.8, 0.7)]),
        view_dir=arr([values["view"]]),
    )
    rig = lf.LightRig(
        [
            lf.DirectionalLight(direction=arr(values["direction"]), intensity=arr(0.8)),
            lf.PointLight(
                position=arr(values["position"]), intensity=arr(2.0), attenuation=arr((0.0, 0.0, 1.0))
            ),
            lf.AreaLight(
                center=arr((0.0, 0.6, 1.5)),
                normal=arr(values["area_normal"]),
                size=arr(values["area_size"]),
                intensity=arr(1.5),
                samples_per_side=2,
            ),
        ],
        lf.AmbientLight(arr(values["ambient"])),
    )
    material = lf.Material(ka=arr(0.2), kd=arr(0.7), ks=arr(0.5), shininess=arr(values["shininess"]))
    return surface, rig, material


HARD_EFFECTS = {
    model: lf.Effects(light_kinds=("directional", "point", "area"), specular=True, specular_model=model)
    for model in ("phong", "blinn")
}


@jit(static_argnames="effects")
def _radiance_and_gradient(surface, rig, material, effects):
    def total(r, m):
        radiance = lf.shade_surface(surface, r, m, effects)
        return jnp.sum(radiance), radiance

    (_, radiance), grads = jax.value_and_grad(total, argnums=(0, 1), has_aux=True)(rig, material)
    return radiance, grads


@pytest.mark.parametrize("model", ["phong", "blinn"])
@pytest.mark.parametrize("case", list(HARD_CASES))
def test_gradients_finite_at_hard_points(case, model, assert_close):
    """float32, the library's working precision: values match the reference, gradients are finite."""
    surface, rig, material = _hard_case(case, jnp.float32)
    effects = HARD_EFFECTS[model]
    radiance, grads = _radiance_and_gradient(surface, rig, material, effects)
    leaves = jax.tree_util.tree_leaves(grads)
    assert len(leaves) == 14 and all(bool(jnp.all(jnp.isfinite(g))) for g in leaves), f"non-finite: {grads}"
    reference_rig = rig
    if case == "point-at-surface":
        reference_rig = lf.LightRig([rig.lights[0], rig.lights[2]], rig.ambient)
    expected = reference_radiance(surface, reference_rig, material, effects)
    assert_close(radiance, expected, rtol=HARD_CASES[case][2], atol=1e-6, what=f"{case} radiance")
    assert_close(
        grads[1].ka,
        np.asarray(surface.albedo[0]) * np.asarray(rig.ambient.intensity),
        rtol=1e-6,
        atol=1e-7,
        what="d/dka = albedo * Ia",
    )


@pytest.mark.parametrize("model", ["phong", "blinn"])
@pytest.mark.parametrize("case", [name for name, c in HARD_CASES.items() if c[1]])
def test_gradients_at_hard_points_match_central_differences(case, model, x64, assert_close):
    surface, rig, material = _hard_case(case, jnp.float64)
    effects = HARD_EFFECTS[model]
    grad, numeric, _ = _gradient_and_central_differences(
        lf.shade_surface, surface, rig, material, effects, 1e-7
    )
    # x^n with n = 1e4 is stiff: central differences lose digits, hence the looser rtol there.
    rtol = 1e-4 if float(material.shininess) > 100 else 1e-5
    atol = 1e-8 * max(1.0, np.abs(numeric).max())
    assert_close(grad, numeric, rtol=rtol, atol=atol, what=f"{case} gradient")
