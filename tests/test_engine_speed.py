"""`lightfit.solver.NormalLevenbergMarquardt` (the engine's default solver) on small problems: cheap checks
that it is a well-behaved optimistix solver (the engine tests cover it on real fits)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import least_squares

from lightfit.compiler import jit
from lightfit.options import FitOptions
from lightfit.solver import ABANDON_AFTER, EVALUATION_STEPS, NormalLevenbergMarquardt

# A small nonlinear least-squares problem: two exponentials with offsets, parameters of very different scales.
_T = np.linspace(0.0, 4.0, 200)
_TRUE = np.array([2.0, -1.3, 0.5, -0.2, 30.0])


def _model(theta, t):
    return theta[0] * jnp.exp(theta[1] * t) + theta[2] * jnp.exp(theta[3] * t) + 0.01 * theta[4]


def _data(seed=0):
    rng = np.random.default_rng(seed)
    return (np.asarray(_model(jnp.asarray(_TRUE), _T)) + rng.normal(0.0, 0.01, _T.shape)) / 0.01


def _residuals(theta, y):
    return _model(theta, jnp.asarray(_T, theta.dtype)) / 0.01 - y


def _solve(solver, y0, data, max_steps=100):
    def run(y0, data):
        solution = optx.least_squares(_residuals, solver, y0, args=data, max_steps=max_steps, throw=False)
        return solution.value, solution.result, solution.stats["num_steps"]

    return jit(run)(y0, data)


@pytest.fixture(scope="module")
def reference():
    with jax.enable_x64(True):
        data = _data()
        start = np.array([1.5, -1.0, 0.8, -0.1, 25.0])
        fit = least_squares(lambda th: np.asarray(_residuals(jnp.asarray(th), jnp.asarray(data))), start,
                            method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return data, start, fit.x


@pytest.mark.parametrize("structured", [False, True])
def test_reaches_scipy_optimum(x64, reference, structured):
    """From a start away from the optimum it converges (successful) to SciPy's LM optimum, with the
    Jacobian by ``jax.jacfwd`` or handed in as ``linearize``."""
    data, start, expected = reference
    linearize = (lambda th, d: (_residuals(th, d), jax.jacfwd(_residuals)(th, d))) if structured else None
    solver = FitOptions(linear_solver="structured").make_solver(jnp.float64, linearize=linearize)
    assert isinstance(solver, NormalLevenbergMarquardt)
    value, result, steps = _solve(solver, jnp.asarray(start), jnp.asarray(data))
    assert result == optx.RESULTS.successful
    assert int(steps) < 50  # optimistix's own LM takes 30 on this ill-conditioned valley
    # within 1e-3 standard errors (the step tolerance) of the optimum
    jac = np.asarray(jax.jacfwd(_residuals)(jnp.asarray(expected), jnp.asarray(data)))
    std = np.sqrt(np.diag(np.linalg.inv(jac.T @ jac)))
    assert np.all(np.abs(np.asarray(value) - expected) <= 2e-3 * std)


def test_optimal_start_takes_no_step(x64, reference):
    """A start at the optimum stops at once (one evaluation, no proposed step), as the re-weighting solve
    from a solution does."""
    data, start, _ = reference
    solver = FitOptions(linear_solver="structured").make_solver(jnp.float64)
    solution, _, _ = _solve(solver, jnp.asarray(start), jnp.asarray(data))
    value, result, steps = _solve(solver, solution, jnp.asarray(data))
    assert result == optx.RESULTS.successful and int(steps) == EVALUATION_STEPS == 1
    np.testing.assert_array_equal(np.asarray(value), np.asarray(solution))


def test_non_finite_start_and_max_steps(x64, reference):
    """A start where the residuals are not finite stops with ``nonfinite``; a step cap that is too small
    reports ``nonlinear_max_steps_reached`` (never success)."""
    data, start, _ = reference
    solver = FitOptions(linear_solver="structured").make_solver(jnp.float64)
    bad = jnp.asarray(start).at[1].set(1000.0)  # exp(4000) overflows: finite start, infinite residuals
    assert _solve(solver, bad, jnp.asarray(data))[1] == optx.RESULTS.nonfinite
    assert _solve(solver, jnp.asarray(start), jnp.asarray(data), max_steps=1 + EVALUATION_STEPS)[1] \
        == optx.RESULTS.nonlinear_max_steps_reached


def test_clipped_mean_slope_matches_autodiff(x64):
    """`clipped_normal_mean_and_slope`: the values of `clipped_normal_mean`, and a slope equal to its
    forward-mode derivative (float64, means from below 0 to above the top, std from 0 to 10x the top)."""
    from lightfit.numerics import clipped_normal_mean, clipped_normal_mean_and_slope

    stds = np.concatenate([[0.0], np.geomspace(1e-3, 10.0, 41)])
    mean, std = np.meshgrid(np.linspace(-0.3, 1.3, 161), stds)
    mean, std = jnp.asarray(mean.ravel()), jnp.asarray(std.ravel())
    value, slope = jit(clipped_normal_mean_and_slope)(mean, std)
    expected, expected_slope = jit(lambda m, s: jax.jvp(lambda x: clipped_normal_mean(x, s), (m,),
                                                            (jnp.ones_like(m),)))(mean, std)
    np.testing.assert_allclose(np.asarray(value), np.asarray(expected), rtol=1e-14, atol=1e-14)
    # (at the kinks, mean exactly 0 without noise or exactly at the top, autodiff splits the tie)
    smooth = (np.asarray(mean) != 1.0) & ~((np.asarray(mean) == 0.0) & (np.asarray(std) == 0.0))
    np.testing.assert_allclose(np.asarray(slope)[smooth], np.asarray(expected_slope)[smooth], rtol=1e-9,
                               atol=1e-12)
    inside = (np.asarray(std) > 0) & (np.asarray(mean) >= 0) & (np.asarray(mean) < 1.0)
    assert np.all(np.asarray(slope) >= 0) and np.all(np.asarray(slope)[inside] > 0)


def test_a_small_step_onto_a_flat_plateau_that_raises_the_cost_is_rejected(x64):
    """The trapezoid rule (the cost's change from the gradients at both ends, for small steps) must not
    accept a step whose direct change is far beyond rounding: here a step of 0.06 leaves a slope for a flat
    plateau 10^6 times higher, where the gradient is zero, so the trapezoid rule alone predicts a fall (the
    dim 8-bit hard case ``dark_peak_1pct`` ran to ``max_steps`` at reduced chi-square 3.8e4 that way)."""

    def fn(y, args):  # a slope down to a cliff at 0.05, then a flat plateau of residual 1000
        r = jnp.where(y > 0.05, 1000.0 + 0.0 * y, 1.0 - y)
        return r, None

    solver = NormalLevenbergMarquardt(rtol=1e-8, atol=1e-8)
    y0 = jnp.zeros(1)
    f_struct = jax.ShapeDtypeStruct((1,), y0.dtype)
    state = solver.init(fn, y0, None, {}, f_struct, None, frozenset())
    _, state, _ = solver.step(fn, y0, None, {}, state, frozenset())  # the evaluation of the start
    np.testing.assert_array_equal(np.asarray(state.residual), [1.0])
    state = eqx.tree_at(lambda s: s.step, state, jnp.array([0.06]))  # a small step across the cliff
    y, new_state, _ = solver.step(fn, y0, None, {}, state, frozenset())
    np.testing.assert_array_equal(np.asarray(y), np.asarray(y0))  # rejected: the point stays
    assert float(new_state.damping) > float(state.damping)
    np.testing.assert_array_equal(np.asarray(new_state.residual), np.asarray(state.residual))


def test_a_correlated_valley_stops_near_its_optimum_in_float32():
    """A linear least-squares problem in float32 whose two slope columns are correlated to ~1 - 1e-4 (unit
    noise): the solve stops, successfully, within 0.05 standard errors of the optimum (Mahalanobis distance,
    float64 reference) after at most 15 steps. The Jacobi-scaled step test alone took 34 steps here (each
    parameter's error with the others held is ~1/500 of its real one along the valley); the Newton-decrement
    stop ends it once the chi-square still to gain is at float32's floor."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 4000)
    design = np.stack([np.ones_like(t), t, t + 0.1 * t ** 2, np.sin(3.0 * t)], axis=1)
    data = design @ np.array([1.0, 2.0, -1.0, 0.5]) + rng.normal(size=t.size)

    def residuals(theta, args):
        return jnp.asarray(design, theta.dtype) @ theta - jnp.asarray(data, theta.dtype)

    solver = FitOptions(linear_solver="structured").make_solver(jnp.float32)
    solution = jit(lambda y0: optx.least_squares(residuals, solver, y0, max_steps=200, throw=False))(
        jnp.zeros(4, jnp.float32))
    optimum = np.linalg.lstsq(design, data, rcond=None)[0]
    offset = np.asarray(solution.value, np.float64) - optimum
    distance = float(np.sqrt(offset @ (design.T @ design) @ offset))  # in standard errors
    assert solution.result == optx.RESULTS.successful
    steps = int(solution.stats["num_steps"])
    assert steps <= 15 and distance <= 0.05, (steps, distance)


def test_a_solve_still_above_its_abandon_cost_stops_after_a_few_steps():
    """With the runtime option ``abandon_cost`` (the engine's solve loop giving up on a start that cannot
    catch its best solution) the solve stops after `ABANDON_AFTER` proposed steps while its cost is above
    it; without the option, or with an infinite one, the same solve runs to its optimum. Rosenbrock's
    valley from (-1.2, 1) takes LM well over ten steps."""

    def rosenbrock(y, args):
        return jnp.stack([10.0 * (y[1] - y[0] ** 2), 1.0 - y[0]])

    solver = NormalLevenbergMarquardt(rtol=1e-8, atol=1e-8)
    y0 = jnp.array([-1.2, 1.0])

    def solve(options):
        return jit(lambda y: optx.least_squares(rosenbrock, solver, y, options=options, max_steps=200,
                                                throw=False))(y0)

    full = solve(None)
    assert full.result == optx.RESULTS.successful
    np.testing.assert_allclose(np.asarray(full.value), [1.0, 1.0], atol=1e-4)
    assert int(full.stats["num_steps"]) > ABANDON_AFTER + EVALUATION_STEPS + 2
    endless = solve({"abandon_cost": jnp.array(jnp.inf)})
    assert int(endless.stats["num_steps"]) == int(full.stats["num_steps"])
    given_up = solve({"abandon_cost": jnp.array(0.0)})  # no point is below a cost of 0
    assert int(given_up.stats["num_steps"]) == ABANDON_AFTER + EVALUATION_STEPS
    assert float(0.5 * jnp.sum(given_up.state.residual ** 2)) > 0.0
