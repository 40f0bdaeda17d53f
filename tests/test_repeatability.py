"""Repeatability: the same fit, run 20 times in one process, gives bit-identical results for every solver
(Levenberg–Marquardt on the structured normal equations, the default; Levenberg–Marquardt, Gauss–Newton and
Dogleg with each of lineax's linear solvers -- Cholesky on the normal equations, SVD, QR -- and BFGS, which
solves no linear system).

The problem is small on purpose, since the cost is one compilation per solver: a 32 x 32 photo of an
icosphere (162 vertices, ~640 foreground pixels), diffuse, one directional light (direction and RGB
intensity free: 5 parameters), Gaussian read noise. Every run starts from the same guess (5 degrees and
25% off) with one start, so it executes the same compiled programs on the same inputs; any difference would
come from non-deterministic execution (threaded reductions, uninitialized memory), which is what this
guards against. `FitResult` values, standard errors and covariance are compared with ``np.array_equal``.

The default run checks two combinations (``CI``; one compilation each): the default solver, and Dogleg with
QR (another solver and another linear solver: non-determinism would come from the execution, which they
share, more than from the solver); tests/slow/test_repeatability_all.py checks the other nine
(``COMBINATIONS`` minus ``CI``).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from test_hard_cases import icosphere

import lightfit as lf
from data_synth.rigs import direction_at, unit
from lightfit.fitting import fit_problem, prepare

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

RUNS = 20
VIEW = unit((0.2, 0.3, 1.0))
NOISE = lf.NoiseModel(gain=0.0, read_sigma=0.01, bit_depth=32, srgb=False)
COMBINATIONS = [("lm", "structured")] + [(solver, linear) for solver in ("lm", "gn", "dogleg")
                                         for linear in ("cholesky", "svd", "qr")]
COMBINATIONS.append(("bfgs", "cholesky"))  # the linear solver is not used by BFGS: one row
CI = [("lm", "structured"), ("dogleg", "qr")]  # the default solver first


@functools.lru_cache(maxsize=1)
def problem_and_start():
    mesh = icosphere(2)
    camera = lf.Camera.look_at(3.2 * VIEW, width=32, height=32, fov_y_degrees=40.0)
    material = lf.Material(ka=0.6, kd=0.6, ks=0.0)
    rig = lf.LightRig([lf.DirectionalLight(direction=direction_at(VIEW, 30.0, 20.0), intensity=0.8)])
    clean = np.asarray(lf.render(lf.Scene(mesh, material, rig=rig), camera), np.float64)
    photo = np.clip(clean + np.random.default_rng(0).normal(0.0, NOISE.read_sigma, clean.shape), 0.0, 1.0)
    effects, free, _ = prepare(mesh, material, kinds=("directional",), ambient=False, fit_shininess=False)
    problem, _ = lf.build_problem(mesh, material, [lf.Observation(camera, photo.astype(np.float32))], effects,
                                  lf.Sensor(1.0, False), NOISE)
    start = lf.LightRig([lf.DirectionalLight(direction=direction_at(VIEW, 35.0, 10.0), intensity=0.6)])
    return problem, free, start


@pytest.mark.parametrize("solver, linear_solver", CI, ids=[f"{s}-{ls}" for s, ls in CI])
def test_same_fit_twenty_times_is_bit_identical(solver, linear_solver):
    check_bit_identical(solver, linear_solver)


def check_bit_identical(solver: str, linear_solver: str) -> None:
    """``RUNS`` fits with one solver and linear solver: bit-identical values, errors, status and steps."""
    problem, free, start = problem_and_start()
    # The default solver with the default search is the program every fit of this structure (one directional
    # light, ambient and shininess held) compiles, e.g. tests/test_engine.py's; the others need one start.
    default = (solver, linear_solver) == (lf.FitOptions().solver, lf.FitOptions().linear_solver)
    options = lf.FitOptions(solver=solver, linear_solver=linear_solver, n_starts=lf.FitOptions.n_starts
                            if default else 1)
    results = [fit_problem(problem, free, options=options, initial_rig=start, noise=NOISE)
               for _ in range(RUNS)]
    first = results[0]
    assert first.success, first.status
    assert np.all(np.isfinite(first.values)) and np.all(np.isfinite(first.std))
    assert first.steps > 1, "the fit should take steps from a guess 5 degrees off"
    for run, result in enumerate(results[1:], start=2):
        for field in ("values", "std", "covariance"):
            a, b = getattr(first, field), getattr(result, field)
            assert np.array_equal(a, b), f"run {run}: {field} differs by up to {np.max(np.abs(a - b)):.3g}"
        same = (result.status, result.steps, result.chi2) == (first.status, first.steps, first.chi2)
        assert same, f"run {run}: status, steps or chi2 differ"
        for a, b in zip(first.rig.lights, result.rig.lights, strict=True):
            assert np.array_equal(np.asarray(a.direction), np.asarray(b.direction)), f"run {run}: direction"
