"""Batch fitting, the full versions (slow tier): two pixel buckets (two compiled groups) against single fits,
and a 6-member batch sharded over 2 forced host devices against one device. The CI tier's siblings, one
bucket and a 2-member sharded batch checked against the parent's single fits, are in tests/test_batch.py.

Photos: a 48^2 sphere under one directional light + ambient + Phong (n = 32), Gaussian read noise of 1% of
the peak, float, noise model known.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from batch_scene import assert_member_matches_single, build_problems

import lightfit as lf
from lightfit.fitting import FitOptions, fit_batch

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def problems():
    # Alternating 48^2 and 40^2: two pixel buckets -> two groups.
    batch, free, truths, _ = build_problems(count=6, sizes=[48, 40] * 3)
    return batch, free, truths


def test_batch_equals_single_fits(problems):
    """Each member of a batch (two groups, padded to 1024-pixel buckets) matches its own single fit."""
    batch, free, truths = problems
    results, stats = fit_batch(batch, free)
    assert stats.groups == 2 and stats.members == len(batch)
    assert 0.0 <= stats.padding_fraction < 0.5
    for problem, result, truth in zip(batch, results, truths, strict=True):
        single = lf.fit_problem(problem, free, options=FitOptions(n_starts=1))
        assert_member_matches_single(result, single, truth)


SHARDED_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np, trimesh, jax
    import lightfit as lf
    from lightfit.fitting import fit_batch, prepare
    assert len(jax.devices()) == 2, jax.devices()
    material = lf.Material(ka=1.0, kd=0.7, ks=0.3, shininess=32.0)
    mesh = lf.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3, radius=1.0))
    effects, free, _ = prepare(mesh, material, kinds=("directional",))
    rng = np.random.default_rng(1)
    problems = []
    for _ in range(6):
        cam = lf.Camera.look_at((0.0, 0.0, 3.0), width=40, height=40, fov_y_degrees=45)
        d = rng.normal(size=3); d[2] = abs(d[2]) + 1.0; d /= np.linalg.norm(d)
        rig = lf.LightRig([lf.DirectionalLight(d, 0.8)], lf.AmbientLight(0.05))
        clean = np.asarray(lf.render(lf.Scene(mesh, material, rig=rig), cam))
        photo = np.clip(clean + rng.normal(0, 0.01, clean.shape), 0, 1).astype(np.float32)
        noise = lf.NoiseModel(gain=0.0, read_sigma=0.01, bit_depth=32, srgb=False)
        problems.append(lf.build_problem(mesh, material, [lf.Observation(cam, photo)], effects, lf.Sensor(),
                                         noise)[0])
    out = {}
    for label, devices in (("sharded", jax.devices()), ("single", jax.devices()[:1])):
        results, stats = fit_batch(problems, free, devices=devices)
        out[label] = {"values": [r.values.tolist() for r in results],
                      "std": [r.std.tolist() for r in results],
                      "devices": stats.devices, "status": [r.status for r in results]}
    json.dump(out, sys.stdout)
""")


def test_sharded_batch_equals_single_device():
    """With 2 forced host devices the batch (6 members padded to 8) is split over them, 4 each, and gives
    the same results as one device, to 1% of a standard error (float32 reductions run in another order, so
    the iterates differ in the last bits and the solver may stop one step apart)."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    completed = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], env=env, capture_output=True,
                               text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-3000:]
    import json

    out = json.loads(completed.stdout)
    assert out["sharded"]["devices"] == 2 and out["single"]["devices"] == 1
    assert out["sharded"]["status"] == ["converged"] * 6
    difference = np.abs(np.asarray(out["sharded"]["values"]) - np.asarray(out["single"]["values"]))
    assert np.all(difference <= 0.01 * np.asarray(out["single"]["std"]) + 1e-7), difference.max()
