"""SH environment light: irradiance and specular against independent quadrature over the sphere, order 0 as
the constant ambient, traced only when present, gradients against finite differences, formats."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lightfit as lf
from lightfit import sh
from lightfit.compiler import jit


def sphere_quadrature(n_theta: int = 96, n_phi: int = 192) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre in cos(theta) x uniform phi about world z: unit directions (N, 3) and weights (N,)
    summing to 4 pi. Independent of `lightfit.sh`'s lat-long grid (another axis, another rule)."""
    u, w = np.polynomial.legendre.leggauss(n_theta)
    phi = 2.0 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    cos_t, phi = np.meshgrid(u, phi, indexing="ij")
    sin_t = np.sqrt(1.0 - cos_t ** 2)
    directions = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=-1).reshape(-1, 3)
    weights = np.repeat(w, n_phi) * (2.0 * np.pi / n_phi)
    return directions, weights


def sky(directions: np.ndarray) -> np.ndarray:
    """A smooth, not band-limited environment (RGB radiance): a sun-ish lobe, a sky gradient, a floor."""
    sun = np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])
    lobe = np.exp(4.0 * (directions @ sun - 1.0))
    up = directions[:, 1]
    return (lobe[:, None] * np.array([1.0, 0.9, 0.7]) + (0.3 + 0.2 * up)[:, None] * np.array([0.4, 0.5, 0.8])
            + 0.1 * (up < 0)[:, None])


def random_normals(count: int, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(count, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_basis_is_orthonormal_under_independent_quadrature():
    directions, weights = sphere_quadrature()
    y = sh.basis_np(directions, 2)
    gram = (y * weights[:, None]).T @ y
    np.testing.assert_allclose(gram, np.eye(9), atol=1e-10)


def test_irradiance_of_band_limited_environment_matches_quadrature():
    """For an order-2 environment the SH convolution is exact: compare with integral L max(N.w, 0) dw."""
    rng = np.random.default_rng(1)
    coefficients = rng.normal(size=(9, 3)) * np.array([[1.0]] + [[0.4]] * 3 + [[0.2]] * 5)
    directions, weights = sphere_quadrature(160, 320)  # the clamp's kink needs a fine rule
    radiance = sh.basis_np(directions, 2) @ coefficients
    normals = random_normals(12)
    cosine = np.clip(normals @ directions.T, 0.0, None)  # (12, N)
    expected = cosine @ (radiance * weights[:, None])
    actual = np.asarray(sh.irradiance(jnp.asarray(coefficients, jnp.float32), jnp.asarray(normals,
                                                                                          jnp.float32)))
    np.testing.assert_allclose(actual, expected, rtol=0, atol=2e-4 * np.abs(expected).max())


def test_order2_irradiance_of_smooth_sky_within_a_few_percent():
    """A sky that is not band-limited, projected by quadrature: order-2 irradiance within 3% of the exact
    integral (R&H report ~1% on average for real environments; this sky has a sharper lobe)."""
    directions, weights = sphere_quadrature(128, 256)
    radiance = sky(directions)
    coefficients = sh.basis_np(directions, 2).T @ (radiance * weights[:, None])
    normals = random_normals(40, seed=2)
    exact = np.clip(normals @ directions.T, 0.0, None) @ (radiance * weights[:, None])
    approx = np.asarray(sh.irradiance(jnp.asarray(coefficients), jnp.asarray(normals)))
    assert np.max(np.abs(approx - exact) / exact) < 0.03, np.max(np.abs(approx - exact) / exact)


@pytest.mark.parametrize("shininess", [1.0, 8.0, 40.0])
def test_phong_lobe_constants_match_quadrature(shininess):
    """integral Y_i(w) max(a.w, 0)^n dw = h_l(n) Y_i(a) (Funk-Hecke) for every coefficient."""
    directions, weights = sphere_quadrature(256, 64)
    axis = np.array([0.0, 0.0, 1.0])  # the rule's own axis: exact in phi
    lobe = np.clip(directions @ axis, 0.0, None) ** shininess
    integral = sh.basis_np(directions, 2).T @ (lobe * weights)
    expected = np.asarray(sh.phong_lobe(shininess, 2)) * sh.basis_np(axis, 2)
    np.testing.assert_allclose(integral, expected, atol=2e-5)
    if shininess == 1.0:
        np.testing.assert_allclose(np.asarray(sh.phong_lobe(1.0, 2)), np.asarray(sh.cosine_lobe(2)),
                                   rtol=1e-6)


@pytest.fixture(scope="module")
def sphere_gbuffer(icosphere):
    camera = lf.Camera.look_at((0.3, 0.4, 3.0), width=32, height=32)
    return lf.rasterize(icosphere(3), camera).compact()[0]


def _env(order: int, seed: int = 3) -> lf.SHLight:
    rng = np.random.default_rng(seed)
    n = (order + 1) ** 2
    coefficients = rng.normal(size=(n, 3)) * 0.2
    coefficients[0] = [1.0, 0.9, 0.8]
    return lf.SHLight(coefficients)


def test_shaded_sphere_matches_quadrature_irradiance(sphere_gbuffer, icosphere):
    """The shader's diffuse environment term is kd * albedo * E(N), E from independent quadrature."""
    env = _env(2)
    material = lf.Material(ka=0.0, kd=(0.7, 0.6, 0.5))
    scene = lf.Scene(icosphere(3), material, environment=env)
    effects = lf.Effects.of(scene)
    assert effects.environment == 2 and not effects.ambient
    image = np.asarray(lf.shade(sphere_gbuffer, scene.rig, material, effects))
    pick = np.flatnonzero(np.asarray(sphere_gbuffer.mask))[::5]
    normals = np.asarray(sphere_gbuffer.surface.normal, np.float64)[pick]
    directions, weights = sphere_quadrature(128, 256)
    radiance = sh.basis_np(directions, 2) @ np.asarray(env.coefficients, np.float64)
    expected = (np.clip(normals @ directions.T, 0, None) @ (radiance * weights[:, None])) * [0.7, 0.6, 0.5]
    np.testing.assert_allclose(image[pick], expected, atol=5e-4 * np.abs(expected).max())


def test_environment_specular_matches_quadrature_of_the_phong_lobe(sphere_gbuffer, icosphere):
    """Specular part: ks * integral L(w) max(R_v.w, 0)^n dw (no horizon factor: the documented approximation),
    from quadrature."""
    env = _env(2, seed=4)
    n = 12.0
    with_spec = lf.Material(ka=0.0, kd=0.0, ks=0.5, shininess=n)
    scene = lf.Scene(icosphere(3), with_spec, environment=env)
    effects = lf.Effects.of(scene)
    image = np.asarray(lf.shade(sphere_gbuffer, scene.rig, with_spec, effects))
    surface = sphere_gbuffer.surface
    normal, view = np.asarray(surface.normal, np.float64), np.asarray(surface.view_dir, np.float64)
    mirror = 2.0 * np.sum(normal * view, axis=1, keepdims=True) * normal - view
    mask = np.asarray(sphere_gbuffer.mask)
    pick = np.flatnonzero(mask)[::7]
    directions, weights = sphere_quadrature(192, 256)
    radiance = sh.basis_np(directions, 2) @ np.asarray(env.coefficients, np.float64)
    lobe = np.clip(mirror[pick] @ directions.T, 0.0, None) ** n
    expected = 0.5 * lobe @ (radiance * weights[:, None])
    np.testing.assert_allclose(image[pick], expected, atol=2e-3 * np.abs(expected).max())


def test_order0_equals_constant_ambient(sphere_gbuffer, icosphere):
    """Order 0 with L00 is the ambient Ia with ka * Ia = kd * pi * Y00 * L00 (diffuse, exactly)."""
    material = lf.Material(ka=(0.5, 0.4, 0.3), kd=(0.7, 0.6, 0.5))
    l00 = np.array([0.8, 0.5, 0.3])
    mesh = icosphere(3)
    env_scene = lf.Scene(mesh, material, environment=lf.SHLight(l00[None, :]))
    ia = np.asarray(material.kd) * np.pi * 0.28209479177387814 * l00 / np.asarray(material.ka)
    ambient_scene = lf.Scene(mesh, material, ambient=lf.AmbientLight(ia))
    a = lf.shade(sphere_gbuffer, env_scene.rig, material, lf.Effects.of(env_scene))
    b = lf.shade(sphere_gbuffer, ambient_scene.rig, material, lf.Effects.of(ambient_scene))
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("ks, present, absent", [
    (0.0, {"environment", "diffuse"}, {"specular", "ambient", "directional"}),
    (0.4, {"environment", "diffuse", "specular", "directional"}, {"attenuation"}),
])
def test_environment_traced_only_when_present(sphere_gbuffer, icosphere, ks, present, absent):
    material = lf.Material(ka=0.0, kd=0.7, ks=ks, shininess=10.0)
    lights = [lf.DirectionalLight((0.2, 0.5, 1.0), 0.8)] if ks else []
    scene = lf.Scene(icosphere(3), material, lights, environment=_env(1))
    effects = lf.Effects.of(scene)
    terms = lf.traced_terms(lf.shade, sphere_gbuffer, scene.rig, material, effects)
    assert present <= terms and not (absent & terms), terms
    if not ks:
        assert not ({"pow", "exp", "log"} & lf.traced_primitives(lf.shade, sphere_gbuffer, scene.rig,
                                                                  material, effects))
    plain = lf.Scene(icosphere(3), material, lights, lf.AmbientLight(0.1))
    assert "environment" not in lf.traced_terms(lf.shade, sphere_gbuffer, plain.rig, material,
                                                 lf.Effects.of(plain))


def test_effects_reject_a_rig_of_another_order(sphere_gbuffer, icosphere):
    material = lf.Material(ka=0.0, kd=0.7)
    scene = lf.Scene(icosphere(3), material, environment=_env(2))
    with pytest.raises(lf.InvalidSceneError, match="SH order"):
        lf.shade(sphere_gbuffer, lf.LightRig(environment=_env(1)), material, lf.Effects.of(scene))
    with pytest.raises(lf.InvalidSceneError, match="environment.coefficients"):
        lf.SHLight(np.zeros((5, 3)))


def test_shading_gradients_match_finite_differences(sphere_gbuffer, icosphere, x64):
    """d(image)/d(coefficients) and d(image)/d(shininess) through the environment lobe, vs central
    differences (float64)."""
    env = _env(2, seed=5)
    material = lf.Material(ka=0.0, kd=0.6, ks=0.3, shininess=15.0)
    scene = lf.Scene(icosphere(3), material, environment=env)
    effects = lf.Effects.of(scene)
    gbuffer = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64)
                                     if jnp.issubdtype(x.dtype, jnp.floating) else x, sphere_gbuffer)
    weights = jnp.asarray(np.random.default_rng(0).normal(size=(gbuffer.mask.shape[0], 3)))

    @jit
    def loss(coefficients, shininess):
        mat = lf.Material(ka=0.0, kd=0.6, ks=0.3, shininess=shininess)
        return jnp.sum(weights * lf.shade(gbuffer, lf.LightRig(environment=lf.SHLight(coefficients)), mat,
                                          effects))

    c0 = jnp.asarray(env.coefficients, jnp.float64)
    n0 = jnp.asarray(15.0, jnp.float64)
    grad_c, grad_n = jax.grad(loss, argnums=(0, 1))(c0, n0)
    h = 1e-5
    fd_n = (loss(c0, n0 + h) - loss(c0, n0 - h)) / (2 * h)
    np.testing.assert_allclose(float(grad_n), float(fd_n), rtol=1e-6)
    for index in [(0, 0), (3, 1), (8, 2)]:
        step = jnp.zeros_like(c0).at[index].set(h)
        fd = (loss(c0 + step, n0) - loss(c0 - step, n0)) / (2 * h)
        np.testing.assert_allclose(float(grad_c[index]), float(fd), rtol=1e-6)


# ------------------------------------------------------------------------------------------- formats


def test_latlong_projection_and_render_round_trip():
    """An order-2 environment rendered to a lat-long image and projected back gives its coefficients."""
    coefficients = _env(2, seed=6).coefficients
    image = sh.render_latlong(np.asarray(coefficients), 128)
    assert image.shape == (128, 256, 3)
    np.testing.assert_allclose(sh.project_latlong(image, 2), np.asarray(coefficients), atol=2e-3)
    directions, solid = sh.latlong_directions(4, 8)
    assert np.isclose(solid.sum(), 4 * np.pi, rtol=0.05)
    np.testing.assert_allclose(directions[0, 0, 1], np.cos(np.pi / 8))  # row 0 looks up (+y)
    np.testing.assert_allclose(sh.latlong_directions(3, 3)[0][1, 1], [0.0, 0.0, -1.0], atol=1e-12)  # center
    np.testing.assert_allclose(sh.latlong_directions(3, 4)[0][1, 3], [np.sin(0.75 * np.pi), 0.0,
                                                                      -np.cos(0.75 * np.pi)], atol=1e-12)


def test_arcore_layout_round_trip_and_signs():
    coefficients = np.asarray(_env(2, seed=7).coefficients, np.float64)
    values = sh.to_arcore(coefficients, scale=2.0)
    assert values.shape == (27,)
    np.testing.assert_allclose(values[0:3], 2.0 * coefficients[0])
    np.testing.assert_allclose(values[3:6], -2.0 * coefficients[1])  # (1, -1): Condon-Shortley sign
    np.testing.assert_allclose(values[6:9], 2.0 * coefficients[2])
    np.testing.assert_allclose(sh.from_arcore(values, scale=2.0), coefficients, atol=1e-12)
    # ARCore's evaluation (its sample renderer's factors and polynomial) gives our irradiance / pi.
    factors = np.array([0.282095, -0.325735, 0.325735, -0.325735, 0.273137, -0.273137, 0.078848, -0.273137,
                        0.136569])
    n = random_normals(5, seed=8)
    x, y, z = n.T
    poly = np.stack([np.ones_like(x), y, z, x, x * y, y * z, 3 * z * z - 1, x * z, x * x - y * y], axis=1)
    arcore = poly @ (factors[:, None] * sh.to_arcore(coefficients).reshape(9, 3))
    ours = np.asarray(sh.irradiance(jnp.asarray(coefficients), jnp.asarray(n))) / np.pi
    np.testing.assert_allclose(arcore, ours, rtol=1e-4, atol=1e-5)


def test_rotation_of_coefficients():
    coefficients = np.asarray(_env(2, seed=9).coefficients, np.float64)
    angle = 0.7
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    rotated = sh.rotate(coefficients, rotation)
    w = random_normals(6, seed=10)
    np.testing.assert_allclose(sh.basis_np(w, 2) @ rotated, sh.basis_np(w @ rotation, 2) @ coefficients,
                               atol=1e-10)
    np.testing.assert_allclose(sh.from_arcore(sh.to_arcore(coefficients, world_to_arcore=rotation),
                                              world_to_arcore=rotation), coefficients, atol=1e-10)
