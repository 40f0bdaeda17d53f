"""The fit engine: its structured Jacobian, compile reuse, gradients through a fit, the search policy and the
defects the one-engine design fixed (each of which failed on the code before it).

Photos: spheres under one directional light + ambient (Phong n = 32 unless a test says otherwise), 40^2-64^2,
float, Gaussian read noise of 1% of the peak with the noise model known, unless a test says otherwise.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lightfit as lf
from lightfit.compiler import jit
from lightfit.engine import misfit_ratio
from lightfit.fitting import prepare
from lightfit.params import Parameterization
from lightfit.problem import residuals, residuals_and_jacobian

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

PHONG = lf.Material(ka=1.0, kd=(0.7, 0.65, 0.6), ks=0.3, shininess=32.0)
DIRECTION = np.array([0.45, 0.55, 0.8]) / np.linalg.norm([0.45, 0.55, 0.8])
TRUTH = lf.LightRig([lf.DirectionalLight(DIRECTION, (0.9, 0.8, 0.7))], lf.AmbientLight((0.05, 0.06, 0.07)))

# Every backend compilation in this process (XLA's own event): the compile-count tests read it.
_COMPILES: list[str] = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kwargs: _COMPILES.append(kwargs.get("fun_name", "?"))
    if event == "/jax/core/compile/backend_compile_duration" else None)


def camera(size=40, eye=(0.0, 0.0, 3.0)):
    return lf.Camera.look_at(eye, width=size, height=size, fov_y_degrees=45)


def photograph(mesh, material, rig, cam, noise_fraction=0.01, seed=0):
    clean = np.asarray(lf.render(lf.Scene(mesh, material, rig=rig), cam))
    sigma = noise_fraction * float(clean.max())
    rng = np.random.default_rng(seed)
    photo = np.clip(clean + rng.normal(0.0, sigma, clean.shape), 0.0, 1.0).astype(np.float32)
    return lf.Observation(cam, photo), lf.NoiseModel(gain=0.0, read_sigma=sigma, bit_depth=32, srgb=False)


@pytest.fixture(scope="module")
def sphere(icosphere):
    return icosphere(subdivisions=3)


JACOBIAN_CASES = {
    # name: (material, rig, shading, free ks/albedo)
    "diffuse": (lf.Material(ka=1.0, kd=0.7, ks=0.0), lf.LightRig([lf.DirectionalLight(DIRECTION, 0.9)],
                                                                   lf.AmbientLight(0.05)), "pixel", False),
    "phong": (PHONG, TRUTH, "pixel", False),
    "free-scales": (PHONG, TRUTH, "pixel", True),
    "point+directional": (PHONG, lf.LightRig([lf.DirectionalLight(DIRECTION, 0.6),
                                               lf.PointLight((-1.6, 1.2, 1.8), 4.0,
                                                             attenuation=(0.2, 0.1, 1.0))],
                                              lf.AmbientLight(0.03)), "pixel", False),
    "area": (lf.Material(ka=1.0, kd=0.7, ks=0.2, shininess=12.0),
             lf.LightRig([lf.AreaLight(center=(1.5, 1.5, 2.5), intensity=6.0, normal=(-1.5, -1.5, -2.5),
                                       size=(0.8, 0.8), samples_per_side=2)], lf.AmbientLight(0.03)),
             "pixel", False),
    "vertex": (PHONG, TRUTH, "vertex", False),
}


@pytest.mark.parametrize("case", list(JACOBIAN_CASES))
def test_structured_jacobian_equals_single_jvps(sphere, case):
    """`residuals_and_jacobian` (analytic intensity/ambient columns, forward mode over each light's own
    geometry and the material: the Jacobian the solver uses) equals single JVPs of the residuals column by
    column, with the clipped-mean noise model (and a robust loss in one case), away from the truth, at 64^2
    (> 2k pixels: with jax 0.10.2 on the CPU, XLA got whole columns of a diffuse Jacobian wrong at this size,
    see `lightfit.numerics.dot`, and LM stopped 7 deg from the optimum)."""
    material, rig, shading, scales = JACOBIAN_CASES[case]
    observation, noise = photograph(sphere, material, rig, camera(64), seed=3)
    effects, free, _ = prepare(sphere, material, initial_rig=rig, shading=shading, fit_ks=scales,
                               fit_albedo_scale=scales)
    problem, _ = lf.build_problem(sphere, material, [observation], effects, lf.Sensor(), noise)
    param = Parameterization.anchored(rig, material, free, problem.length_scale)
    theta = jnp.asarray(np.random.default_rng(1).normal(0.0, 0.05, free.size), problem.observed.dtype)
    robust = "huber" if case == "phong" else None
    r, jacobian = jit(residuals_and_jacobian, static_argnums=(3,))(theta, problem, param, robust)
    args = (problem, param, robust, 3.0)
    np.testing.assert_allclose(np.asarray(r), np.asarray(residuals(theta, args)),
                               rtol=1e-4, atol=1e-3)  # whitened: 1e-3 noise standard deviations
    single = jit(lambda t, e: jax.jvp(lambda q: residuals(q, args), (t,), (e,))[1])
    for column, name in enumerate(free.names()):
        expected = np.asarray(single(theta, jnp.zeros_like(theta).at[column].set(1.0)))
        scale = np.abs(expected).max() + 1e-30
        assert np.abs(np.asarray(jacobian)[:, column] - expected).max() < 1e-3 * scale, (case, name)


def test_misfit_ratio_tells_noise_from_misfit(sphere):
    """Without a noise model the misfit ratio is ~1 for residuals that are noise and large for a smooth
    misfit (a light 20 deg off); with one it is the reduced chi-square."""
    observation, noise = photograph(sphere, PHONG, TRUTH, camera(64), seed=4)
    effects, free, _ = prepare(sphere, PHONG, kinds=("directional",))
    unknown, _ = lf.build_problem(sphere, PHONG, [observation], effects, lf.Sensor(), None)
    known, _ = lf.build_problem(sphere, PHONG, [observation], effects, lf.Sensor(), noise)
    tilted = np.cos(np.radians(20)) * DIRECTION + np.sin(np.radians(20)) * np.array([1.0, 0.0, 0.0])
    wrong = lf.LightRig([lf.DirectionalLight(tilted, (0.9, 0.8, 0.7))], TRUTH.ambient)
    ratios = {}
    for label, problem in (("unknown", unknown), ("known", known)):
        for name, rig in (("truth", TRUTH), ("wrong", wrong)):
            param = Parameterization.anchored(rig, PHONG, free, problem.length_scale)
            r = residuals(param.zeros(), (problem, param, None, 3.0))
            ratios[label, name] = float(misfit_ratio(problem, r, free.size))
    assert 0.8 < ratios["unknown", "truth"] < 1.25 and 0.8 < ratios["known", "truth"] < 1.25, ratios
    assert ratios["unknown", "wrong"] > 10 and ratios["known", "wrong"] > 10, ratios


def test_easy_capture_costs_one_solve_and_matches_a_full_search(sphere):
    """An easy capture stops after the best-scored start (its fit is adequate), and gives the same answer as
    solving every start of the search would (the forced search: ``search_misfit`` tiny). The acceptance
    levels are inputs of the engine program, not its key: the forced search and a fit with an acceptance
    level the data fail (``accept_chi2`` 0.5: inadequate, not a success) compile no engine program. Nor does
    the noise model's encoding: the same float photo with an sRGB noise model (no quantization step, so the
    same weights) reuses the program and gives the same chi-square."""
    observation, noise = photograph(sphere, PHONG, TRUTH, camera(), seed=5)

    def fit(options, noise=noise):
        before = len(_COMPILES)
        result = lf.fit_observations(sphere, PHONG, [observation], kinds=("directional",), noise=noise,
                                     options=options)
        return result, [name for name in _COMPILES[before:] if "fit_program" in name]

    quick, _ = fit(lf.FitOptions())
    full, compiled_full = fit(lf.FitOptions(search_misfit=1e-6))
    # (search_turns=0: a fit that is not a success is otherwise fitted again with the search grid turned,
    # each turn a program of its own, `lightfit.fitting._turned_searches`)
    strict, compiled_strict = fit(lf.FitOptions(accept_chi2=0.5, search_turns=0))
    encoded, compiled_encoded = fit(lf.FitOptions(), dataclasses.replace(noise, srgb=True))
    assert encoded.success and encoded.chi2 == pytest.approx(quick.chi2, rel=1e-5)
    assert compiled_encoded == [], compiled_encoded
    assert quick.success and full.success
    assert quick.starts == 1 and full.starts == 2 * lf.FitOptions().n_starts  # with the reserve
    assert quick.chi2 == pytest.approx(full.chi2, rel=1e-4)
    assert lf.angle_between_deg(quick.rig.lights[0].direction, full.rig.lights[0].direction) \
        < 0.1 * quick.direction_std_deg[0]
    assert not strict.success and "inadequate" in strict.status
    assert strict.chi2 == pytest.approx(quick.chi2, rel=1e-4)
    assert compiled_full == [] and compiled_strict == [], (compiled_full, compiled_strict)


def test_new_pixel_count_in_the_same_bucket_compiles_nothing(sphere):
    """A second capture with another number of object pixels in the same pixel bucket (a slightly larger
    object, 40^2: 912 and 968 pixels, both in the 1024 bucket) reuses every compiled program of the whole
    fit (rasterize, build, engine, result), and a fit with the convergence history recorded (for plots) runs
    the same programs: the default solver keeps its history as it steps. (40^2, the size of this module's
    other fits and in the smallest bucket, so the engine programs are shared with them and with other
    modules' fits.)"""
    cam = camera()
    small = lf.Mesh.from_arrays(np.asarray(sphere.vertices), np.asarray(sphere.faces),
                                vertex_normals=np.asarray(sphere.vertex_normals))
    large = lf.Mesh.from_arrays(1.03 * np.asarray(sphere.vertices), np.asarray(sphere.faces),
                                vertex_normals=np.asarray(sphere.vertex_normals))
    effects, _, _ = prepare(small, PHONG, kinds=("directional",))
    sizes = [lf.build_problem(mesh, PHONG, [photograph(mesh, PHONG, TRUTH, cam)[0]], effects, lf.Sensor())[0]
             for mesh in (small, large)]
    assert sizes[0].num_used < sizes[1].num_used and sizes[0].num_pixels == sizes[1].num_pixels  # same bucket
    fits = []
    for options in (lf.FitOptions(), lf.FitOptions(record_history=True)):
        for mesh, seed in ((small, 6), (large, 7), (small, 8)):
            observation, noise = photograph(mesh, PHONG, TRUTH, cam, seed=seed)
            before = len(_COMPILES)
            result = lf.fit_observations(mesh, PHONG, [observation], kinds=("directional",), noise=noise,
                                         options=options)
            fits.append((options.record_history, mesh is large, len(_COMPILES) - before, result))
    assert all(result.success for *_, result in fits)
    counts = [f[2] for f in fits]
    # The program may come compiled from this module's earlier 40^2 fits (fits[0] may compile); nothing
    # compiles again, for the other captures or with the history recorded.
    assert counts[1:] == [0] * 5, counts
    assert fits[0][3].history is None and all(f[3].history is None for f in fits[:3])
    for _, _, _, result in fits[3:]:
        assert len(result.history) >= 2 and result.history[-1] == pytest.approx(result.cost, rel=1e-3)


def test_history_is_the_final_solve(sphere):
    """The recorded history is the solve that produced the answer: it ends at the result's cost, and with shot
    noise (re-weighting) it is the re-weighted solve, which starts at the first solution (the old replay
    started from the closed-form start on the re-weighted problem)."""
    cam = camera()
    clean = np.asarray(lf.render(lf.Scene(sphere, PHONG, rig=TRUTH), cam))
    rng = np.random.default_rng(9)
    gain, read = 2e-4, 2e-3
    photo = np.clip(rng.poisson(clean / gain) * gain + rng.normal(0.0, read, clean.shape), 0.0, 1.0)
    noise = lf.NoiseModel(gain=gain, read_sigma=read, bit_depth=32, srgb=False)
    options = lf.FitOptions(record_history=True)
    result = lf.fit_observations(sphere, PHONG, [lf.Observation(cam, photo.astype(np.float32))],
                                 kinds=("directional",), noise=noise, options=options)
    assert result.success
    history = result.history
    assert np.all(np.isfinite(history)) and len(history) >= 2
    assert history[-1] == pytest.approx(result.cost, rel=1e-3)
    assert history[0] < 1.2 * history[-1]  # the re-weighted solve starts at the solution
    assert len(history) - 1 < result.steps  # the first solve's steps are counted in result.steps too


def test_fixed_zero_ambient_without_a_guess(sphere):
    """``ambient=False`` and no initial guess on a photo without ambient light: the fit recovers the light
    (the old candidates were scored against an ambient of 1.0 and the fit ended 90 deg off, 'converged')."""
    matte = lf.Material(ka=1.0, kd=0.7, ks=0.0)
    rig = lf.LightRig([lf.DirectionalLight(DIRECTION, 0.9)], lf.AmbientLight(0.0))
    observation, noise = photograph(sphere, matte, rig, camera(), seed=10)
    result = lf.fit_observations(sphere, matte, [observation], kinds=("directional",), noise=noise,
                                 ambient=False)
    assert result.success, result.status
    assert "ambient.intensity.r" not in result.names
    angle = float(lf.angle_between_deg(result.rig.lights[0].direction, DIRECTION))
    assert angle < 4 * result.direction_std_deg[0]
    np.testing.assert_allclose(np.asarray(result.rig.lights[0].intensity), 0.9, rtol=0.03)
    assert 0.8 < result.reduced_chi2 < 1.25


def test_every_path_keeps_the_capture_light_templates(tmp_path):
    """An area light given in scene.json by its kind and a 3x3 sample grid only (no initial guess) is fitted
    with that grid by `fit`, `fit(per_image=True)` and `fit_captures` (the batch paths used the default
    4x4). (3x3 and the default options: the program of tests/test_hard_cases.py's area light.)"""
    from data_synth.suite import get_spec, write_spec
    from lightfit.capture import LightSpec, read_capture

    folder = tmp_path / "capture"
    write_spec(get_spec("easy_sphere").replace(size=32), folder)
    capture = dataclasses.replace(read_capture(folder),
                                  rig_spec=(LightSpec("area", None, samples_per_side=3),))
    single = lf.fit(capture)
    per_image = lf.fit(capture, per_image=True)
    (batched,) = lf.fit_captures([capture])
    for result in (single, per_image[0], batched):
        assert result.rig.lights[0].samples_per_side == 3
    assert batched.chi2 == pytest.approx(single.chi2, rel=1e-5)


def test_gradient_through_a_fit_matches_central_differences(sphere, x64):
    """``jax.grad`` of a fitted intensity (and shininess) with respect to the observations, through the
    implicit function theorem at the optimum (`lightfit.solve_rig`), equals a central difference of whole
    fits along a random perturbation of the photo (40^2, float64, tight tolerances). Before, the solver's
    custom JVP dropped the problem's tangents and the gradient was silently zero."""
    mesh = lf.Mesh.from_arrays(np.asarray(sphere.vertices, np.float64), np.asarray(sphere.faces),
                               vertex_normals=np.asarray(sphere.vertex_normals, np.float64))
    material = lf.Material(ka=1.0, kd=(0.7, 0.65, 0.6), ks=0.3, shininess=32.0)
    truth = lf.LightRig([lf.DirectionalLight(DIRECTION, (0.9, 0.8, 0.7))],
                        lf.AmbientLight((0.05, 0.06, 0.07)))
    observation, noise = photograph(mesh, material, truth, camera(), seed=11)
    effects, free, _ = prepare(mesh, material, kinds=("directional",))
    problem, _ = lf.build_problem(mesh, material, [observation], effects, lf.Sensor(), noise)
    template = lf.fitting.template_rig(free.kinds, initial_rig=truth)
    options = lf.FitOptions(rtol=1e-10, atol=1e-10, n_starts=1)

    def fitted(observed):
        rig, fitted_material = lf.solve_rig(problem.with_observed(observed), free, options=options,
                                            template=template, use_start=True, noise=noise)
        return rig.lights[0].intensity[0] + 1e-3 * fitted_material.shininess

    # One compiled program (a whole float64 fit and its implicit derivative) serves the gradient and both
    # fits of the central difference.
    value_and_gradient = jit(jax.value_and_grad(fitted))
    _, gradient = value_and_gradient(problem.observed)
    rng = np.random.default_rng(12)
    direction = jnp.asarray(rng.normal(0.0, noise.read_sigma,
                                       problem.observed.shape)) * problem.valid[:, None]
    step = 0.5
    central = (value_and_gradient(problem.observed + step * direction)[0]
               - value_and_gradient(problem.observed - step * direction)[0]) / (2 * step)
    analytic = float(jnp.sum(gradient * direction))
    assert abs(float(central)) > 1e-6  # the perturbation moves the fit: the comparison is not 0 == 0
    assert analytic == pytest.approx(float(central), rel=2e-3)
    assert float(jnp.max(jnp.abs(gradient[problem.num_used:]))) == 0.0  # padding rows carry no information
