"""A fit on a shadowed scene recovers its light within the reported standard error; the outer loop's
bookkeeping (rounds, exclusions) is reported. The same fit without the effect (the bias it removes) is in
tests/slow/test_shadow_bias.py and benchmarks/shadows.py."""

from __future__ import annotations

import functools

import numpy as np

import lightfit as lf
from data_synth.noise import noise_model
from data_synth.rigs import single_view, unit
from data_synth.scenes import make_scene
from data_synth.writer import synthesize

SIZE = 48
DIRECTION = unit([-1.0, 0.5, 0.3])  # from the upper left: the sphere shadows the box


@functools.lru_cache(maxsize=2)
def shadowed_capture(size: int = SIZE):
    geometry = make_scene("two_objects")
    rig = lf.LightRig([lf.DirectionalLight(DIRECTION, 1.0)], lf.AmbientLight(0.05))
    noise = noise_model(0.01)
    synth = synthesize(geometry, single_view(geometry.radius, width=size), rig, lf.Material(ka=1.0, kd=0.7),
                       noise=noise, seed=1)
    observations = [lf.Observation(c, np.asarray(im, np.float64) / 255.0)
                    for c, im in zip(synth.cameras, synth.images, strict=True)]
    return synth, observations


def fit(shadows: bool | None, size: int = SIZE) -> tuple[lf.FitResult, object]:
    synth, observations = shadowed_capture(size)
    result = lf.fit_observations(synth.mesh, synth.material, observations, kinds=("directional",),
                                 sensor=synth.sensor, noise=synth.noise, fit_shininess=False,
                                 options=lf.FitOptions(shadows=shadows))
    return result, synth


def test_shadowed_fit_recovers_the_light_within_its_standard_error():
    result, synth = fit(None)  # derived: two objects, so shadows are on
    assert result.success and result.status == "converged", result.status
    assert not any("lit set still changed" in flag for flag in result.flags), result.flags
    assert any(word.startswith("shadows:") for word in result.held)
    limit = 1.0 + 5.0 * np.sqrt(2.0 / result.nfree)
    assert result.reduced_chi2 < limit, (result.reduced_chi2, result.flags)
    error = lf.angle_between_deg(result.rig.lights[0].direction, synth.rig.lights[0].direction)
    std = result.direction_std_deg[0]
    assert np.isfinite(std) and std > 0
    assert error < 3.0 * std, (error, std)
    intensity = np.asarray(result.rig.lights[0].intensity)
    truth = np.asarray(synth.rig.lights[0].intensity)
    stds = np.array([s for name, s in zip(result.names, result.std, strict=True)
                     if name.startswith("lights[0].intensity")])
    assert np.all(np.abs(intensity - truth) < 4.0 * stds), (intensity, truth, stds)


def test_a_shadowed_problem_without_visibility_is_a_clear_error():
    """`fit_problem` on a built problem that traces cast shadows but has no visibility (it depends on the
    lights, which only `fit_shadowed` recomputes) raises a clear error naming the way to fit it, before
    anything is compiled (the recovery benchmark fell into this, with an error from deep in the shader)."""
    import pytest

    from lightfit.fitting import prepare

    synth, observations = shadowed_capture()
    effects, free, _ = prepare(synth.mesh, synth.material, kinds=("directional",), fit_shininess=False)
    assert effects.shadows
    problem, _ = lf.build_problem(synth.mesh, synth.material, observations, effects, synth.sensor,
                                  synth.noise)
    with pytest.raises(lf.InvalidSceneError, match="fit_shadowed"):
        lf.fit_problem(problem, free, noise=synth.noise)
