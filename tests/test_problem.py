"""`lightfit.build_problem` (device code: usable pixels, gather, sRGB decoding, noise weights) against a host
NumPy reference of the same rules, and its errors."""

from __future__ import annotations

import numpy as np
import pytest

import lightfit as lf
from lightfit.raster import silhouette_band
from lightfit.sensor import srgb_to_linear_np

NOISE = lf.NoiseModel(gain=3e-4, read_sigma=2e-3, bit_depth=8, srgb=True)
MATERIAL = lf.Material(ka=1.0, kd=(0.7, 0.6, 0.5), ks=0.3, shininess=20.0)
RIG = lf.LightRig([lf.DirectionalLight((0.3, 0.5, 0.8), (1.4, 1.3, 1.2))], lf.AmbientLight(0.05))


@pytest.fixture(scope="module")
def views(icosphere):
    """A sphere in two views of different sizes, 8-bit sRGB photos; view 0 with a user mask, saturated
    pixels (the highlight, at 1.4x intensity) in both."""
    mesh = icosphere(subdivisions=3)
    out = []
    for number, (eye, width, height) in enumerate((((0.2, 0.1, 3.0), 40, 32), ((2.5, 0.3, 1.6), 36, 36))):
        camera = lf.Camera.look_at(eye, width=width, height=height, fov_y_degrees=45)
        clean = np.asarray(lf.render(lf.Scene(mesh, MATERIAL, rig=RIG), camera, sensor=lf.Sensor(srgb=True)))
        photo = np.round(np.clip(clean, 0.0, 1.0) * 255) / 255
        mask = None
        if number == 0:
            mask = np.ones((height, width), bool)
            mask[:, : width // 3] = False
        out.append(lf.Observation(camera, photo.astype(np.float32), mask=mask, name=f"view_{number}"))
    return mesh, out


def _reference(observations, gbuffers, edge_band):
    """Host NumPy: per view the flat indices of the usable pixels, their linear values and weights."""
    rows = []
    for view, gbuffer in zip(observations, gbuffers, strict=True):
        covered = np.asarray(gbuffer.mask)
        usable = covered & ~silhouette_band(covered, edge_band)
        if view.mask is not None:
            usable &= view.mask
        usable &= ~np.any(view.pixels >= 1.0, axis=-1)
        index = np.flatnonzero(usable)
        linear = srgb_to_linear_np(view.pixels.astype(np.float64)).reshape(-1, 3)[index]
        rows.append((index, linear, 1.0 / np.sqrt(NOISE.linear_variance_np(linear))))
    return rows


@pytest.mark.parametrize("edge_band", [0, 1])
def test_build_problem_matches_a_host_reference(views, edge_band):
    mesh, observations = views
    effects = lf.Effects.of(lf.Scene(mesh, MATERIAL, rig=RIG))
    problem, layout = lf.build_problem(mesh, MATERIAL, observations, effects, lf.Sensor(srgb=True), NOISE,
                                       edge_band=edge_band)
    reference = _reference(observations, [lf.rasterize(mesh, v.camera) for v in observations], edge_band)
    counts = [len(index) for index, _, _ in reference]
    assert all(c > 50 for c in counts) and any(np.any(v.pixels >= 1.0) for v in observations)
    total = sum(counts)
    assert problem.num_used == total and problem.num_pixels == lf.problem.pixel_bucket(total)
    observed, weights = np.asarray(problem.observed), np.asarray(problem.weights)
    view_index = np.asarray(problem.view_index)
    for number, ((index, linear, weight), start) in enumerate(zip(reference, layout.offsets, strict=True)):
        rows = slice(start, start + len(index))
        np.testing.assert_array_equal(layout.pixel_index[number], index)
        np.testing.assert_allclose(observed[rows], linear, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(weights[rows], weight, rtol=1e-5)
        assert np.all(view_index[rows] == number)
    assert not np.any(np.asarray(problem.valid)[total:]) and np.all(weights[total:] == 0)
    assert np.all(observed[total:] == 0) and np.all(view_index[total:] == -1)
    # The compacted G-buffer holds the same pixels (its per-pixel normal against the full G-buffer's).
    for number, view in enumerate(observations):
        rows = slice(layout.offsets[number], layout.offsets[number] + counts[number])
        full = np.asarray(lf.rasterize(mesh, view.camera).surface.normal).reshape(-1, 3)
        np.testing.assert_array_equal(np.asarray(problem.gbuffer.surface.normal)[rows],
                                      full[layout.pixel_index[number]])


def test_non_finite_values_on_usable_pixels_name_the_view(views):
    mesh, observations = views
    effects = lf.Effects.of(lf.Scene(mesh, MATERIAL, rig=RIG))
    photo = observations[1].pixels.copy()
    covered = np.asarray(lf.rasterize(mesh, observations[1].camera).mask)
    photo[~covered] = np.nan  # background: not used, no error
    quiet = [observations[0], lf.Observation(observations[1].camera, photo, name="view_1")]
    lf.build_problem(mesh, MATERIAL, quiet, effects, lf.Sensor(srgb=True), NOISE)
    row, col = np.argwhere(covered & ~np.any(photo >= 1.0, axis=-1))[0]
    photo[row, col, 1] = np.nan  # (an infinite value reads as saturated: not used)
    with pytest.raises(lf.InvalidSceneError, match="view_1: 1 foreground pixels are NaN or infinite"):
        lf.build_problem(mesh, MATERIAL, [observations[0], lf.Observation(observations[1].camera, photo,
                                                                          name="view_1")],
                         effects, lf.Sensor(srgb=True), NOISE)


def test_pixel_fraction_draws_a_seeded_subset(views):
    mesh, observations = views
    effects = lf.Effects.of(lf.Scene(mesh, MATERIAL, rig=RIG))
    whole, _ = lf.build_problem(mesh, MATERIAL, observations, effects, lf.Sensor(srgb=True), NOISE)
    half = [lf.build_problem(mesh, MATERIAL, observations, effects, lf.Sensor(srgb=True), NOISE,
                             pixel_fraction=0.5, seed=seed)[1] for seed in (3, 3, 4)]
    n = whole.num_used
    used = [sum(layout.counts) for layout in half]
    assert all(abs(u - n / 2) < 5 * np.sqrt(n / 4) for u in used), (used, n)
    same = [np.concatenate(layout.pixel_index) for layout in half]
    np.testing.assert_array_equal(same[0], same[1])
    assert not np.array_equal(same[0][: min(used)], same[2][: min(used)])
