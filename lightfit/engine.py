"""The fit engine: one compiled program per static structure, from a built `Problem` to every number a result
needs.

What runs on the device, for each member of a batch (a single fit is a batch of one):

1. **Starts.** Closed-form candidate geometries (`lightfit.init`) crossed with a few shininess values, each
   scored exactly with closed-form intensities on an even subset of at most ~4096 pixels
   (`scoring_subset`); a user's initial rig, when given, is always the first start. The ``n_starts`` best
   are kept.
2. **Search.** The best start is solved (optimistix least squares; by default
   `lightfit.solver.NormalLevenbergMarquardt` on the normal equations of the structured Jacobian,
   `lightfit.problem.residuals_and_jacobian`, Jacobi-scaled). Further starts are solved, one at a time,
   only while the best solution so far is not adequate: its *misfit ratio* is above
   ``FitOptions.search_misfit`` (by default three standard deviations of a reduced chi-square above 1);
   with several lights every start is solved (an adequate fit can be one of several equally good splits of
   the light between them). With a noise model the misfit ratio is the reduced chi-square; without one it
   is the residual variance over a noise variance estimated from differences of neighbouring pixels
   (raster-order neighbours of the same view), which is ~1 for a model that explains the photo up to noise
   and grows with any smooth misfit such as a light in the wrong place. An easy capture therefore costs one
   solve, and a vmapped batch does not wait for the slowest of four starts. (`misfit_ratio` is the one
   place this decision is made.) Then, for a rig with lights of two kinds, or two point or area lights, the
   **exchange moves** of the best solution (`lightfit.init.exchange_moves`: two lights swap places, e.g.
   a far point light doing a directional light's work and the directional light, or two area lights of
   different sizes each at the other's place) are solved, best closed-form cost first; one that lowers
   the cost becomes the best and its own moves are tried next (`EXCHANGE_TRIES` moves from each
   solution, at most two solves per light in all). A solve after the first whose cost is still
   `ABANDON_MARGIN` above the best solution's after `lightfit.solver.ABANDON_AFTER` steps is given up.
3. **Re-weighting.** With shot noise the weights are recomputed at the fitted model and the solution is
   solved again from itself (the same compiled solve).
4. **Assessment.** Re-anchored at the solution: residuals, Jacobian, covariance (column-equilibrated QR +
   SVD), natural units, each light's lit fraction and the chi-square with each light switched off; the cost
   after each step of the final solve (the default solver keeps it as it steps, `records_history`, so a fit
   with ``record_history`` runs the same program as one without; optimistix's solvers are stepped again
   from the same anchor when ``record_history`` is set).

The host (`lightfit.fitting`) only pads, groups and stacks problems, and turns `EngineOutput` into words
(`lightfit.uncertainty.result_from_output`). Static structure (light kinds, effects, free parameters,
options, precision, pixel bucket, batch size) is the compile key; everything else is an array, so a new
capture of the same structure and bucket compiles nothing.

**Gradients through a fit.** `solve_rig` returns the fitted rig as a JAX function of the problem: the search
is not differentiated (it is piecewise constant), and the solution's derivative comes from the implicit
function theorem at the optimum, ``d theta = -H^-1 (d grad / d problem) d problem`` with ``H`` the Hessian of
the cost (so ``jax.grad`` of a fitted intensity with respect to the observations is right; tested against a
central difference). The final weights are held fixed.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Bool, Float, Int

from lightfit import init as initial
from lightfit.compiler import jit
from lightfit.numerics import safe_divide, tall_qr_r
from lightfit.options import FitOptions, Thresholds
from lightfit.params import SOLUTION_INTENSITY_FLOOR, FreeParameters, Parameterization, natural_units
from lightfit.problem import (
    Problem,
    model_and_jacobian,
    model_values,
    residuals,
    residuals_and_jacobian,
    robust_weight,
    whitened,
    whitened_linearization,
)
from lightfit.result import status_index
from lightfit.scene import LightRig, Material
from lightfit.sensor import NoiseModel
from lightfit.solver import EVALUATION_STEPS, NormalLevenbergMarquardt

# The solver sees residuals times this constant. With Jacobi-scaled parameters J^T J is ~ identity, and
# optimistix's LM starts with damping lambda = 1; the factor makes that initial damping 1e-4 relative, so the
# first steps are Gauss-Newton-like instead of a slow crawl. It does not move the minimizer; the
# residual-change test then reads atol / 100 in whitened units (the parameter-step test is unchanged).
_DAMPING_HEADROOM = 100.0
# Singular values of the column-equilibrated whitened Jacobian below this fraction of the largest span the
# null space.
RCOND = {np.dtype(np.float32): 1e-5, np.dtype(np.float64): 1e-9}
# A parameter whose squared loading on the null space exceeds this is reported as not constrained.
NULL_LOADING = 0.5


class NoiseParameters(eqx.Module):
    """A `NoiseModel` as arrays, the encoding included (so captures with different noise levels, sRGB or
    linear, share a program)."""

    gain: Float[Array, ""]
    read_sigma: Float[Array, ""]
    quantization_step: Float[Array, ""]
    srgb: Bool[Array, ""]

    @classmethod
    def of(cls, noise: NoiseModel | None, dtype) -> NoiseParameters:
        """Host (NumPy) scalars: a program's inputs, transferred with its call."""
        if noise is None:
            return cls(*(np.zeros((), dtype) for _ in range(3)), np.asarray(True))
        return cls(np.asarray(noise.gain, dtype), np.asarray(noise.read_sigma, dtype),
                   np.asarray(noise.quantization_step, dtype), np.asarray(bool(noise.srgb)))

    def weights(self, linear: jnp.ndarray) -> jnp.ndarray:
        """Inverse standard deviations at noiseless linear values."""
        variance = NoiseModel.variance_of(linear, self.gain, self.read_sigma, self.quantization_step,
                                          self.srgb)
        return safe_divide(1.0, jnp.sqrt(variance))

    def weights_at(self, problem: Problem, rig: LightRig, material: Material) -> jnp.ndarray:
        """``(P, 3)`` weights at the model of ``rig``/``material`` (re-weighting), zero on padding rows."""
        return self.weights(model_values(problem, rig, material)) * problem.valid[:, None]


class EngineInput(eqx.Module):
    """One member of a batch.

    Attributes:
        problem: the built problem (padded to its pixel bucket).
        template: per light, its kind and fixed attributes (point attenuation; area size, samples per side and
            normal, a zero normal meaning "faces the object"), and the fixed ambient when the ambient is not
            free; its geometry is the first start when ``use_start``.
        use_start: ``()`` whether ``template`` is a user's initial guess.
        noise: the noise calibration (for re-weighting; all zero without a noise model).
    """

    problem: Problem
    template: LightRig
    use_start: Bool[Array, ""]
    noise: NoiseParameters


class EngineOutput(eqx.Module):
    """Every number a `FitResult` needs, for one member (a leading batch axis when batched).

    Attributes:
        rig, material: the solution (re-anchored: directions unit, intensities floored at
            `lightfit.params.SOLUTION_INTENSITY_FLOOR`, below what float32 images resolve).
        values, factor: ``(p,)`` natural value per entry and the factor from local to natural units.
        covariance: ``(p, p)`` of the local parameters (scaled by the reduced chi-square without a noise
            model).
        singular_values: ``(p,)`` of the column-equilibrated whitened Jacobian; unconstrained: ``(p,)`` bool.
        chi2: of the plain whitened residuals (also under a robust loss, whose covariance is then the
            sandwich estimate, `sandwich_covariance`); chi2_plain: the same; ndata: residuals that count;
            misfit: the misfit ratio at the solution (see the module docstring).
        status: optimistix result index of the final solve; steps: solver steps over every solve; starts:
            how many starts were solved (exchange moves included).
        lit_fraction: ``(K,)`` per light, the fraction of pixels that face it; chi2_off: ``(K,)`` chi-square
            (no robust loss) with that light switched off.
        finite: residuals and Jacobian finite at the solution.
        adequate: the solution is acceptable apart from the solver's stop (`verdict`): with a noise model its
            reduced chi-square (``reduced_chi2_plain``) is at most ``FitOptions.reduced_chi2_limit``, no start
            of the search scored better (``best_start_cost`` against ``solution_start_cost``, closed-form
            costs on the scoring subset).
        start_costs: ``(n_starts,)`` closed-form costs of the starts (``inf`` for starts not available).
        history: ``(max_steps + 1,)`` cost after each step of the final solve (NaN past ``history_length``;
            all NaN unless recorded).
        theta, param: the final solve's solution in its scaled coordinates (for `solve_rig`).
    """

    rig: LightRig
    material: Material
    values: Float[Array, " p"]
    factor: Float[Array, " p"]
    covariance: Float[Array, "p p"]
    singular_values: Float[Array, " p"]
    unconstrained: Bool[Array, " p"]
    chi2: Float[Array, ""]
    chi2_plain: Float[Array, ""]
    ndata: Int[Array, ""]
    misfit: Float[Array, ""]
    status: Int[Array, ""]
    steps: Int[Array, ""]
    starts: Int[Array, ""]
    lit_fraction: Float[Array, " K"]
    chi2_off: Float[Array, " K"]
    finite: Bool[Array, ""]
    adequate: Bool[Array, ""]
    reduced_chi2_plain: Float[Array, ""]
    best_start_cost: Float[Array, ""]
    solution_start_cost: Float[Array, ""]
    start_costs: Float[Array, " S"]
    history: Float[Array, " H"]
    history_length: Int[Array, ""]
    theta: Float[Array, " p"]
    param: Parameterization


# --------------------------------------------------------------------------------------------- solving


def solver_residuals(options: FitOptions):
    """The residual function handed to optimistix, ``(theta, (problem, param)) -> (3 P,)``.

    Its JVP is the structured Jacobian (`lightfit.problem.residuals_and_jacobian`) applied as a matrix: one
    pass yields residuals and Jacobian, and lineax forms ``J^T J`` from the matrix. Only ``theta`` may carry a
    tangent: the engine never differentiates through the solver loop (see `solve_rig` for gradients of a fit),
    and a tangent on the problem raises instead of being dropped silently.
    """
    # BFGS line-searches the cost: keep it O(N)
    scale = 1.0 if options.solver == "bfgs" else _DAMPING_HEADROOM

    @jax.custom_jvp
    def fn(theta, args):
        problem, param = args
        return scale * residuals(theta, (problem, param, options.robust, options.robust_scale))

    def fn_jvp(primals, tangents):
        theta, (problem, param) = primals
        theta_dot, args_dot = tangents
        if not all(isinstance(leaf, SymbolicZero) for leaf in jax.tree_util.tree_leaves(
                args_dot, is_leaf=lambda x: isinstance(x, SymbolicZero))):
            raise NotImplementedError("lightfit: the solver's residuals are differentiated in theta only; "
                                      "differentiate a fit with lightfit.engine.solve_rig")
        r, jacobian = residuals_and_jacobian(theta, problem, param, options.robust, options.robust_scale)
        tangent = jnp.zeros_like(r) if isinstance(theta_dot, SymbolicZero) else jacobian @ theta_dot
        return scale * r, scale * tangent

    fn.defjvp(fn_jvp, symbolic_zeros=True)
    return fn


def jacobi_scaled(problem: Problem, param: Parameterization, options: FitOptions) -> Parameterization:
    """``param`` with ``theta`` scaled by the whitened Jacobian's column norms at the anchor (floored at
    1e-6 of the largest, for columns the data do not see)."""
    _, jacobian = residuals_and_jacobian(param.zeros(), problem, param, options.robust, options.robust_scale)
    norms = jnp.sqrt(jnp.sum(jacobian * jacobian, axis=0))
    norms = jnp.where(jnp.isfinite(norms), norms, 1.0)
    return param.with_column_scale(jnp.maximum(norms, 1e-6 * jnp.max(norms)) + jnp.finfo(norms.dtype).tiny)


class StructuredLinearization(eqx.Module):
    """``(theta, (problem, param)) -> (r, J)``: `lightfit.problem.residuals_and_jacobian` as the default
    solver's ``linearize`` (static fields only: equal for equal options, so programs are shared)."""

    robust: str | None = eqx.field(static=True)
    robust_scale: float = eqx.field(static=True)

    def __call__(self, theta, args):
        problem, param = args
        return residuals_and_jacobian(theta, problem, param, self.robust, self.robust_scale)


def engine_solver(options: FitOptions, dtype):
    """The optimistix solver of ``options`` (`FitOptions.make_solver`), given the structured Jacobian; the
    default solver keeps the cost after each of its steps (`records_history`)."""
    return options.make_solver(dtype, linearize=StructuredLinearization(options.robust, options.robust_scale),
                               history_length=options.max_steps + EVALUATION_STEPS)


def records_history(options: FitOptions, dtype) -> bool:
    """Whether the engine's solver keeps its own convergence history (`NormalLevenbergMarquardt`, the
    default): every solve then returns the cost after each step, the fit returns the final solve's, and
    ``record_history`` is no part of the compiled program (a fit with plots and one without share it).
    Optimistix's solvers keep none: with ``record_history`` the final solve is stepped again to record it
    (`_stepped_history`)."""
    return isinstance(engine_solver(options, dtype), NormalLevenbergMarquardt)


def solve_one(problem: Problem, param: Parameterization, options: FitOptions,
              abandon_cost: Array | None = None):
    """One nonlinear solve from ``param``'s anchor: the parameterization (Jacobi-scaled, unless the solver
    scales the columns itself, as `NormalLevenbergMarquardt` does), ``theta`` in its coordinates, the cost
    ``0.5 chi2`` (``inf`` if not finite), the whitened residuals ``(3 P,)``, the status index, the step
    count, and the convergence history: ``(costs (max_steps + 1,), count)`` when the solver keeps one
    (`records_history`), else ``(costs (1,) NaN, 0)``. ``abandon_cost``: with the default solver, stop
    after `lightfit.solver.ABANDON_AFTER` steps if the cost is still above it (``inf``: never)."""
    solver = engine_solver(options, problem.observed.dtype)
    if not isinstance(solver, NormalLevenbergMarquardt):
        param = jacobi_scaled(problem, param, options)
    evaluation = _evaluation_steps(solver)
    runtime = {"abandon_cost": abandon_cost} \
        if abandon_cost is not None and isinstance(solver, NormalLevenbergMarquardt) else None
    solution = optx.least_squares(solver_residuals(options), solver, param.zeros(), args=(problem, param),
                                  options=runtime, max_steps=options.max_steps + evaluation, throw=False)
    theta = solution.value
    if isinstance(solver, NormalLevenbergMarquardt):  # it holds the residuals at its solution
        r = solution.state.residual
    else:
        r = residuals(theta, (problem, param, options.robust, options.robust_scale))
    cost = 0.5 * jnp.sum(r ** 2)
    cost = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
    steps = jnp.maximum(solution.stats["num_steps"] - evaluation, 0)
    if isinstance(solver, NormalLevenbergMarquardt):
        history = (solution.state.costs, solution.state.recorded)
    else:
        history = _empty_history(options, problem.observed.dtype)
    return param, theta, cost, r, status_index(solution.result), steps, history


def _empty_history(options: FitOptions, dtype) -> tuple[Array, Array]:
    """A history of no steps, shaped as `solve_one` returns one."""
    length = options.max_steps + EVALUATION_STEPS if records_history(options, dtype) else 1
    return jnp.full(length, jnp.nan, dtype), jnp.array(0)


def _evaluation_steps(solver) -> int:
    """optimistix steps a solver spends before its first proposed step (`lightfit.solver.EVALUATION_STEPS`
    for the default solver, whose first step evaluates the start; 0 for optimistix's, whose ``init`` does):
    ``max_steps`` and the reported step counts are of proposed steps for every solver."""
    return EVALUATION_STEPS if isinstance(solver, NormalLevenbergMarquardt) else 0


@jit(static_argnames=("options",))
def solve_starts(problem: Problem, params: Parameterization, options: FitOptions):
    """Solve one problem from a batch of anchors (leading axis of ``params``): the scaled parameterizations,
    ``theta``, cost, status index and steps per start. The solve alone (benchmarks, tests)."""
    param, theta, cost, _, status, steps, _ = jax.vmap(solve_one,
                                                       in_axes=(None, 0, None))(problem, params, options)
    return param, theta, cost, status, steps


@jit(static_argnames=("options",))
def solve_many(problems: Problem, params: Parameterization, options: FitOptions):
    """Independent solves of a stacked batch of problems, each from its own anchor (leading axes): the
    scaled parameterization, ``theta``, cost, status index and steps per member."""
    param, theta, cost, _, status, steps, _ = jax.vmap(solve_one,
                                                       in_axes=(0, 0, None))(problems, params, options)
    return param, theta, cost, status, steps


def misfit_ratio(problem: Problem, r: jnp.ndarray, num_parameters: int) -> jnp.ndarray:
    """How far the residuals ``(3 P,)`` are from noise: the reduced chi-square with a noise model; without
    one, the mean squared residual over half the mean squared difference of raster-order neighbours in the
    same view (a noise-variance estimate that a smooth misfit does not inflate). ~1 for an adequate model."""
    r = r.reshape(problem.observed.shape)
    valid = problem.valid
    ndata = 3 * jnp.sum(valid)
    squares = jnp.sum(r * r)
    if problem.noise_known:
        return squares / jnp.maximum(ndata - num_parameters, 1)
    pair = valid[1:] & valid[:-1] & (problem.view_index[1:] == problem.view_index[:-1])
    differences = jnp.sum(jnp.where(pair[:, None], (r[1:] - r[:-1]) ** 2, 0.0))
    noise_variance = differences / jnp.maximum(2.0 * 3 * jnp.sum(pair), 1)
    mean_square = squares / jnp.maximum(ndata - num_parameters, 1)
    return jnp.where(noise_variance > 0, mean_square / jnp.maximum(noise_variance, jnp.finfo(r.dtype).tiny),
                     jnp.where(mean_square > 0, jnp.inf, 1.0))


def _stepped_history(problem: Problem, param: Parameterization, options: FitOptions) -> tuple:
    """Cost after each step of an optimistix solver (one that keeps no history, `records_history`) from
    ``param``'s anchor (already Jacobi-scaled), stepped with the solver's own ``init``/``step``/``terminate``
    as optimistix iterates: ``(max_steps + 1,)`` costs (the start's first, NaN after the last step) and
    their count."""
    solver = engine_solver(options, problem.observed.dtype)
    residual_fn = solver_residuals(options)
    args = (problem, param)

    def fn(y, a):
        return residual_fn(y, a), None

    def cost(y):
        return 0.5 * jnp.sum(residuals(y, (problem, param, options.robust, options.robust_scale)) ** 2)

    y0 = param.zeros()
    f_struct = jax.ShapeDtypeStruct((problem.num_pixels * 3,), problem.observed.dtype)
    state = solver.init(fn, y0, args, {}, f_struct, None, frozenset())
    dynamic, static = eqx.partition(state, eqx.is_array)
    history = jnp.full(options.max_steps + 1, jnp.nan, problem.observed.dtype).at[0].set(cost(y0))
    done0, _ = solver.terminate(fn, y0, args, {}, state, frozenset())

    def cond(carry):
        _, _, count, done, _ = carry
        return (~done) & (count <= options.max_steps)

    def body(carry):
        y, dynamic, count, _, history = carry
        state = eqx.combine(static, dynamic)
        y, state, _ = solver.step(fn, y, args, {}, state, frozenset())
        done, _ = solver.terminate(fn, y, args, {}, state, frozenset())
        history = history.at[count].set(cost(y))
        return y, eqx.partition(state, eqx.is_array)[0], count + 1, done, history

    _, _, count, _, history = jax.lax.while_loop(cond, body, (y0, dynamic, jnp.array(1), done0, history))
    return history, count


# ------------------------------------------------------------------------------------------ assessment


def covariance_from_jacobian(jacobian: jnp.ndarray, scale) -> tuple:
    """``scale * (J^T J)^+`` from the whitened Jacobian ``(N, p)``: covariance ``(p, p)``, singular values and
    the not-constrained mask, on the device.

    The rank is decided on the column-equilibrated Jacobian ``J D^-1`` (``D`` its column norms), so that what
    counts as "not constrained" is a linear dependence between parameters, not a parameter measured in small
    units: an intensity anchored at its floor (a log-parameter near zero) has a column ~1e-8 of the others and
    fell below ``rcond`` in raw units, reported "not constrained" with an error bar of ~0, although the data
    pin it to ``0 +- sigma``. Columns that are exactly zero (a light that reaches no pixel) stay in the null
    space. A QR first reduces ``J D^-1`` to its ``(p, p)`` triangle (the same singular values), whose SVD is
    then cheap on any device.
    """
    dtype = jacobian.dtype
    p = jacobian.shape[1]
    finite = jnp.all(jnp.isfinite(jacobian))
    jacobian = jnp.where(finite, jacobian, 0.0)
    norms = jnp.sqrt(jnp.sum(jacobian ** 2, axis=0))
    seen = norms > 1e-30
    column = jnp.where(seen, norms, 1.0)
    triangle = tall_qr_r(jacobian / column)
    _, s, vt = jnp.linalg.svd(triangle)
    rcond = RCOND.get(np.dtype(dtype), 1e-9)
    keep = s > rcond * jnp.where(s[0] > 0, s[0], 1.0)
    inverse = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0) ** 2, 0.0)
    matrix = scale * ((vt.T * inverse) @ vt) / jnp.outer(column, column)
    loading = jnp.sum(jnp.where(keep[:, None], 0.0, vt) ** 2, axis=0)
    unconstrained = (loading > NULL_LOADING) | ~seen | ~finite
    matrix = jnp.where(finite, matrix, jnp.zeros((p, p), dtype))
    return matrix, jnp.where(finite, s, 0.0), unconstrained


def sandwich_covariance(r: jnp.ndarray, jacobian: jnp.ndarray, options: FitOptions):
    """The robust (M-estimator) covariance ``H^-1 M H^-1`` from plain whitened residuals ``(N,)`` and their
    Jacobian ``(N, p)``: ``H = J^T W J`` with the IRLS weights ``W = psi(r) / r`` of ``options.robust``
    (the Gauss-Newton Hessian of the robust cost), ``M = sum_i psi(r_i)^2 J_i^T J_i`` (the scores' outer
    products). It needs no noise scale: for Gaussian noise without outliers it is ``sigma^2 (J^T J)^-1``.
    Singular values and the not-constrained mask are those of ``sqrt(W) J`` (`covariance_from_jacobian`)."""
    weight = robust_weight(r, options.robust, options.robust_scale)
    finite = jnp.all(jnp.isfinite(jacobian)) & jnp.all(jnp.isfinite(r))
    jacobian = jnp.where(finite, jacobian, 0.0)
    bread_inverse, singular_values, unconstrained = covariance_from_jacobian(
        jnp.sqrt(weight)[:, None] * jacobian, 1.0)
    score = (weight * jnp.where(finite, r, 0.0))[:, None] * jacobian
    return bread_inverse @ (score.T @ score) @ bread_inverse, singular_values, unconstrained


def assess_solution(problem: Problem, free: FreeParameters, rig: LightRig, material: Material,
                    options: FitOptions):
    """Numbers at a solution (re-anchored there): see `EngineOutput`."""
    param = Parameterization.anchored(rig, material, free, problem.length_scale, SOLUTION_INTENSITY_FLOOR)
    rig, material = param.unpack(param.zeros())  # the anchored (normalized, floored unseen) solution itself
    # One pass of the shader: the model, its Jacobian and each light's own image (to switch it off).
    model, model_jacobian, images = model_and_jacobian(param.zeros(), problem, param)
    r, jacobian = whitened_linearization(problem, model, model_jacobian, options.robust, options.robust_scale)
    ndata = 3 * jnp.sum(problem.valid)
    nfree = jnp.maximum(ndata - free.size, 1)
    if options.robust is None:
        chi2 = jnp.sum(r ** 2)
        finite = jnp.isfinite(chi2) & jnp.all(jnp.isfinite(jacobian))
        scale = 1.0 if problem.noise_known else chi2 / nfree
        covariance, singular_values, unconstrained = covariance_from_jacobian(jacobian, scale)
    else:  # chi2 of the plain whitened residuals; the M-estimator's sandwich covariance
        plain_r, plain_jacobian = whitened_linearization(problem, model, model_jacobian, None, 0.0)
        chi2 = jnp.sum(plain_r ** 2)
        finite = jnp.isfinite(chi2) & jnp.all(jnp.isfinite(plain_jacobian))
        covariance, singular_values, unconstrained = sandwich_covariance(plain_r, plain_jacobian, options)
    values, factor = natural_units(rig, material, free, problem.length_scale, SOLUTION_INTENSITY_FLOOR)
    plain = chi2  # (both branches above: the plain whitened residuals' chi-square)
    # Each light switched off: the image is linear in the lights.
    chi2_off = jnp.stack([jnp.sum(whitened(problem, model - image, None, 0.0) ** 2) for image in images]) \
        if rig.lights else jnp.zeros(0, chi2.dtype)
    lit = jnp.stack([initial.lit_fraction(problem, light) for light in rig.lights]) if rig.lights \
        else jnp.zeros(0, chi2.dtype)
    return dict(rig=rig, material=material, values=values, factor=factor, covariance=covariance,
                singular_values=singular_values, unconstrained=unconstrained, chi2=chi2, chi2_plain=plain,
                ndata=ndata.astype(jnp.int32), misfit=misfit_ratio(problem, r, free.size),
                lit_fraction=lit, chi2_off=chi2_off, finite=finite)


def verdict(member: EngineInput, free: FreeParameters, rig: LightRig, material: Material, numbers: dict,
            start_costs: jnp.ndarray, options: FitOptions, thresholds: Thresholds) -> dict:
    """Whether the solution is *adequate*, apart from whether the solver stopped cleanly.

    Not adequate when (a) with a noise model, the reduced chi-square (without the robust loss) is above
    ``thresholds.reduced_chi2_limit(nfree)`` (by default the 99.9% quantile: the data contradict the model
    at the solution); or (b) a start of the search scored a
    closed-form cost more than 2% below the solution's own closed-form cost on the same pixels and weights:
    a better basin exists that the solves did not reach. Neither is judged under a robust loss: it declares
    outliers expected, and its solution does not minimize the plain cost.

    Returns ``adequate``, ``reduced_chi2_plain``, ``best_start_cost`` and ``solution_start_cost``.
    """
    problem = scoring_subset(member.problem)
    nfree = jnp.maximum(numbers["ndata"] - free.size, 1)
    reduced = numbers["chi2_plain"] / nfree
    _, own = initial.solve_intensities(problem, rig, material, free.ambient)
    best_start = jnp.min(jnp.where(jnp.isfinite(start_costs), start_costs, jnp.inf))
    # (With a robust loss the solution does not minimize the plain cost the starts were scored by.)
    better_basin = (best_start < 0.98 * own) if options.robust is None else jnp.array(False)
    # A robust loss declares outliers expected (an unmodelled shadow): their plain chi-square is no verdict.
    fits_noise = (reduced <= thresholds.reduced_chi2_limit(nfree)) \
        if member.problem.noise_known and options.robust is None else jnp.array(True)
    return dict(adequate=fits_noise & ~better_basin, reduced_chi2_plain=reduced, best_start_cost=best_start,
                solution_start_cost=own)


# ---------------------------------------------------------------------------------------------- program


def _tree_select(predicate, on_true, on_false):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(predicate, a, b), on_true, on_false)


def _take(tree, index):
    return jax.tree_util.tree_map(lambda x: x[index], tree)


def _shininess_materials(problem: Problem, free: FreeParameters) -> tuple[Material, jnp.ndarray]:
    """The known material and, when ``n`` is free and traced, copies at the shininess ladder: stacked
    materials ``(M,)`` and whether each is a distinct start (``(M,)`` bool: a rung within 25% of the known
    ``n`` is left out)."""
    material = problem.material
    if not (free.shininess and problem.effects.specular):
        return jax.tree_util.tree_map(lambda x: x[None], material), jnp.ones(1, bool)
    n0 = material.shininess
    ladder = jnp.asarray(initial.SHININESS_LADDER, n0.dtype)
    shininess = jnp.concatenate([n0[None], ladder])
    distinct = jnp.concatenate([jnp.ones(1, bool), jnp.abs(n0 - ladder) > 0.25 * ladder])
    stacked = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (len(shininess),) + x.shape), material)
    return eqx.tree_at(lambda m: m.shininess, stacked, shininess), distinct


# Candidates are scored on at most about this many pixels (an even stride through the problem's rows): ranking
# geometries needs far fewer pixels than the final fit, and the cost of scoring stops growing with the image.
SCORING_PIXELS = 4096


def scoring_subset(problem: Problem, pixels: int = SCORING_PIXELS) -> Problem:
    """Every ``k``-th row of ``problem`` (static ``k``, so at most ~``pixels`` rows) for scoring starts."""
    stride = max(1, -(-problem.num_pixels // pixels))
    if stride == 1:
        return problem

    def every(x):
        return x[::stride]

    return eqx.tree_at(lambda p: (p.gbuffer, p.observed, p.weights, p.valid, p.view_index), problem,
                       (problem.gbuffer.map_pixels(every), every(problem.observed), every(problem.weights),
                        every(problem.valid), every(problem.view_index)))


def first_round(options: FitOptions, free: FreeParameters) -> int:
    """How many of the search's starts are always solved: ``n_starts`` with several lights (equally good
    splits of the light between them, see `solve_from_starts`), else the best one."""
    return options.n_starts if len(free.kinds) > 1 else 1


def scanned_starts(options: FitOptions, free: FreeParameters, problem: Problem, beam: int) -> int:
    """How many of the search's best starts begin at the shininess their closed-form cost prefers
    (`lightfit.init.search_starts`' ``scan_shininess``; 0 unless n is free and traced): with several lights
    every start, the beam ranked after the scan (scanning only the four best at their rungs left recovery
    scene 94 a wrong success; scanning all eight reached its global basin); with one light the best, the
    one start solved unless the fit is not adequate."""
    if not (free.shininess and problem.effects.specular):
        return 0
    return beam if len(free.kinds) > 1 else first_round(options, free)


def search_width(options: FitOptions, materials: int) -> int:
    """How many starts the search keeps: ``n_starts`` to solve and as many in reserve (solved only while
    the fit is not adequate), and at least one per shininess rung."""
    return max(2 * options.n_starts, materials)


def select_starts(member: EngineInput, free: FreeParameters, options: FitOptions):
    """The starts, stacked, best first: the user's rig when given, then the search's distinct rigs
    (`lightfit.init.search_starts` on the scoring subset of pixels), their materials, and their closed-form
    costs on that subset (``nan`` for the user's rig, ``inf`` for a start not available)."""
    problem, template = scoring_subset(member.problem), member.template
    materials, usable = _shininess_materials(problem, free)
    beam = search_width(options, usable.shape[0])
    rigs, found, costs = initial.search_starts(problem, template, materials, usable, free.ambient, beam,
                                               options.n_candidates, options.seed,
                                               scan_shininess=scanned_starts(options, free, problem, beam))
    stacked = jax.tree_util.tree_map(lambda first, rest: jnp.concatenate([first[None], rest]), template, rigs)
    starts_material = jax.tree_util.tree_map(lambda first, rest: jnp.concatenate([first[None], rest]),
                                             problem.material, found)
    ranked = jnp.concatenate([jnp.where(member.use_start, -jnp.inf, jnp.inf)[None], costs])
    order = jnp.argsort(ranked)  # the user's rig first when given, unavailable starts last
    start_costs = jnp.where(jnp.isneginf(ranked[order]), jnp.nan, ranked[order])
    return _take(stacked, order), _take(starts_material, order), start_costs


def fit_member(member: EngineInput, free: FreeParameters, options: FitOptions,
               thresholds: Thresholds) -> EngineOutput:
    """The whole fit of one member (module docstring); jit- and vmap-able. ``thresholds``: the acceptance
    levels as arrays (`Thresholds.of` the options)."""
    return _fit_core(member, free, options, thresholds)[0]


def _fit_core(member: EngineInput, free: FreeParameters, options: FitOptions,
              thresholds: Thresholds) -> tuple[EngineOutput, Array]:
    """`fit_member` and the weights its final solve used."""
    rigs, materials, start_costs = select_starts(member, free, options)
    weights, param, theta, status, steps, solved, history = solve_from_starts(member, rigs, materials,
                                                                              start_costs, free, options,
                                                                              thresholds)
    return assess_fit(member, weights, param, theta, status, steps, solved, start_costs, free, options,
                      thresholds, history), weights


# The solve loop's phases (`solve_from_starts`).
_SEARCH, _EXCHANGE, _REWEIGHT, _DONE = range(4)
# Exchange moves (`lightfit.init.exchange_moves`) solved from one solution before giving up on it, and the
# relative cost decrease that makes a move's solution the new best (two solves of one basin differ by
# rounding only).
EXCHANGE_TRIES = 2
EXCHANGE_GAIN = 1e-4
# A solve of a start or of an exchange move whose cost is still this fraction above the best solution's
# after `lightfit.solver.ABANDON_AFTER` steps is given up: it would not be kept. A start in a wrong basin
# takes the longest to converge (40-100 steps where the global basin's start takes 10-30, in directional +
# point rigs on a sphere), and solving such starts to the end was most of a multi-light fit's steps. Only
# once the best is adequate (`solve_from_starts`): a start is never given up in favour of a rejected fit.
ABANDON_MARGIN = 0.25


def solve_from_starts(member: EngineInput, rigs: LightRig, materials: Material, start_costs: Array,
                      free: FreeParameters, options: FitOptions, thresholds: Thresholds,
                      abandon_margin: float = ABANDON_MARGIN):
    """The search's solves, the exchange moves and the re-weighting (module docstring, steps 2-3) from
    `select_starts`' ranked starts: the final weights, the solution's parameterization and ``theta``, its
    status index, the solver steps over every solve, the number of starts solved (exchange moves
    included; abandoned solves too) and the solution's solve's history (`solve_one`). ``abandon_margin``:
    see `ABANDON_MARGIN` (``inf``: every solve runs to its end)."""
    problem = member.problem
    count = start_costs.shape[0]
    reweight = options.reweight & (member.noise.gain > 0)

    def anchor(rig, material):
        return Parameterization.anchored(rig, material, free, problem.length_scale)

    first_rig, first_material = _take(rigs, 0), _take(materials, 0)
    first_param = anchor(first_rig, first_material)  # a placeholder until the first solve
    dtype = problem.observed.dtype
    # Exchange moves exist for rigs with lights of two kinds, or two point or area lights (static; a move
    # that only relabels two lights has an infinite closed-form cost and is not solved). Each solve is a
    # start; at most two per light in all, `EXCHANGE_TRIES` from each solution.
    pairs = len(initial.exchange_pairs(free.kinds))
    exchange_budget = 2 * len(free.kinds)
    no_moves = (jax.tree_util.tree_map(lambda x: jnp.zeros((max(pairs, 1),) + x.shape, x.dtype), first_rig),
                first_material, jnp.full(max(pairs, 1), jnp.inf, dtype))
    # carry: next start, phase, weights, best (param, theta, cost, misfit, status, history), steps so far,
    # starts solved (the search's ``next_start`` and the exchanges), exchange moves (rigs, their material,
    # closed-form costs; best first), moves tried from the best
    no_history = _empty_history(options, dtype)
    carry = (jnp.array(0), jnp.array(_SEARCH), problem.weights, first_param, first_param.zeros(),
             jnp.array(jnp.inf, dtype), jnp.array(jnp.inf, dtype), jnp.array(0), no_history, jnp.array(0),
             jnp.array(0), no_moves, jnp.array(0))

    nfree = jnp.maximum(3 * jnp.sum(problem.valid) - free.size, 1).astype(dtype)
    threshold = thresholds.search_limit(nfree).astype(dtype)
    # With several lights an adequate fit can still be one of several equally good splits of the light
    # between them (two lights 1 deg apart: one bright, one parked dim 30 deg away, at the same chi-square
    # as a close pair): the first n_starts starts are all solved and the best kept, and the flags judge the
    # split. The reserve (the search's further distinct rigs) is solved only while the fit is not adequate.
    always = first_round(options, free)
    scoring = scoring_subset(problem)

    def moves_from(param, theta):  # best closed-form cost first
        rig, material = param.unpack(theta)
        moved, costs = initial.exchange_moves(scoring, rig, material, free.ambient)
        order = jnp.argsort(costs)
        return _take(moved, order), material, costs[order]

    def cond(carry):
        return carry[1] < _DONE

    def body(carry):
        next_start, phase, weights, best_param, best_theta, best_cost, best_misfit, best_status, \
            best_history, steps, solved, moves, tried = carry
        searching, exchanging = phase == _SEARCH, phase == _EXCHANGE
        best_rig, best_material = best_param.unpack(best_theta)
        start = anchor(_take(rigs, next_start), _take(materials, next_start))
        if pairs:  # else there is no exchange phase
            moved, moved_material, _ = moves
            start = _tree_select(searching, start,
                                 anchor(_take(moved, jnp.minimum(tried, pairs - 1)), moved_material))
        param = _tree_select(searching | exchanging, start, anchor(best_rig, best_material))
        current = problem.with_weights(weights)
        # A start or exchange move still far above the best solution after a few steps is given up (it
        # would not be kept; the first solve has no best to catch), but only once that best is adequate:
        # while it is not, the start that reaches the global basin may be the slow one, and it is solved
        # to its end (recovery scenes 242 and 262, three area lights: abandoned after ten steps 25% above
        # an inadequate best, the global basin was lost). The re-weighting solve, from the best itself,
        # always runs to its end.
        abandon = jnp.where((searching | exchanging) & (best_misfit <= threshold),
                            (1.0 + abandon_margin) * best_cost, jnp.inf)
        param, theta, cost, r, status, taken, history = solve_one(current, param, options, abandon)
        misfit = misfit_ratio(current, r, free.size)
        better = jnp.where(searching, cost < best_cost,
                           jnp.where(exchanging, cost < (1 - EXCHANGE_GAIN) * best_cost, jnp.isfinite(cost)))
        best_param, best_theta, best_history = _tree_select(better, (param, theta, history),
                                                            (best_param, best_theta, best_history))
        best_cost, best_misfit, best_status = (jnp.where(better, new, old) for new, old in
                                               ((cost, best_cost), (misfit, best_misfit),
                                                (status, best_status)))
        next_start = next_start + searching
        more = searching & ((best_misfit > threshold) | (next_start < always)) & (next_start < count) \
            & ~jnp.isposinf(start_costs[jnp.minimum(next_start, count - 1)])
        # Exchange moves from the best solution: on leaving the search, and again whenever one improved it.
        fresh = (searching & ~more) | (exchanging & better)
        if pairs:
            moves = jax.lax.cond(fresh, moves_from, lambda *_: moves, best_param, best_theta)
        tried = jnp.where(fresh, 0, tried + exchanging)
        solved = solved + searching + exchanging
        exchange = jnp.array(False)
        if pairs:
            untried = moves[2][jnp.minimum(tried, pairs - 1)]  # the next move's closed-form cost
            exchange = ((searching & ~more) | exchanging) & (tried < min(EXCHANGE_TRIES, pairs)) \
                & (solved - next_start < exchange_budget) & jnp.isfinite(untried)
        go_reweight = ~(searching & more) & ~exchange & (phase < _REWEIGHT) & reweight
        phase = jnp.where(searching & more, _SEARCH,
                          jnp.where(exchange, _EXCHANGE, jnp.where(go_reweight, _REWEIGHT, _DONE)))
        if options.reweight:
            rig, material = best_param.unpack(best_theta)
            reweighted = member.noise.weights_at(problem, rig, material)
            weights = jnp.where(go_reweight, reweighted, weights)
        return (next_start, phase, weights, best_param, best_theta, best_cost, best_misfit, best_status,
                best_history, steps + taken, solved, moves, tried)

    _, _, weights, param, theta, _, _, status, history, steps, solved, *_ = jax.lax.while_loop(cond, body,
                                                                                                carry)
    return weights, param, theta, status, steps, solved, history


def assess_fit(member: EngineInput, weights: Array, param: Parameterization, theta: Array, status: Array,
               steps: Array, solved: Array, start_costs: Array, free: FreeParameters, options: FitOptions,
               thresholds: Thresholds, history: tuple[Array, Array]) -> EngineOutput:
    """The `EngineOutput` of the solution ``param``/``theta`` fitted with ``weights`` (module docstring,
    step 4); ``history``: its solve's (`solve_one`), or none when the solver keeps none."""
    problem = member.problem
    final = problem.with_weights(weights)
    rig, material = param.unpack(theta)
    numbers = assess_solution(final, free, rig, material, options)
    numbers.update(verdict(member, free, rig, material, numbers, start_costs, options, thresholds))
    history, length = history
    if options.record_history and not records_history(options, problem.observed.dtype):
        history, length = _stepped_history(final, param, options)
    return EngineOutput(**numbers, status=status, steps=steps, starts=solved, start_costs=start_costs,
                        history=history, history_length=length, theta=theta, param=param)


def fit_program(members: EngineInput, free: FreeParameters, options: FitOptions) -> EngineOutput:
    """The compiled program: fit every member of a stacked batch (leading axis, vmapped) and return the
    stacked `EngineOutput`. Its key is ``free`` and `_program_key` of the options, with the shapes; the
    acceptance levels are inputs (`Thresholds`), so fits that differ only in them share the program.

    A batch of one is `fit_member` of that member, unbatched (the same function, without ``vmap``): under
    ``vmap`` every loop and conditional of a member turns into selects that evaluate both sides, and XLA's
    CPU fusion loses the boundary that keeps the shading from being recomputed inside each loop of the
    residuals (`lightfit.problem.materialized`)."""
    thresholds = Thresholds.of(options, members.problem.observed.dtype)
    return _fit_program(members, thresholds, free, _program_key(options, members.problem.observed.dtype))


def fit_one(member: EngineInput, free: FreeParameters, options: FitOptions) -> EngineOutput:
    """`fit_program` of a batch of one from the member itself (no leading axis): the host stacks nothing,
    the program returns the `EngineOutput` with a batch axis of 1."""
    thresholds = Thresholds.of(options, member.problem.observed.dtype)
    return _fit_program_of_one(member, thresholds, free, _program_key(options, member.problem.observed.dtype))


def _program_key(options: FitOptions, dtype) -> FitOptions:
    """``options.program_key()``, without ``record_history`` when the solver keeps its history anyway
    (`records_history`): a fit with convergence plots and one without run the same program."""
    key = options.program_key()
    return dataclasses.replace(key, record_history=False) if records_history(options, dtype) else key


@jit(static_argnames=("free", "options"))
def _fit_program_of_one(member: EngineInput, thresholds: Thresholds, free: FreeParameters,
                        options: FitOptions) -> EngineOutput:
    return _fit_as_batch_of_one(member, thresholds, free, options)


def _fit_as_batch_of_one(member: EngineInput, thresholds: Thresholds, free: FreeParameters,
                         options: FitOptions) -> EngineOutput:
    """`fit_member` unbatched, its output given a batch axis of 1 (see `fit_program`)."""
    return jax.tree_util.tree_map(lambda x: x[None], fit_member(member, free, options, thresholds))


def _fit_members(members: EngineInput, thresholds: Thresholds, free: FreeParameters,
                 options: FitOptions) -> EngineOutput:
    if jax.tree_util.tree_leaves(members)[0].shape[0] == 1:
        member = jax.tree_util.tree_map(lambda x: x[0], members)
        return _fit_as_batch_of_one(member, thresholds, free, options)
    return jax.vmap(lambda member: fit_member(member, free, options, thresholds))(members)


@jit(static_argnames=("free", "options"))
def _fit_program(members: EngineInput, thresholds: Thresholds, free: FreeParameters,
                 options: FitOptions) -> EngineOutput:
    return _fit_members(members, thresholds, free, options)


@jit(static_argnames=("free", "options", "mesh"))
def _sharded_fit_program(members: EngineInput, thresholds: Thresholds, free: FreeParameters,
                     options: FitOptions, mesh: jax.sharding.Mesh) -> EngineOutput:
    """`_fit_members` on each device's slice of the batch: one SPMD program (compiled once for every
    device), no communication (each device runs its own loops; ``check_vma`` off, as nothing is reduced
    across devices)."""
    batch = jax.sharding.PartitionSpec(mesh.axis_names[0])
    replicated = jax.sharding.PartitionSpec()
    return jax.shard_map(lambda m, t: _fit_members(m, t, free, options), mesh=mesh,
                         in_specs=(batch, replicated), out_specs=batch, check_vma=False)(members, thresholds)


def shards_in_one_program(options: FitOptions, dtype) -> bool:
    """Whether a batch over several devices runs as one SPMD program (`_sharded_fit_program`): when the
    engine's solver is `NormalLevenbergMarquardt` (the default). lineax's operators inside optimistix's
    other solvers fail their structure checks under ``shard_map``; those batches run one program per
    device."""
    return isinstance(engine_solver(options, dtype), NormalLevenbergMarquardt)


def fit_on_devices(members: EngineInput, free: FreeParameters, options: FitOptions, devices) -> EngineOutput:
    """`fit_program` with the batch (leading axis a multiple of the device count) split evenly over
    ``devices``: each device fits its own slice with no communication between devices (members are
    independent). With the default solver that is one program compiled once (`shards_in_one_program`);
    otherwise one program per device, dispatched asynchronously. (A single program with the batch axis
    sharded by jit's partitioner put a cross-device predicate into every loop iteration, and XLA's CPU
    backend deadlocked on it with forced host devices; ``shard_map`` keeps every loop local.)"""
    if len(devices) == 1:
        return fit_program(members, free, options)
    dtype = members.problem.observed.dtype
    if shards_in_one_program(options, dtype):
        mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        thresholds = Thresholds.of(options, dtype)
        return _sharded_fit_program(jax.device_put(members, sharding), thresholds, free,
                                    _program_key(options, dtype), mesh)
    size = jax.tree_util.tree_leaves(members)[0].shape[0] // len(devices)
    outs = [fit_program(jax.device_put(jax.tree_util.tree_map(lambda x, k=k: x[k * size:(k + 1) * size],
                                                              members), device), free, options)
            for k, device in enumerate(devices)]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *outs)


# ------------------------------------------------------------------------------------ gradients of a fit


def _cost_gradient(theta, problem: Problem, param: Parameterization, options: FitOptions):
    def cost(t):
        return 0.5 * jnp.sum(residuals(t, (problem, param, options.robust, options.robust_scale)) ** 2)

    return jax.grad(cost)(theta)


def _implicit_optimum(theta, problem: Problem, param: Parameterization, options: FitOptions):
    """``theta`` (an optimum of the cost for ``problem``) as a function of ``problem`` whose derivative is
    the implicit function theorem's."""
    theta = jax.lax.stop_gradient(theta)
    param = jax.lax.stop_gradient(param)

    @jax.custom_jvp
    def optimum(problem):
        return theta

    @optimum.defjvp
    def optimum_jvp(primals, tangents):
        (problem,), (problem_dot,) = primals, tangents
        gradient_dot = jax.jvp(lambda pr: _cost_gradient(theta, pr, param, options), (problem,),
                               (problem_dot,))[1]
        hessian = jax.jacfwd(lambda t: _cost_gradient(t, problem, param, options))(theta)
        return theta, -jnp.linalg.pinv(hessian, rtol=1e-10) @ gradient_dot

    return optimum(problem)


def solve_rig(problem: Problem, free: FreeParameters, *, options: FitOptions = FitOptions(),
              template: LightRig, use_start: bool = False, noise: NoiseModel | None = None
              ) -> tuple[LightRig, Material]:
    """The fitted rig and material as JAX functions of ``problem`` (differentiable: module docstring).

    Args:
        template: per light its kind and fixed attributes (see `EngineInput`), its geometry the first start
            when ``use_start``; `lightfit.fitting.template_rig` builds one.
    """
    member = EngineInput(jax.lax.stop_gradient(problem), template, jnp.asarray(use_start),
                         NoiseParameters.of(noise, problem.observed.dtype))
    out, weights = _fit_core(member, free, dataclasses.replace(options, record_history=False),
                             Thresholds.of(options, problem.observed.dtype))
    final = problem.with_weights(jax.lax.stop_gradient(weights))
    theta = _implicit_optimum(out.theta, final, out.param, options)
    return out.param.unpack(theta)
