"""Recovery accuracy of the inverse fit, with the noise level and resolution stated in each test.

Photos are synthesized with lightfit's own forward model plus Gaussian read noise of standard deviation
``sigma`` (stated as a fraction of the image's peak value), clipped to [0, 1], float (no quantization), and
fitted with the noise model known unless a test says otherwise.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import lightfit as lf
from lightfit.engine import solve_many, solve_starts
from lightfit.fitting import FitOptions, prepare
from lightfit.params import Parameterization
from lightfit.result import status_text

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def angle_deg(a, b) -> float:
    return float(lf.angle_between_deg(a, b))


def stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


@pytest.fixture(scope="module")
def sphere():
    return lf.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=4, radius=1.0))


def camera(size, eye=(0.0, 0.0, 3.0)):
    return lf.Camera.look_at(eye, width=size, height=size, fov_y_degrees=45)


def photograph(mesh, material, rig, cameras, noise_fraction, seed=0):
    """Noisy linear photos and the noise model: Gaussian read noise, sigma = fraction of the peak."""
    clean = [np.asarray(lf.render(lf.Scene(mesh, material, rig=rig), cam)) for cam in cameras]
    sigma = noise_fraction * max(float(img.max()) for img in clean)
    rng = np.random.default_rng(seed)
    photos = [np.clip(img + rng.normal(0.0, sigma, img.shape), 0.0, 1.0).astype(np.float32) for img in clean]
    noise = lf.NoiseModel(gain=0.0, read_sigma=sigma, bit_depth=32, srgb=False)
    return [lf.Observation(cam, photo, name=f"view{i}")
            for i, (cam, photo) in enumerate(zip(cameras, photos, strict=True))], noise


PHONG = lf.Material(ka=1.0, kd=(0.7, 0.65, 0.6), ks=0.3, shininess=32.0)
DIRECTION = unit([0.45, 0.55, 0.8])


def test_single_directional_light_recovered_from_default_init(sphere):
    """1 directional + ambient + Phong (n = 32), 40^2 (~900 object pixels), sigma = 1% of peak, starting from
    the closed-form initialization with n far off: the reported standard errors are those of this resolution
    (direction < 0.1 deg, intensities < 0.4%, n < 1.5%; at 128^2 the direction's is 0.023 deg) and every
    estimate is within 4 of them of the truth. (40^2 is in the smallest pixel bucket: the compiled program
    is shared with this module's other one-view fits and with other modules'.)"""
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, (0.9, 0.8, 0.7))],
                        lf.AmbientLight((0.05, 0.06, 0.07)))
    observations, noise = photograph(sphere, PHONG, truth, [camera(40)], 0.01)
    start_material = lf.Material(ka=1.0, kd=PHONG.kd, ks=0.3, shininess=10.0)  # n starts far from the truth
    result = lf.fit_observations(sphere, start_material, observations, kinds=("directional",), noise=noise)
    assert result.success, result.status
    light = result.rig.lights[0]
    std = dict(zip(result.names, result.std, strict=True))
    assert result.direction_std_deg[0] < 0.1
    assert angle_deg(light.direction, DIRECTION) < 4 * result.direction_std_deg[0]
    for name, fitted, true in (("lights[0].intensity", light.intensity, (0.9, 0.8, 0.7)),
                               ("ambient.intensity", result.rig.ambient.intensity, (0.05, 0.06, 0.07))):
        for channel, value, expected in zip("rgb", np.asarray(fitted), true, strict=True):
            error = std[f"{name}.{channel}"]
            assert abs(value - expected) < 4 * error, (name, channel, value, error)
    relative = [std[f"lights[0].intensity.{c}"] / t for c, t in zip("rgb", (0.9, 0.8, 0.7), strict=True)]
    assert max(relative) < 0.004
    n = float(result.material.shininess)
    assert std["material.shininess"] < 0.015 * 32.0 and abs(n - 32.0) < 4 * std["material.shininess"]
    assert 0.9 < result.reduced_chi2 < 1.1
    assert result.flags == ()


def test_directional_plus_point_light(sphere):
    """Directional + point light + ambient, two views of 24^2 (~650 object pixels: the smallest pixel bucket,
    whose directional + point program the search tests share), sigma = 0.5% of peak, default search:
    direction < 1 deg, point position < 5% of its distance, intensities < 5% (reported standard errors:
    0.1 deg, 0.003 scene units, 0.2% and 0.5%)."""
    point_position = np.array([-1.6, 1.2, 1.8])
    truth = lf.LightRig([lf.DirectionalLight(unit([0.7, 0.2, 0.7]), 0.6),
                         lf.PointLight(point_position, 4.0)], lf.AmbientLight(0.03))
    cams = [camera(24, (0.0, 0.0, 3.0)), camera(24, (-1.5, 0.5, 2.6))]
    observations, noise = photograph(sphere, PHONG, truth, cams, 0.005, seed=1)
    result = lf.fit_observations(sphere, PHONG, observations, kinds=("directional", "point"), noise=noise)
    assert result.success, result.status
    directional, point = result.rig.lights
    assert angle_deg(directional.direction, truth.lights[0].direction) < 1.0
    assert np.linalg.norm(np.asarray(point.position) - point_position) < 0.05 * np.linalg.norm(point_position)
    np.testing.assert_allclose(np.asarray(directional.intensity), 0.6, rtol=0.05)
    np.testing.assert_allclose(np.asarray(point.intensity), 4.0, rtol=0.05)


def test_area_light(sphere):
    """Area light (0.8 x 0.8, 3x3 samples: the hard cases' grid, so the compiled program is shared) + ambient,
    40^2, sigma = 0.5% of peak, size and normal known from the initial guess: center within 0.1 scene radii,
    radiance within 5%."""
    normal = unit([-1.0, -1.0, -1.0])
    true_light = lf.AreaLight(center=(1.5, 1.5, 1.5), normal=normal, size=(0.8, 0.8), intensity=6.0,
                              samples_per_side=3)
    truth = lf.LightRig([true_light], lf.AmbientLight(0.04))
    observations, noise = photograph(sphere, PHONG, truth, [camera(40)], 0.005, seed=2)
    guess = lf.LightRig([lf.AreaLight(center=(1.2, 1.8, 1.2), normal=normal, size=(0.8, 0.8), intensity=3.0,
                                      samples_per_side=3)], lf.AmbientLight(0.02))
    result = lf.fit_observations(sphere, PHONG, observations, initial_rig=guess, noise=noise)
    assert result.success, result.status
    fitted = result.rig.lights[0]
    assert np.linalg.norm(np.asarray(fitted.center) - np.asarray(true_light.center)) < 0.1
    np.testing.assert_allclose(np.asarray(fitted.intensity), 6.0, rtol=0.05)


def test_multi_view_beats_single_view(sphere):
    """The same light seen from 3 views (24^2 each, sigma = 2% of peak; one view or three fill the smallest
    pixel bucket) is better determined than from one: the reported direction and shininess standard errors
    shrink."""
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, 0.8)], lf.AmbientLight(0.05))
    cams = [camera(24, (0.0, 0.0, 3.0)), camera(24, (2.1, 0.3, 2.1)), camera(24, (-2.1, 0.6, 2.0))]
    observations, noise = photograph(sphere, PHONG, truth, cams, 0.02, seed=3)
    single = lf.fit_observations(sphere, PHONG, observations[:1], kinds=("directional",), noise=noise)
    multi = lf.fit_observations(sphere, PHONG, observations, kinds=("directional",), noise=noise)
    assert single.success and multi.success
    assert multi.direction_std_deg[0] < 0.8 * single.direction_std_deg[0]
    n = multi.names.index("material.shininess")
    assert multi.std[n] < single.std[n]
    assert angle_deg(multi.rig.lights[0].direction, DIRECTION) < 4 * multi.direction_std_deg[0]


def test_diffuse_only_scene_holds_shininess(sphere):
    """ks = 0 (diffuse only), 40^2, sigma = 1% of peak: shininess is reported as not identifiable and held,
    no NaN anywhere, and the light is still recovered."""
    matte = lf.Material(ka=1.0, kd=0.7, ks=0.0, shininess=20.0)
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, 0.9)], lf.AmbientLight(0.05))
    observations, noise = photograph(sphere, matte, truth, [camera(40)], 0.01, seed=4)
    result = lf.fit_observations(sphere, matte, observations, kinds=("directional",), noise=noise)
    assert result.success
    assert "material.shininess" not in result.names
    assert any("shininess is not identifiable" in text for text in result.held)
    for array in (result.values, result.std, result.covariance, result.correlation):
        assert np.all(np.isfinite(array))
    assert angle_deg(result.rig.lights[0].direction, DIRECTION) < 0.5
    np.testing.assert_allclose(np.asarray(result.rig.lights[0].intensity), 0.9, rtol=0.02)
    assert "shininess" in lf.fit_report(result)


def test_diffuse_only_solve_from_ten_degrees_off_reaches_the_truth(sphere):
    """ks = 0, 128^2, sigma = 1% of peak, a start 10 deg off with intensities x1.25 and ambient / 1.25:
    one LM solve ends converged within 0.05 deg of the truth (it stopped at 7 deg with the miscompiled
    Jacobian)."""
    matte = lf.Material(ka=1.0, kd=0.7, ks=0.0)
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, 0.9)], lf.AmbientLight(0.05))
    observations, noise = photograph(sphere, matte, truth, [camera(128)], 0.01, seed=12)
    effects, free, _ = prepare(sphere, matte, kinds=("directional",))
    problem, _ = lf.build_problem(sphere, matte, observations, effects, lf.Sensor(), noise)
    axis = unit(np.cross(DIRECTION, [0.0, 0.0, 1.0]))
    tilt = np.radians(10.0)
    turned = DIRECTION * np.cos(tilt) + np.cross(axis, DIRECTION) * np.sin(tilt)
    start = lf.LightRig([lf.DirectionalLight(turned, 0.9 * 1.25)], lf.AmbientLight(0.05 / 1.25))
    param = Parameterization.anchored(start, matte, free, problem.length_scale)
    params, theta, cost, status, steps = solve_starts(problem, stack([param]), FitOptions(n_starts=1))
    rig, _ = jax.tree_util.tree_map(lambda x: x[0], params).unpack(theta[0])
    assert int(status[0]) == 0, status_text(int(status[0]))
    assert angle_deg(rig.lights[0].direction, DIRECTION) < 0.05


@pytest.mark.parametrize("solver", ["bfgs"])  # gn and dogleg: tests/slow/test_solvers_all.py
def test_solvers_reach_the_lm_solution(sphere, solver):
    """Every solver reaches LM's optimum (40^2, sigma = 1% of peak) from the same start. CI checks BFGS, the
    solver least like LM (no linear system); Dogleg runs in CI in tests/test_repeatability.py."""
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, 0.8)], lf.AmbientLight(0.05))
    observations, noise = photograph(sphere, PHONG, truth, [camera(40)], 0.01, seed=5)
    reference = lf.fit_observations(sphere, PHONG, observations, kinds=("directional",), noise=noise)
    other = lf.fit_observations(sphere, PHONG, observations, kinds=("directional",), noise=noise,
                                options=FitOptions(solver=solver, max_steps=400 if solver == "bfgs" else 100))
    assert other.success, other.status
    assert angle_deg(other.rig.lights[0].direction, reference.rig.lights[0].direction) \
        < 0.1 * reference.direction_std_deg[0] + 1e-3
    assert other.chi2 == pytest.approx(reference.chi2, rel=1e-4)


def test_robust_loss_resists_unmodelled_shadow(sphere):
    """A dark band (an unmodelled cast shadow over 6% of the object) biases least squares; Huber reduces the
    direction error (40^2, sigma = 1% of peak)."""
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, 0.8)], lf.AmbientLight(0.05))
    observations, noise = photograph(sphere, PHONG, truth, [camera(40)], 0.01, seed=6)
    photo = observations[0].pixels.copy()
    photo[15:18, 12:28] *= 0.2
    shadowed = [lf.Observation(observations[0].camera, photo)]
    plain = lf.fit_observations(sphere, PHONG, shadowed, kinds=("directional",), noise=noise)
    robust = lf.fit_observations(sphere, PHONG, shadowed, kinds=("directional",), noise=noise,
                                 options=FitOptions(robust="huber"))
    assert robust.success
    assert angle_deg(robust.rig.lights[0].direction, DIRECTION) < angle_deg(plain.rig.lights[0].direction,
                                                                            DIRECTION)
    assert any("reduced chi-square" in text for text in plain.flags)  # the report says the model misfits


def test_srgb_8bit_with_shot_noise(sphere):
    """An 8-bit sRGB photo with shot + read noise (gain 2e-4, read 2e-3 of full scale), 40^2, compared in the
    linear domain with per-pixel variances: direction within 4 reported standard errors (< 0.1 deg),
    reduced chi-square near 1."""
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, 0.8)], lf.AmbientLight(0.05))
    cam = camera(40)
    clean = np.asarray(lf.render(lf.Scene(sphere, PHONG, rig=truth), cam))
    rng = np.random.default_rng(7)
    gain, read = 2e-4, 2e-3
    linear = rng.poisson(clean / gain) * gain + rng.normal(0.0, read, clean.shape)
    encoded = np.round(np.asarray(lf.linear_to_srgb(np.clip(linear, 0.0, 1.0))) * 255.0) / 255.0
    noise = lf.NoiseModel(gain=gain, read_sigma=read, bit_depth=8, srgb=True)
    result = lf.fit_observations(sphere, PHONG, [lf.Observation(cam, encoded.astype(np.float32))],
                                 kinds=("directional",), noise=noise, sensor=lf.Sensor(srgb=True))
    assert result.success
    assert result.direction_std_deg[0] < 0.1
    assert angle_deg(result.rig.lights[0].direction, DIRECTION) < 4 * result.direction_std_deg[0]
    assert 0.8 < result.reduced_chi2 < 1.25


def test_report_and_json(sphere):
    """The text report names every parameter; the JSON is valid, finite and round-trips the rig."""
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, 0.8)], lf.AmbientLight(0.05))
    observations, noise = photograph(sphere, PHONG, truth, [camera(40)], 0.01, seed=8)
    result = lf.fit_observations(sphere, PHONG, observations, kinds=("directional",), noise=noise)
    text = lf.fit_report(result, truth=truth)
    for heading in ("[[Fit Statistics]]", "[[Lights]]", "reduced chi-square", "direction error"):
        assert heading in text
    data = json.loads(json.dumps(lf.result_to_json(result), allow_nan=False))
    assert data["status"] == "converged" and data["success"] is True
    assert set(data["parameters"]) == set(result.names)
    from lightfit.capture import rig_from_json

    rig = rig_from_json(data["rig"])
    assert angle_deg(rig.lights[0].direction, result.rig.lights[0].direction) < 1e-4


def test_monte_carlo_calibration(sphere):
    """50 replicates, 48^2, sigma = 2% of peak, one directional light + ambient + Phong: the empirical spread
    of the estimates matches the reported standard errors (ratio in [0.7, 1.4]) and the Cramér–Rao bound
    (within 1.3x). Solved as one vmapped batch from the truth, so only the noise differs."""
    replicates = 50
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, (0.8, 0.7, 0.6))], lf.AmbientLight(0.05))
    cam = camera(48)
    clean = np.asarray(lf.render(lf.Scene(sphere, PHONG, rig=truth), cam))
    sigma = 0.02 * float(clean.max())
    noise = lf.NoiseModel(gain=0.0, read_sigma=sigma, bit_depth=32, srgb=False)
    effects, free, _ = prepare(sphere, PHONG, kinds=("directional",))
    base, _ = lf.build_problem(sphere, PHONG, [lf.Observation(cam, clean.astype(np.float32))], effects,
                               lf.Sensor(), noise)
    rng = np.random.default_rng(9)
    problems = [base.with_observed(base.observed + jnp.asarray(rng.normal(0.0, sigma, base.observed.shape),
                                                                base.observed.dtype))
                for _ in range(replicates)]
    anchor = Parameterization.anchored(truth, PHONG, free, base.length_scale)
    params, theta, _, status, steps = solve_many(stack(problems), stack([anchor] * replicates), FitOptions())
    assert np.all(np.asarray(status) == 0)
    bound = lf.cramer_rao_bound(base, free, truth, PHONG, noise)

    basis = np.asarray(anchor.bases[0], np.float64)  # tangent axes at the true direction
    tilts, intensities, reported_angle, reported_intensity = [], [], [], []
    from lightfit.uncertainty import assess

    for i in range(replicates):
        param = jax.tree_util.tree_map(lambda x, at=i: x[at], params)
        rig, material = param.unpack(theta[i])
        error = np.asarray(rig.lights[0].direction, np.float64) - DIRECTION
        tilts.append(np.degrees(basis @ error))
        intensities.append(np.asarray(rig.lights[0].intensity))
        result = assess(problems[i], free, rig, material, options=FitOptions(), status_index=0, steps=0,
                        starts=1, start_time=0.0)
        reported_angle.append(result.direction_std_deg[0])
        reported_intensity.append(result.std[result.names.index("lights[0].intensity.r")])
    tilts, intensities = np.asarray(tilts), np.asarray(intensities)
    empirical_angle = float(np.sqrt(np.mean(np.sum(tilts ** 2, axis=1))))  # RMS angular error
    ratio_angle = empirical_angle / float(np.mean(reported_angle))
    ratio_intensity = float(np.std(intensities[:, 0], ddof=1)) / float(np.mean(reported_intensity))
    assert 0.7 < ratio_angle < 1.4, ratio_angle
    assert 0.7 < ratio_intensity < 1.4, ratio_intensity
    crlb_angle = bound.direction_std_deg[0]
    crlb_intensity = bound.std[bound.names.index("lights[0].intensity.r")]
    assert empirical_angle ** 2 < 1.3 * crlb_angle ** 2
    assert np.var(intensities[:, 0], ddof=1) < 1.3 * crlb_intensity ** 2
