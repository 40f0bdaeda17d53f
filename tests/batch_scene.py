"""The scene of tests/test_batch.py, in one place so that its sharded test's subprocess builds exactly the
parent's problems: a sphere (icosphere, 3 subdivisions) under one directional light + ambient + Phong
(n = 32), Gaussian read noise of 1% of the peak, float, noise model known."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import lightfit as lf
from lightfit.fitting import prepare

MATERIAL = lf.Material(ka=1.0, kd=0.7, ks=0.3, shininess=32.0)


def build_problems(photos=None, count: int = 3, size: int = 40, seed: int = 0, sizes=None):
    """``count`` problems of ``size``^2 px (or ``sizes[k]``^2 for member ``k``) with random light directions
    toward the camera (seeded), or of the given ``photos`` (same scene and noise model). Returns (problems,
    free parameters, true directions, photos)."""
    mesh = lf.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3, radius=1.0))
    effects, free, _ = prepare(mesh, MATERIAL, kinds=("directional",))
    sizes = [size] * count if sizes is None else list(sizes)
    rng = np.random.default_rng(seed)
    problems, truths, made = [], [], []
    for index in range(count):
        cam = lf.Camera.look_at((0.0, 0.0, 3.0), width=sizes[index], height=sizes[index], fov_y_degrees=45)
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2]) + 1.0
        direction /= np.linalg.norm(direction)
        rig = lf.LightRig([lf.DirectionalLight(direction, 0.8)], lf.AmbientLight(0.05))
        clean = np.asarray(lf.render(lf.Scene(mesh, MATERIAL, rig=rig), cam))
        sigma = 0.01 * float(clean.max())
        photo = np.clip(clean + rng.normal(0.0, sigma, clean.shape), 0.0, 1.0).astype(np.float32)
        if photos is not None:
            photo = np.asarray(photos[index], np.float32)
        noise = lf.NoiseModel(gain=0.0, read_sigma=sigma, bit_depth=32, srgb=False)
        problem, _ = lf.build_problem(mesh, MATERIAL, [lf.Observation(cam, photo)], effects, lf.Sensor(),
                                      noise)
        problems.append(problem)
        truths.append(direction)
        made.append(photo)
    return problems, free, truths, made


def assert_member_matches_single(result, single, truth) -> None:
    """A batch member's fit equals its single fit and is within 4 standard errors of the true direction."""
    assert result.success and single.success
    np.testing.assert_allclose(np.asarray(result.rig.lights[0].direction),
                               np.asarray(single.rig.lights[0].direction), atol=1e-4)
    np.testing.assert_allclose(result.values, single.values, rtol=1e-3, atol=1e-4)
    assert result.chi2 == pytest.approx(single.chi2, rel=1e-4)
    error = lf.angle_between_deg(result.rig.lights[0].direction, truth)
    assert error < 4 * result.direction_std_deg[0]
