"""The scene of tests/test_batch.py, in one place so that its sharded test's subprocess builds exactly the
parent's problems: a sphere (icosphere, 3 subdivisions) under one directional light + ambient + Phong
(n = 32), Gaussian read noise of 1% of the peak, float, noise model known."""

from __future__ import annotations

import numpy as np
import trimesh

import lightfit as lf
from lightfit.fitting import prepare

MATERIAL = lf.Material(ka=1.0, kd=0.7, ks=0.3, shininess=32.0)


def build_problems(photos=None, count: int = 3, size: int = 40, seed: int = 0):
    """``count`` problems of ``size``^2 px with random light directions toward the camera (seeded), or of the
    given ``photos`` (same scene and noise model). Returns (problems, free parameters, true directions,
    photos)."""
    mesh = lf.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3, radius=1.0))
    effects, free, _ = prepare(mesh, MATERIAL, kinds=("directional",))
    cam = lf.Camera.look_at((0.0, 0.0, 3.0), width=size, height=size, fov_y_degrees=45)
    rng = np.random.default_rng(seed)
    problems, truths, made = [], [], []
    for index in range(count):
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
