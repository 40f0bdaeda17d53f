"""A fit on a shadowed scene recovers its light within the reported standard error; the outer loop's
bookkeeping (rounds, exclusions) is reported. The same fit without the effect (the bias it removes) is in
tests/slow/test_shadow_bias.py and benchmarks/shadows.py."""

from __future__ import annotations

import functools
import sys
from pathlib import Path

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


def _torus_problem(size: int = 48):
    from data_synth.suite import CaptureSpec, LightPlacement, build

    spec = CaptureSpec(name="torus", scene="torus", lights=(LightPlacement("directional", 40.0, 90.0, 1.0),),
                       size=size, noise=0.005, seed=3)
    synth = build(spec)
    observations = [lf.Observation(c, np.asarray(im, np.float32) / 255.0)
                    for c, im in zip(synth.cameras, synth.images, strict=True)]
    effects, _, _ = lf.prepare(synth.mesh, synth.material, kinds=("point",), fit_shininess=False)
    problem, _ = lf.build_problem(synth.mesh, synth.material, observations, effects, synth.sensor,
                                  synth.noise)
    return synth.mesh, problem


def test_unshadowed_pixels_are_the_ones_no_candidate_light_shadows():
    """The second attempt's first round (`lightfit.fitting.unshadowed_pixels`): on a torus, the pixels no
    light of the search's cone shadows. Lights off the grid (random directions in the cone, point lights
    between the rungs) shadow few of them, while they shadow many of the others."""
    from lightfit.fitting import unshadowed_pixels
    from lightfit.init import SEARCH_CONE_DEG
    from lightfit.shadows import light_visibility

    mesh, problem = _torus_problem()
    assert problem.effects.shadows
    valid = np.asarray(problem.valid)
    kept = unshadowed_pixels(mesh, problem, ("point",), 64)
    assert not np.any(kept & ~valid)
    assert 0.2 * valid.sum() < kept.sum() < 0.95 * valid.sum(), (kept.sum(), valid.sum())
    surface = problem.gbuffer.surface
    position, normal = np.asarray(surface.position), np.asarray(surface.normal)
    side = np.sum(np.asarray(surface.view_dir)[valid], axis=0)
    side /= np.linalg.norm(side)
    rng = np.random.default_rng(0)
    shadowed_kept, shadowed_other = [], []
    for _ in range(6):
        while True:  # a random direction within the search cone
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            if np.degrees(np.arccos(np.clip(d @ side, -1, 1))) < SEARCH_CONE_DEG:
                break
        point = np.asarray(problem.center) + 2.0 * float(problem.length_scale) * d  # between the rungs
        for light in (lf.DirectionalLight(direction=d), lf.PointLight(position=point)):
            dark = light_visibility(mesh, position, normal, light)[:, 0] == 0
            shadowed_kept.append(np.mean(dark[kept]))
            shadowed_other.append(np.mean(dark[valid & ~kept]))
    assert np.mean(shadowed_kept) < 0.02 and max(shadowed_kept) < 0.08, shadowed_kept
    assert np.mean(shadowed_other) > 5 * np.mean(shadowed_kept) + 0.02, (shadowed_other, shadowed_kept)


def test_a_second_attempt_on_unshadowed_pixels_finds_the_torus_rig():
    """Recovery scene 28 (seed 2026): a torus under a directional and two point lights (one at the
    terminator), 8-bit sRGB, one view. The first attempt's search, scoring candidates without shadows, ends
    in a wrong basin (inadequate, 54 deg off); the second, started on the pixels no candidate light
    shadows, reaches the global basin and is kept. (Should the first attempt get there one day, pick
    another scene of benchmarks/results/recovery_cpu-s21-shadowed.csv that needs the second.)"""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks import recovery

    case = recovery.draw_cases(29, seed=2026)[28]
    assert case.scene == "torus" and len(case.placements) == 3
    row = recovery.run_case(case)
    assert row["second_attempt"] == "kept", row
    assert row["success"] and row["status"] == "converged", row
    assert row["global_basin"] and row["max_angle_deg"] < 2.0, row


def test_a_lit_set_still_changing_at_the_last_round_is_not_a_success():
    """`fit_shadowed`'s verdict on its rounds: a fit whose lit set still changed at the last solve was never
    fitted with its own visibility; it is flagged and is not a success, whatever its chi-square."""
    from lightfit.fitting import _unsettled

    result, _ = fit(None)
    assert result.success
    assert _unsettled(result, 6, True) is result
    unsettled = _unsettled(result, 6, False)
    assert not unsettled.success and unsettled.status.startswith("inadequate: the lit set")
    assert any("lit set still changed after 6 solve(s)" in flag for flag in unsettled.flags)
    assert unsettled.reduced_chi2 == result.reduced_chi2
