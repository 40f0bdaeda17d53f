"""Batch fitting: a vmapped group equals single fits, failures stay per member, sharding changes nothing.

Photos: a 40^2 sphere under one directional light + ambient + Phong (n = 32), Gaussian read noise of 1% of
the peak, float, noise model known; every member in one pixel bucket, so the module compiles one batch
program and one single-fit program (the subprocess of the sharded test compiles its own). The two-bucket
batch and the 6-member sharded batch are in tests/slow/test_batch_full.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from batch_scene import MATERIAL, assert_member_matches_single, build_problems

import lightfit as lf
from lightfit.fitting import fit_batch
from lightfit.problem import pixel_bucket

ROOT = Path(__file__).resolve().parents[1]
SIZE = 40


@pytest.fixture(scope="module")
def problems():
    return build_problems(count=3, size=SIZE)


@pytest.fixture(scope="module")
def single_fits(problems):
    batch, free, _, _ = problems
    return [lf.fit_problem(problem, free) for problem in batch]


def test_batch_equals_single_fits(problems, single_fits):
    """Each member of a batch (one group of 3, padded to 4 members and to its pixel bucket) matches its own
    single fit (a batch of one) and the truth within its standard errors."""
    batch, free, truths, _ = problems
    results, stats = fit_batch(batch, free)
    assert stats.groups == 1 and stats.members == len(batch)
    assert 0.0 <= stats.padding_fraction < 0.5
    for result, single, truth in zip(results, single_fits, truths, strict=True):
        assert_member_matches_single(result, single, truth)
    # Each result's rig and material are device arrays (the engine's own, one member each) holding the
    # reported values: its intensities are the reported ones.
    for result in results:
        leaves = jax.tree_util.tree_leaves((result.rig, result.material))
        assert leaves and all(isinstance(leaf, jax.Array) for leaf in leaves)
        reported = [result.values[result.names.index(f"lights[0].intensity.{c}")] for c in "rgb"]
        np.testing.assert_allclose(np.asarray(result.rig.lights[0].intensity), reported, rtol=1e-5)


def test_padding_pixels_carry_no_weight(problems):
    """Problems are padded to their pixel bucket with rows that carry no weight, count as no data and have
    zero residuals whatever the parameters."""
    batch, free, _, _ = problems
    problem = batch[0]
    used = problem.num_used
    assert problem.num_pixels == pixel_bucket(used) > used
    assert float(problem.weights[used:].sum()) == 0.0 and not bool(problem.valid[used:].any())
    assert problem.num_data == 3 * used
    rig = lf.LightRig([lf.DirectionalLight((0.3, 0.2, 0.9), 0.7)], lf.AmbientLight(0.1))
    param = lf.Parameterization.anchored(rig, MATERIAL, free, problem.length_scale)
    r = np.asarray(lf.problem.residuals(param.zeros(), (problem, param, None, 3.0))).reshape(-1, 3)
    assert np.all(r[used:] == 0.0) and np.any(r[:used] != 0.0)


def test_one_bad_capture_does_not_fail_the_batch(tmp_path):
    """In a batch of captures, one whose photo is corrupt (NaN) reports an error in its place; the others
    fit."""
    import dataclasses

    from data_synth.suite import get_spec, write_spec
    from lightfit.capture import read_capture

    spec = get_spec("easy_sphere").replace(size=48)
    paths = []
    for index in range(3):
        folder = tmp_path / f"capture{index}"
        write_spec(spec.replace(seed=index), folder)
        paths.append(folder)
    captures = [read_capture(path) for path in paths]
    bad = captures[1]
    view = bad.views[0]
    pixels = view.pixels.copy()
    pixels[20:28, 20:28] = np.nan
    captures[1] = dataclasses.replace(bad, views=(dataclasses.replace(view, pixels=pixels),))
    outcomes = lf.fit_captures(captures)
    assert isinstance(outcomes[1], ValueError) and "NaN" in str(outcomes[1])
    assert all(isinstance(outcomes[i], lf.FitResult) and outcomes[i].success for i in (0, 2))


SHARDED_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    import numpy as np
    from batch_scene import build_problems
    from lightfit.fitting import fit_batch
    assert len(jax.devices()) == 2, jax.devices()
    compiled = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, duration, **kw: compiled.append(kw.get("fun_name", "?"))
        if event == "/jax/core/compile/backend_compile_duration" else None)
    photos = list(np.load(sys.argv[1])["photos"])
    problems, free, _, _ = build_problems(photos=photos, count=len(photos), size=int(sys.argv[2]))
    results, stats = fit_batch(problems, free, devices=jax.devices())
    json.dump({"values": [r.values.tolist() for r in results], "devices": stats.devices,
               "status": [r.status for r in results],
               "engine_compiles": sum("fit_program" in name for name in compiled)}, sys.stdout)
""")


def test_sharded_batch_equals_single_device(problems, single_fits, tmp_path):
    """With 2 forced host devices (a fresh process) a batch of 2 is split over them, one member each, by one
    engine program compiled once for both devices, and gives the results of this process's single fits of
    the same photos to 1% of a standard error."""
    _, _, _, photos = problems
    np.savez(tmp_path / "photos.npz", photos=np.stack(photos[:2]))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")]))
    command = [sys.executable, "-c", SHARDED_SCRIPT, str(tmp_path / "photos.npz"), str(SIZE)]
    completed = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-3000:]
    out = json.loads(completed.stdout)
    assert out["devices"] == 2 and out["status"] == ["converged"] * 2
    assert out["engine_compiles"] == 1, "the engine program should compile once for both devices"
    single = single_fits[:2]
    difference = np.abs(np.asarray(out["values"]) - np.asarray([r.values for r in single]))
    spread = np.asarray([r.std for r in single])
    assert np.all(difference <= 0.01 * spread + 1e-7), difference.max()
