"""`NormalLevenbergMarquardt`: Levenberg–Marquardt on the small normal equations, the engine's default solver
(``FitOptions(solver="lm")``, ``linear_solver="structured"``; see `lightfit.options`).

An optimistix solver (an `optimistix.AbstractLeastSquaresSolver`, run by `optimistix.least_squares`) written
for this problem's shape: millions of residuals, a handful of parameters. Each iteration

1. evaluates the residuals ``r`` and the Jacobian ``J`` at the proposed point in one pass (the structured
   `lightfit.problem.residuals_and_jacobian`, handed in as ``linearize``; without one, ``jax.jacfwd`` of the
   residual function), and from them the ``p x p`` normal equations ``H = D^-1 J^T J D^-1`` and
   ``g = D^-1 J^T r``, with ``D`` the Jacobian's column norms at the start (Jacobi scaling: one unit of a
   scaled step is about one standard error when the residuals are whitened);
2. accepts the point when the cost fell by more than ``1e-4`` of the quadratic model's prediction, and
   adapts the damping ``lambda`` as Nielsen does (divide by up to 3 after a good step, double -- then 4x,
   8x, ... -- after a rejected one). The fall is ``0.5 sum (r - r') (r + r')``, not a difference of two
   large sums; for steps below `SMALL_STEP` it is the trapezoid rule ``-(g + g') . delta / 2`` on the
   gradients at both ends (exact for a quadratic cost): in float32 the rounding of the residuals of a large
   image makes any cost change below ~1e-3 (chi-square units) noise, which would take or reject the last
   steps of a solve by chance. The trapezoid rule is used only while the direct change is within that
   rounding (`ROUNDING_BOUND`): a small scaled step can still leap into a flat region (a log-intensity whose
   column was ~0 at the start, every pixel then saturated), where the gradients at both ends predict a fall
   and the cost rose by five orders of magnitude (the dim 8-bit hard case ``dark_peak_1pct``);
3. solves ``(H + lambda I) delta = -g`` by Cholesky for the next step (``p x p``: microseconds).

It stops, successfully, when the next step is below ``atol + rtol * |y|`` in the RMS norm of scaled
parameters: the point is then within that many standard errors of the optimum (the test is on quantities of
size ``p``, whose rounding in float32 is far below the tolerance -- a test on the change of the residuals, as
optimistix's Cauchy criterion makes, sits at float32's resolution of the cost and let the step count wander
between 5 and 18 for draws of one easy capture), or when the Newton decrement ``g^T H^-1 g`` at the current
point, the chi-square a Gauss-Newton step could still gain, and the gain of the step just taken are below
`DECREMENT_TOLERANCE` ``sqrt(eps)`` of the residual variance: the scaled step measures each parameter with the
others held, which along a correlated valley is far below its real standard error, while the decrement
measures the step in the Hessian's own metric. A point of non-finite residuals or Jacobian is never accepted;
a non-finite start stops at once with ``RESULTS.nonfinite``.

With ``options={"abandon_cost": c}`` (``optimistix.least_squares``' runtime options; a scalar array) a solve
also stops once it has taken `ABANDON_AFTER` steps and its cost is still above ``c``: the engine's solve loop
gives up on a start or exchange move that cannot catch the best solution so far (`lightfit.engine`). Its
status is then successful, and its cost says why it stopped.

``init`` evaluates nothing: the first ``step`` evaluates the start (the step is zero, and it is taken if the
residuals there are finite), so a compiled solve holds one copy of the residual-and-Jacobian code, inside
its loop, not a second one before it (that copy was ~12% of a whole fit's program and of its compile time).
optimistix's step count therefore includes that evaluation (`EVALUATION_STEPS`): a start that is already
optimal (the re-weighting solve from a solution) costs one evaluation and no proposed step.

Compared with `optimistix.LevenbergMarquardt` (lineax operators around a ``jax.linearize`` of the residuals),
there is no operator materialization, no ``J v`` products for the trust region's prediction and no second
evaluation per step.
"""

from __future__ import annotations

from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

# Damping at the start, relative to the scaled Hessian's unit diagonal: Gauss–Newton-like first steps.
INITIAL_DAMPING = 1e-4
# Damping bounds: the floor keeps the Cholesky factorization of a nearly singular H (a parameter the data do
# not see) well defined in float32; the ceiling only prevents overflow (its steps are ~0 anyway).
MIN_DAMPING = 1e-7
MAX_DAMPING = 1e20
# A step is taken when the cost fell by at least this fraction of the quadratic model's prediction.
ACCEPT_RATIO = 1e-4
# Steps up to this size (RMS of scaled parameters: ~0.1 standard errors) are judged by the trapezoid rule.
SMALL_STEP = 0.1
# ... and only while the direct change is below this many float epsilons of the cost (its rounding in a sum
# of many residuals, each rounded relative to a model value up to ~1e3 times the residual).
ROUNDING_BOUND = 1e4
# optimistix counts this many steps before the first proposed one: the evaluation of the start.
EVALUATION_STEPS = 1
# A solve also stops when the Gauss-Newton step from the current point, measured in the Hessian's own metric
# (the Newton decrement ``g^T H^-1 g``: the chi-square the step would still gain), and the chi-square the
# step just taken gained are both below this many ``sqrt(eps)`` of the residual variance per datum: in
# float32 4e-3 (the optimum within ~0.06 standard errors in every direction, correlated ones included, where
# float32 resolves the valley), in float64 2e-7 (4e-4 standard errors). The step test alone measures steps in
# Jacobi-scaled units, each parameter's error with the others held, which along a correlated valley (a point
# light's distance against its intensity) is far below its real error: a directional + point fit at 64² in
# float32 sat 10-15 steps at a cost that no longer changed (decrement ~1e-3 of the variance: the floor of
# its rounding there) before the step test ended it. On a linear valley of condition ~1e8 (two columns
# correlated to 1 - 1e-8) float32 resolves the optimum to ~0.15 standard errors only: the solve stops there
# after 3 steps, where the step test alone ran 40 to 200 (``max_steps``) steps and ended 0.03-0.14 away.
DECREMENT_TOLERANCE = 12.0
# Proposed steps after which a solve with an ``abandon_cost`` option stops if its cost is still above it.
ABANDON_AFTER = 10


class _State(eqx.Module):
    residual: Float[Array, " N"]  # at the current (last accepted) point
    hessian: Float[Array, "p p"]  # D^-1 J^T J D^-1 there
    gradient: Float[Array, " p"]  # D^-1 J^T r there
    column_scale: Float[Array, " p"]  # D
    damping: Float[Array, ""]
    growth: Float[Array, ""]  # the damping's factor after the next rejection (Nielsen's nu)
    step: Float[Array, " p"]  # the next step from the current point, scaled
    evaluated: Bool[Array, ""]  # whether the start has been evaluated (the first step does it)
    terminate: Bool[Array, ""]
    result: optx.RESULTS
    costs: Float[Array, " H"]  # the cost after each step, the start's first (NaN past `recorded`)
    recorded: Int[Array, ""]
    proposed: Int[Array, ""]  # steps proposed so far (the start's evaluation not counted)


def _column_norms(gram: Float[Array, "p p"]) -> Float[Array, " p"]:
    """Column norms of ``J`` from ``J^T J``'s diagonal, floored at 1e-6 of the largest (columns the data do
    not see) and non-finite ones set to 1."""
    norms = jnp.sqrt(jnp.maximum(jnp.diagonal(gram), 0.0))
    norms = jnp.where(jnp.isfinite(norms), norms, 1.0)
    return jnp.maximum(norms, 1e-6 * jnp.max(norms)) + jnp.finfo(norms.dtype).tiny


def damped_step(hessian: Float[Array, "p p"], gradient: Float[Array, " p"], damping) -> Float[Array, " p"]:
    """``-(H + lambda I)^-1 g`` by Cholesky; if the factorization fails in floating point (a nearly singular
    ``H``), again with the damping raised to 1e-3 of the mean diagonal."""
    eye = jnp.eye(hessian.shape[0], dtype=hessian.dtype)

    def solve(lam):
        factor = jax.scipy.linalg.cho_factor(hessian + lam * eye, lower=True)
        return -jax.scipy.linalg.cho_solve(factor, gradient)

    step = solve(damping)
    fallback = solve(jnp.maximum(damping, 1e-3 * jnp.mean(jnp.abs(jnp.diagonal(hessian))) + MIN_DAMPING))
    return jnp.where(jnp.all(jnp.isfinite(step)), step, fallback)


class NormalLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg–Marquardt on the normal equations (module docstring).

    ``y`` and the residuals must be flat arrays. Attributes: ``rtol``, ``atol`` (the step test, RMS norm of
    scaled parameters); ``linearize(y, args) -> (r (N,), J (N, p))``, or ``None`` for ``jax.jacfwd`` of the
    residual function (then the residual function is evaluated once more per step); ``history_length``: the
    costs kept in the state, ``0.5 |r|^2`` at the current point after each step (the first step's is the
    start's), the first ``history_length`` of them (a convergence history at the price of a store per step).
    """

    rtol: float
    atol: float
    norm: Callable = optx.rms_norm
    linearize: Callable | None = None
    history_length: int = 0

    def _evaluate(self, fn, y, args):
        if self.linearize is not None:
            r, jacobian = self.linearize(y, args)
        else:
            r = fn(y, args)[0]
            jacobian = jax.jacfwd(lambda t: fn(t, args)[0])(y)
        finite = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(jacobian))
        return r, jacobian.T @ jacobian, jacobian.T @ r, finite

    def _small(self, step, y, column_scale) -> Bool[Array, ""]:
        return self.norm(step) <= self.atol + self.rtol * self.norm(column_scale * y)

    def init(self, fn, y, args, options: dict[str, Any], f_struct, aux_struct, tags) -> _State:
        if jnp.ndim(y) != 1 or len(f_struct.shape) != 1:
            raise ValueError("NormalLevenbergMarquardt: y and the residuals must be flat (1-D) arrays")
        if aux_struct is not None and self.linearize is not None:
            raise ValueError("NormalLevenbergMarquardt: a residual function with auxiliary output needs "
                             "linearize=None")
        p = y.shape[0]
        dtype = jnp.result_type(y)
        # Nothing evaluated yet: a zero step, so that the first `step` evaluates the start itself.
        return _State(residual=jnp.zeros(f_struct.shape, f_struct.dtype), hessian=jnp.zeros((p, p), dtype),
                      gradient=jnp.zeros(p, dtype), column_scale=jnp.ones(p, dtype),
                      damping=jnp.asarray(INITIAL_DAMPING, dtype), growth=jnp.asarray(2.0, dtype),
                      step=jnp.zeros(p, dtype), evaluated=jnp.asarray(False), terminate=jnp.asarray(False),
                      result=optx.RESULTS.successful,
                      costs=jnp.full(self.history_length, jnp.nan, f_struct.dtype), recorded=jnp.array(0),
                      proposed=jnp.array(0))

    def step(self, fn, y, args, options: dict[str, Any], state: _State, tags):
        first = ~state.evaluated  # the evaluation of the start: its step is zero
        trial = y + state.step / state.column_scale
        r, gram, rhs, finite = self._evaluate(fn, trial, args)
        scale = jnp.where(first, _column_norms(jnp.where(finite, gram, 0.0)), state.column_scale)
        hessian = jnp.where(finite, gram / jnp.outer(scale, scale), 0.0)
        gradient = jnp.where(finite, rhs / scale, 0.0)
        delta = state.step
        predicted = -(jnp.dot(state.gradient, delta) + 0.5 * jnp.dot(delta, state.hessian @ delta))
        # The cost's actual change, from the residuals; for a small step from the gradients at both ends
        # (the trapezoid rule, exact for a quadratic cost), as rounding in a cost of 1e5 residuals hides a
        # change below ~1e-3: the last steps of a solve would be taken or rejected by chance.
        actual = 0.5 * jnp.sum((state.residual - r) * (state.residual + r))
        trapezoid = -0.5 * jnp.dot(state.gradient + gradient, delta)
        # The trapezoid rule only where the direct change is within the cost's rounding: a small scaled step
        # into a flat region (every pixel saturated, a column that was ~0 at the start) can raise the cost by
        # orders of magnitude while the gradients at both ends still predict a fall.
        rounding = ROUNDING_BOUND * jnp.finfo(r.dtype).eps * (jnp.sum(state.residual ** 2) + jnp.sum(r ** 2))
        small = (self.norm(delta) <= SMALL_STEP) & (jnp.abs(actual) <= rounding)
        actual = jnp.where(small, trapezoid, actual)
        ratio = actual / jnp.where(predicted > 0, predicted, jnp.inf)
        accept = finite & (first | (jnp.isfinite(actual) & (ratio > ACCEPT_RATIO)))
        damping = jnp.where(accept, state.damping * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3),
                            state.damping * state.growth)
        damping = jnp.where(first, state.damping, jnp.clip(damping, MIN_DAMPING, MAX_DAMPING))
        growth = jnp.where(accept | first, 2.0, 2.0 * state.growth)
        y = jnp.where(accept, trial, y)
        residual = jnp.where(accept | first, r, state.residual)
        hessian = jnp.where(accept, hessian, state.hessian)
        gradient = jnp.where(accept, gradient, state.gradient)
        step = damped_step(hessian, gradient, damping)
        # A start whose residuals or Jacobian are not finite stops at once.
        failed = first & ~finite
        # Near the optimum: the cost a Gauss-Newton step could still gain (half the Newton decrement) and the
        # fall of the step just taken are both below the tolerance (the start: its decrement alone). In
        # float32 a decrement taken one step into a valley of condition ~1e8 came out small 0.14 standard
        # errors from the optimum; the fall of that step was not.
        decrement = -jnp.dot(gradient, damped_step(hessian, gradient, MIN_DAMPING))
        tolerance = 0.5 * DECREMENT_TOLERANCE * jnp.sqrt(jnp.finfo(r.dtype).eps) * jnp.mean(residual ** 2)
        settled = first | (accept & (actual <= tolerance))
        near_optimum = finite & settled & jnp.isfinite(decrement) & (0.5 * decrement <= tolerance)
        cost = 0.5 * jnp.sum(residual ** 2)
        costs = state.costs.at[state.recorded].set(cost, mode="drop") if self.history_length else state.costs
        proposed = state.proposed + ~first
        # A solve the caller would discard anyway (module docstring): still above its abandon cost.
        abandoned = (proposed >= ABANDON_AFTER) & (cost > options["abandon_cost"]) \
            if "abandon_cost" in options else jnp.array(False)
        state = _State(residual=residual, hessian=hessian, gradient=gradient, column_scale=scale,
                       damping=damping, growth=jnp.minimum(growth, 1e10), step=step,
                       evaluated=jnp.asarray(True),
                       terminate=failed | near_optimum | abandoned | self._small(step, y, scale),
                       result=optx.RESULTS.where(failed, optx.RESULTS.nonfinite, state.result),
                       costs=costs, recorded=jnp.minimum(state.recorded + 1, self.history_length),
                       proposed=proposed)
        return y, state, None

    def terminate(self, fn, y, args, options, state: _State, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state: _State, tags, result):
        return y, aux, {}
