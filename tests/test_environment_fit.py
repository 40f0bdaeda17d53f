"""Fitting an SH environment: the structured Jacobian, recovery of 27 coefficients from multi-view captures
within their reported errors, identifiability flags, the gauge with the ambient, capture JSON and export."""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lightfit as lf
from data_synth import CaptureSpec, build, write_synthesized
from data_synth.environments import from_latlong, scaled_environment, sky_latlong
from data_synth.suite import environment_for
from lightfit import sh
from lightfit.capture import CaptureError, read_capture, read_latlong, write_capture, write_image
from lightfit.compiler import jit
from lightfit.params import FreeParameters, Parameterization
from lightfit.problem import residuals, residuals_and_jacobian
from lightfit.uncertainty import assess

TRUE_COEFFICIENTS = np.concatenate([[[0.9, 0.8, 0.7]], np.random.default_rng(5).normal(size=(8, 3)) * 0.15])


def _photo(mesh, material, rig, camera, sigma=0.005, seed=0):
    clean = np.asarray(lf.render(lf.Scene(mesh, material, rig=rig), camera))
    noisy = clean + np.random.default_rng(seed).normal(0.0, sigma, clean.shape)
    return (lf.Observation(camera, np.clip(noisy, 0.0, 1.0).astype(np.float32)),
            lf.NoiseModel(read_sigma=sigma, bit_depth=32, srgb=False))


def test_structured_jacobian_with_environment_equals_single_jvps(icosphere):
    """Environment columns (closed form) and the shininess column through the environment's specular lobe
    equal single JVPs of the residuals, away from the truth."""
    mesh = icosphere(2)
    material = lf.Material(ka=0.0, kd=0.6, ks=0.3, shininess=20.0)
    rig = lf.LightRig([lf.DirectionalLight((0.4, 0.6, 0.7), 0.7)], environment=lf.SHLight(TRUE_COEFFICIENTS))
    observation, noise = _photo(mesh, material, rig, lf.Camera.look_at((0.0, 0.3, 3.0), width=24, height=24))
    effects, free, held = lf.prepare(mesh, material, initial_rig=rig)
    assert free.environment == 2 and not free.ambient and any("gauge" in text for text in held)
    problem, _ = lf.build_problem(mesh, material, [observation], effects, lf.Sensor(srgb=False), noise)
    rng = np.random.default_rng(1)
    param = Parameterization.anchored(rig, material, free, problem.length_scale)
    param = param.with_column_scale(jnp.asarray(rng.uniform(0.5, 2.0, free.size), problem.observed.dtype))
    theta = jnp.asarray(rng.normal(0.0, 0.05, free.size), problem.observed.dtype)
    r, jacobian = jit(residuals_and_jacobian)(theta, problem, param)
    args = (problem, param, None, 3.0)
    np.testing.assert_allclose(np.asarray(r), np.asarray(residuals(theta, args)), rtol=1e-4, atol=1e-3)
    single = jit(lambda t, e: jax.jvp(lambda q: residuals(q, args), (t,), (e,))[1])
    names = free.names()
    checked = ["lights[0].direction.u", "lights[0].intensity.g", "environment.L[0,0].r",
               "environment.L[1,-1].g", "environment.L[2,0].b", "environment.L[2,2].r", "material.shininess"]
    for name in checked:
        column = names.index(name)
        expected = np.asarray(single(theta, jnp.zeros_like(theta).at[column].set(1.0)))
        scale = np.abs(expected).max() + 1e-30
        assert np.abs(np.asarray(jacobian)[:, column] - expected).max() < 1e-3 * scale, name


def test_free_parameters_keep_one_gauge():
    with pytest.raises(lf.InvalidSceneError, match="band 0"):
        FreeParameters((), ambient=True, environment=1)
    free = FreeParameters(("directional",), ambient=False, environment=1)
    names = free.names()
    start = names.index("environment.L[0,0].r")
    assert names[start:start + 12:3] == tuple(f"environment.{n}.r" for n in sh.COEFFICIENT_NAMES[:4])
    assert free.size == len(names) == 2 + 3 + 12 + 1


@pytest.fixture(scope="module")
def recovered(tmp_path_factory):
    """Order-2 environment alone on a sphere, 4 views around it (32 px, float, read noise 0.005): a
    data_synth capture from explicit coefficients, fitted through the capture folder."""
    spec = CaptureSpec("env_ring", "sphere", lights=(), ambient=0.0, ks=0.0, views=4, size=32, noise=0.005,
                       bit_depth=32, srgb=False, environment=2,
                       environment_coefficients=tuple(map(tuple, TRUE_COEFFICIENTS)), seed=1)
    synth = build(spec)
    folder = write_synthesized(synth, tmp_path_factory.mktemp("env") / "capture")
    capture = read_capture(folder)
    return synth, capture, lf.fit(capture)


def test_recovers_27_coefficients_within_reported_errors(recovered):
    synth, capture, result = recovered
    assert capture.environment == 2 and not capture.ambient
    assert result.success and result.steps < 100, result.status
    assert 0.85 < result.reduced_chi2 < 1.2, result.reduced_chi2
    assert result.flags == (), result.flags
    assert any("environment's band 0" in text for text in result.held)
    true = np.asarray(synth.rig.environment.coefficients, np.float64)  # after brightness normalization
    names = [f"environment.{sh.COEFFICIENT_NAMES[i]}.{c}" for i in range(9) for c in "rgb"]
    index = [result.names.index(name) for name in names]
    fitted = np.asarray(result.values)[index]
    z = (fitted - true.reshape(-1)) / np.asarray(result.std)[index]
    assert np.all(np.abs(z) < 4.5), dict(zip(names, np.round(z, 2), strict=True))
    assert np.mean(z ** 2) < 2.0, np.mean(z ** 2)  # ~1 when the error bars are right
    np.testing.assert_allclose(np.asarray(result.rig.environment.coefficients).reshape(-1), fitted)


def test_export_round_trip(recovered, tmp_path):
    """--export-env's files: environment.json (ARCore layout back to the coefficients), the float lat-long
    image projected back to SH, an 8-bit PNG; the result JSON carries the environment too."""
    from lightfit.cli.fit import export_environment
    from lightfit.report import result_to_json

    _, _, result = recovered
    export_environment(tmp_path, result)
    data = json.loads((tmp_path / "environment.json").read_text())
    coefficients = np.asarray(result.rig.environment.coefficients, np.float64)
    assert data["order"] == 2 and len(data["arcore_27"]) == 27
    np.testing.assert_allclose(sh.from_arcore(np.asarray(data["arcore_27"])), coefficients, atol=1e-6)
    image = read_latlong(tmp_path / data["latlong"]["float"])
    assert image.shape == (64, 128, 3)
    np.testing.assert_allclose(sh.project_latlong(image, 2), coefficients, atol=1e-2 * coefficients[0].max())
    png = read_latlong(tmp_path / "environment.png")
    assert png.shape == (64, 128, 3) and png.max() > 0.5
    out = result_to_json(result)
    assert out["environment"]["order"] == 2 and out["rig"]["environment"]["order"] == 2
    assert all(row is not None for row in out["environment"]["coefficients_std"])


def test_identifiability_flags_for_bands_the_normals_cannot_see(icosphere, quad):
    """One view of a sphere: the zonal bands along the view axis trade against each other; a flat quad (one
    normal): bands are not constrained. Flags at the true rig (`assess`)."""
    material = lf.Material(ka=0.0, kd=0.7)
    rig = lf.LightRig(environment=lf.SHLight(TRUE_COEFFICIENTS))
    camera = lf.Camera.look_at((0.3, 0.2, 3.0), width=32, height=32)
    flat = quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)])
    for mesh, words in ((icosphere(3), "trade against each other"), (flat, "band 2 is not constrained")):
        observation, noise = _photo(mesh, material, rig, camera)
        effects, free, _ = lf.prepare(mesh, material, kinds=(), environment=2)
        problem, _ = lf.build_problem(mesh, material, [observation], effects, lf.Sensor(srgb=False), noise)
        result = assess(problem, free, rig, material, options=lf.FitOptions(), status_index=0, steps=0,
                        starts=1, start_time=time.perf_counter())
        assert any(words in text for text in result.flags), result.flags


# ------------------------------------------------------------------------------------ capture format


def _tiny_capture(tmp_path, **kwargs):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)
    camera = lf.Camera.look_at((0.0, 0.0, 3.0), width=16, height=16)
    image = np.full((16, 16, 3), 0.5, np.float32)
    return write_capture(tmp_path / "cap", mesh=sphere, material=lf.Material(kd=0.7), cameras=[camera],
                         images=[image], rig_kinds=("directional",), sensor=lf.Sensor(srgb=False),
                         noise=lf.NoiseModel(bit_depth=32, srgb=False), **kwargs)


def test_capture_json_round_trip_and_errors(tmp_path):
    init = lf.SHLight(TRUE_COEFFICIENTS[:4])
    folder = _tiny_capture(tmp_path, environment=1, initial_environment=init)
    capture = read_capture(folder)
    assert capture.environment == 1 and capture.effects().environment == 1
    np.testing.assert_allclose(np.asarray(capture.initial_environment.coefficients), TRUE_COEFFICIENTS[:4],
                               rtol=1e-6)
    scene = json.loads((folder / "scene.json").read_text())
    for bad, message in (({"order": 3}, "rig.environment.order"),
                         ({"order": 1, "init": {"coefficients": [[1, 1, 1]]}}, "rig.environment.init"),
                         ({"order": 1, "colour": 1}, "unknown field"),
                         (2, "rig.environment")):
        scene["rig"]["environment"] = bad
        (folder / "scene.json").write_text(json.dumps(scene))
        with pytest.raises(CaptureError, match="scene.json") as error:
            read_capture(folder)
        assert message in str(error.value), str(error.value)
    rig = lf.LightRig([lf.DirectionalLight((0, 0, 1), 0.5)], environment=init)
    again = lf.capture.rig_from_json(lf.capture.rig_to_json(rig))
    np.testing.assert_allclose(np.asarray(again.environment.coefficients), np.asarray(init.coefficients))
    with pytest.raises(CaptureError, match="rig.environment.coefficients"):
        lf.capture.rig_from_json({"lights": [], "environment": {"coefficients": [[1, 2, 3]] * 5}})


def test_data_synth_environment_from_a_latlong_image(tmp_path):
    """A lat-long HDR file projected to SH (documented frame), scaled to its strength; explicit coefficients
    pass through as given."""
    panorama = sky_latlong(np.random.default_rng(0), height=32)
    path = write_image(tmp_path / "sky.tiff", panorama.astype(np.float32), bit_depth=32)
    spec = CaptureSpec("sky", "sphere", lights=(), environment=2, environment_image=str(path),
                       environment_strength=0.4)
    environment = environment_for(spec, np.random.default_rng(0))
    expected = scaled_environment(from_latlong(panorama.astype(np.float32), 2), 0.4)
    np.testing.assert_allclose(np.asarray(environment.coefficients), np.asarray(expected.coefficients),
                               rtol=1e-5)
    assert np.isclose(np.pi * 0.28209479 * np.mean(np.asarray(environment.coefficients[0])), 0.4)
    explicit = spec.replace(environment_image=None, environment_coefficients=tuple(map(tuple,
                                                                                       TRUE_COEFFICIENTS)))
    np.testing.assert_allclose(np.asarray(environment_for(explicit, None).coefficients), TRUE_COEFFICIENTS)
    with pytest.raises(ValueError, match="environment order"):
        CaptureSpec("bad", "sphere", environment_image="x.tiff")
