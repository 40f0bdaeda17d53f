"""Fitting: recover a light rig (and shininess) from photographs with optimistix least squares.

``fit_observations`` is the core; ``fit`` reads its settings from a `lightfit.capture.Capture`.
The pipeline (see ARCHITECTURE.md): rasterize every view once -> `Problem` of compact foreground pixels ->
closed-form candidates scored with ``vmap`` (`lightfit.init`) -> the best ``n_starts`` solved by the chosen
optimistix solver, vmapped -> optional re-weighting at the fitted model (shot noise depends on the signal) ->
covariance at the solution, Cramér–Rao bound on request, identifiability flags -> `FitResult`.

Solvers: Levenberg–Marquardt (default), Gauss–Newton and Dogleg with an explicitly chosen linear solver
(``"cholesky"`` = normal equations with Cholesky, the default: the Jacobian is tall and thin, so ``J^T J`` is a
small dense matrix; ``"svd"`` for rank-deficient problems; ``"qr"`` lineax's QR), and BFGS on the sum of squares.
On this project's 2-core CPU, lineax's default QR path was seen to return different, sometimes non-finite,
results for identical inputs, so the default is deliberate and repeatability is tested.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from lightfit import init as initial
from lightfit.effects import Effects
from lightfit.params import FreeParameters, Parameterization
from lightfit.problem import ROBUST_LOSSES, Observation, Problem, build_problem, model_values, residuals
from lightfit.result import FitResult, status_index
from lightfit.scene import LIGHT_KINDS, AmbientLight, InvalidSceneError, LightRig, Material, Mesh
from lightfit.sensor import NoiseModel, Sensor
from lightfit.uncertainty import assess

SolverName = Literal["lm", "gn", "dogleg", "bfgs"]
SOLVERS = ("lm", "gn", "dogleg", "bfgs")
LINEAR_SOLVERS: dict[str, Callable[[], lx.AbstractLinearSolver]] = {
    "cholesky": lambda: lx.Normal(lx.Cholesky()),
    "svd": lx.SVD,
    "qr": lx.QR,
}
@dataclasses.dataclass(frozen=True)
class FitOptions:
    """How to solve (all static).

    Attributes:
        solver: ``"lm"`` (Levenberg–Marquardt), ``"gn"`` (Gauss–Newton), ``"dogleg"`` or ``"bfgs"``.
        linear_solver: ``"cholesky"`` (normal equations), ``"svd"`` or ``"qr"`` for lm/gn/dogleg.
        rtol, atol: optimistix's Cauchy termination tolerances, applied with an RMS norm to the step in
            Jacobi-scaled parameters (one unit is about one standard error) and to the change of the whitened
            residuals; ``None`` picks 1e-5/1e-3 in float32 and 1e-8/1e-6 in float64. Steps of 1e-3 standard
            errors are statistically nothing, while tighter settings in float32 never trigger (rounding noise
            in a converged step is ~1e-4) and the solver would run to ``max_steps``.
        max_steps: solver step cap.
        n_starts: how many of the best closed-form candidates the nonlinear solver starts from (vmapped).
        n_candidates: closed-form candidate geometries scored.
        robust: ``None``, ``"huber"`` or ``"cauchy"`` loss on whitened residuals, for outliers such as
            unmodelled shadows; ``robust_scale`` is its transition in units of the noise standard deviation.
        reweight: with a known shot-noise term, recompute the weights at the fitted model and solve again
            (removes the bias of weights taken from noisy observations).
        pixel_fraction: use a random fraction of the usable pixels.
        seed: for candidates and pixel subsampling.
        record_history: also record the cost after each step of the final solve (for convergence plots).
    """

    solver: SolverName = "lm"
    linear_solver: str = "cholesky"
    rtol: float | None = None
    atol: float | None = None
    max_steps: int = 100
    n_starts: int = 4
    n_candidates: int = 48
    robust: str | None = None
    robust_scale: float = 3.0
    reweight: bool = True
    pixel_fraction: float = 1.0
    seed: int = 0
    record_history: bool = False

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise InvalidSceneError(f"fit: solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise InvalidSceneError(f"fit: linear_solver must be one of {tuple(LINEAR_SOLVERS)}, "
                                    f"got {self.linear_solver!r}")
        if self.robust is not None and self.robust not in ROBUST_LOSSES:
            raise InvalidSceneError(f"fit: robust must be None or one of {ROBUST_LOSSES}, got {self.robust!r}")
        if self.max_steps < 1 or self.n_starts < 1 or self.n_candidates < 1:
            raise InvalidSceneError("fit: max_steps, n_starts and n_candidates must be >= 1")

    def tolerances(self, dtype) -> tuple[float, float]:
        double = jnp.dtype(dtype) == jnp.float64
        rtol = self.rtol if self.rtol is not None else (1e-8 if double else 1e-5)
        atol = self.atol if self.atol is not None else (1e-6 if double else 1e-3)
        return rtol, atol

    def make_solver(self, dtype):
        rtol, atol = self.tolerances(dtype)
        norm = optx.rms_norm
        if self.solver == "bfgs":
            return optx.BFGS(rtol=rtol, atol=atol, norm=norm)
        linear = LINEAR_SOLVERS[self.linear_solver]()
        if self.solver == "lm":
            return optx.LevenbergMarquardt(rtol=rtol, atol=atol, norm=norm, linear_solver=linear)
        if self.solver == "gn":
            return optx.GaussNewton(rtol=rtol, atol=atol, norm=norm, linear_solver=linear)
        return optx.Dogleg(rtol=rtol, atol=atol, norm=norm, linear_solver=linear)


# The solver sees residuals times this constant. With Jacobi-scaled parameters J^T J is ~ identity, and
# optimistix's LM starts with damping lambda = 1; the factor makes that initial damping 1e-4 relative, so the
# first steps are Gauss-Newton-like instead of a slow crawl. It does not move the minimizer; the residual-change
# test then reads atol / 100 in whitened units (the parameter-step test is unchanged).
_DAMPING_HEADROOM = 100.0


def _solver_residuals(options: FitOptions):
    """The residual function handed to optimistix, ``(theta, (problem, param)) -> (3 P,)``.

    Its JVP materializes the Jacobian once with ``jacfwd`` (p tangents in one vmapped pass) and applies it as
    a matrix. optimistix linearizes the residual and lineax then applies the linearization (and its transpose)
    to every basis vector to form ``J^T J``; with the Jacobian as a matrix those are small matmuls instead of
    ``2 p`` passes through the shader. Derivatives are taken with respect to ``theta`` only: the problem and
    the anchor are constants of a solve. The robust loss (static) is closed over, not passed: a custom JVP
    takes arrays only.
    """
    scale = 1.0 if options.solver == "bfgs" else _DAMPING_HEADROOM  # BFGS line-searches the cost: keep it O(N)

    def whitened(theta, args):
        problem, param = args
        return residuals(theta, (problem, param, options.robust, options.robust_scale))

    @jax.custom_jvp
    def solver_residuals(theta, args):
        return scale * whitened(theta, args)

    @solver_residuals.defjvp
    def _jvp(primals, tangents):
        theta, args = primals
        theta_dot = tangents[0]
        value = solver_residuals(theta, args)
        jacobian = jax.jacfwd(whitened)(theta, args)
        return value, scale * (jacobian @ theta_dot)

    return solver_residuals


def _solve_one(problem: Problem, param: Parameterization, options: FitOptions):
    solver = options.make_solver(problem.observed.dtype)
    solution = optx.least_squares(_solver_residuals(options), solver, param.zeros(), args=(problem, param),
                                  max_steps=options.max_steps, throw=False)
    theta = solution.value
    cost = 0.5 * jnp.sum(residuals(theta, (problem, param, options.robust, options.robust_scale)) ** 2)
    cost = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
    return theta, cost, status_index(solution.result), solution.stats["num_steps"]


def jacobi_scaled(problem: Problem, param: Parameterization, options: FitOptions) -> Parameterization:
    """``param`` with ``theta`` scaled by the whitened Jacobian's column norms at the anchor (floored at
    1e-6 of the largest, for columns the data do not see)."""
    args = (problem, param, options.robust, options.robust_scale)
    jac = jax.jacfwd(residuals)(param.zeros(), args)
    norms = jnp.sqrt(jnp.sum(jac * jac, axis=0))
    norms = jnp.where(jnp.isfinite(norms), norms, 1.0)
    return param.with_column_scale(jnp.maximum(norms, 1e-6 * jnp.max(norms)) + jnp.finfo(norms.dtype).tiny)


@functools.partial(jax.jit, static_argnames=("options",))
def solve_batch(problem: Problem, params: Parameterization, options: FitOptions):
    """Solve from a batch of anchors (leading axis of ``params``), each Jacobi-scaled at its anchor:
    ``theta`` (in the scaled coordinates of the returned ``params``), cost, status index and steps per start."""
    params = jax.vmap(jacobi_scaled, in_axes=(None, 0, None))(problem, params, options)
    theta, cost, status, steps = jax.vmap(_solve_one, in_axes=(None, 0, None))(problem, params, options)
    return params, theta, cost, status, steps


def _history(problem: Problem, param: Parameterization, options: FitOptions) -> np.ndarray:
    """Cost after each step of the solver from ``param``'s anchor, stepping in Python (plots only)."""
    args = (problem, param)
    solver = options.make_solver(problem.observed.dtype)
    solver_residuals = _solver_residuals(options)

    def fn(y, a):
        return solver_residuals(y, a), None

    y = param.zeros()
    f_struct = jax.ShapeDtypeStruct((problem.num_data,), problem.observed.dtype)
    state = solver.init(fn, y, args, {}, f_struct, None, frozenset())
    step = eqx.filter_jit(lambda y, s: solver.step(fn, y, args, {}, s, frozenset()))
    terminate = eqx.filter_jit(lambda y, s: solver.terminate(fn, y, args, {}, s, frozenset()))
    cost = eqx.filter_jit(lambda y: 0.5 * jnp.sum(residuals(y, args + (options.robust, options.robust_scale)) ** 2))
    costs = [float(cost(y))]
    for _ in range(options.max_steps):
        y, state, _ = step(y, state)
        costs.append(float(cost(y)))
        done, _ = terminate(y, state)
        if bool(done):
            break
    return np.asarray(costs)


# ----------------------------------------------------------------------------------------------- fitting


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def fit_problem(problem: Problem, free: FreeParameters, *, options: FitOptions = FitOptions(),
                initial_rig: LightRig | None = None, noise: NoiseModel | None = None,
                templates: tuple | None = None) -> FitResult:
    """Fit ``free`` parameters to a built `Problem`. See `fit_observations` for the arguments."""
    start_time = time.perf_counter()
    record_history = options.record_history
    options = dataclasses.replace(options, record_history=False)  # not part of the compiled solve's key
    material = problem.material
    length_scale = problem.length_scale
    starts: list[tuple[LightRig, Material]] = []
    if initial_rig is not None:
        starts.append((initial_rig, material))
    if initial_rig is None or options.n_starts > 1:
        materials = [material]
        if free.shininess and problem.effects.specular:
            for n in (8.0, 64.0, 512.0):
                if abs(float(material.shininess) - n) > 0.25 * n:
                    materials.append(eqx.tree_at(lambda m: m.shininess, material, jnp.asarray(n, material.kd.dtype)))
        candidates = initial.candidate_rigs(problem, free.kinds, count=options.n_candidates, seed=options.seed,
                                            templates=templates)
        keep = options.n_starts - len(starts)
        if keep > 0:
            starts.extend((rig, mat) for rig, mat, _ in
                          initial.best_starts(problem, candidates, materials, free.ambient, keep))
    if not free.ambient and initial_rig is None:
        starts = [(LightRig(rig.lights, AmbientLight(0.0)), mat) for rig, mat in starts]
    params = _stack([Parameterization.anchored(rig, mat, free, length_scale) for rig, mat in starts])
    params, theta, cost, status, steps = solve_batch(problem, params, options)
    best = int(np.argmin(np.where(np.isfinite(np.asarray(cost)), np.asarray(cost), np.inf)))
    param = _index(params, best)
    rig, material = param.unpack(theta[best])
    status_index, n_steps = int(status[best]), int(steps[best])

    if options.reweight and noise is not None and noise.gain > 0:
        model = model_values(problem, rig, material)
        problem = problem.with_weights(1.0 / jnp.sqrt(noise.linear_variance(model)))
        param = Parameterization.anchored(rig, material, free, length_scale)
        params_r, theta_r, _, status_r, steps_r = solve_batch(problem, _stack([param]), options)
        rig, material = _index(params_r, 0).unpack(theta_r[0])
        status_index, n_steps = int(status_r[0]), n_steps + int(steps_r[0])

    history = None
    if record_history:
        history = _history(problem, _index(params, best), options)

    return assess(problem, free, rig, material, options=options, status_index=status_index, steps=n_steps,
                  starts=len(starts), start_time=start_time, history=history)


def free_parameters(kinds, *, ambient: bool = True, shininess: bool = True, ks: bool = False,
                    albedo_scale: bool = False, effects: Effects) -> tuple[FreeParameters, tuple[str, ...]]:
    """The free parameters a fit can support with these effects, and what is held and why (in words)."""
    kinds = tuple(kinds)
    for index, kind in enumerate(kinds):
        if kind not in LIGHT_KINDS:
            raise InvalidSceneError(f"rig.lights[{index}].kind: unknown light kind {kind!r}; "
                                    f"expected one of {sorted(LIGHT_KINDS)}")
    held = []
    if shininess and not effects.specular:
        held.append("material.shininess: held (ks = 0, no specular term): shininess is not identifiable")
        shininess = False
    if ks and not effects.specular:
        held.append("material.ks_scale: held (ks = 0, no specular term)")
        ks = False
    free = FreeParameters(kinds, ambient=ambient, shininess=shininess, ks=ks, albedo_scale=albedo_scale)
    if free.held_intensity is not None:
        held.append(f"lights[{free.held_intensity}].intensity: held at its initial value (gauge: with the albedo "
                    "scale free only albedo x intensity is identifiable)")
    return free, tuple(held)


def prepare(mesh: Mesh, material: Material, *, kinds=None, initial_rig: LightRig | None = None,
            ambient: bool = True, fit_shininess: bool = True, fit_ks: bool = False, fit_albedo_scale: bool = False,
            shading: str = "pixel", specular_model: str = "phong", specular: bool | None = None
            ) -> tuple[Effects, FreeParameters, tuple[str, ...]]:
    """The effects to trace, the free parameters and what is held (in words) for a fit of this rig."""
    if kinds is None:
        if initial_rig is None:
            raise InvalidSceneError("fit: give the light kinds to fit (kinds=...) or an initial_rig")
        kinds = initial_rig.kinds
    kinds = tuple(kinds)
    if initial_rig is not None and initial_rig.kinds != kinds:
        raise InvalidSceneError(f"fit: initial_rig has lights {initial_rig.kinds}, kinds says {kinds}")
    if specular is None:
        specular = bool(np.any(np.asarray(material.ks) > 0)) or fit_ks
    fixed_ambient = initial_rig is not None and bool(np.any(np.asarray(initial_rig.ambient.intensity) > 0))
    effects = Effects(light_kinds=kinds, ambient=ambient or fixed_ambient, specular=specular,
                      specular_model=specular_model, shading=shading, albedo=mesh.albedo_source)
    free, held = free_parameters(kinds, ambient=ambient, shininess=fit_shininess, ks=fit_ks,
                                 albedo_scale=fit_albedo_scale, effects=effects)
    return effects, free, held


def fit_observations(mesh: Mesh, material: Material, observations: list[Observation], *, kinds=None,
                     initial_rig: LightRig | None = None, sensor: Sensor | None = None,
                     noise: NoiseModel | None = None, ambient: bool = True, fit_shininess: bool = True,
                     fit_ks: bool = False, fit_albedo_scale: bool = False, shading: str = "pixel",
                     specular_model: str = "phong", options: FitOptions = FitOptions(),
                     specular: bool | None = None, templates: tuple | None = None) -> FitResult:
    """Fit one light rig shared by all ``observations`` (a joint multi-view fit).

    Args:
        mesh, material: the known object; ``material.shininess`` is the initial ``n`` when it is fitted.
        observations: photos with their cameras (`lightfit.problem.Observation`).
        kinds: light kinds to fit, e.g. ``("directional", "point")``; taken from ``initial_rig`` if omitted.
        initial_rig: a starting guess (its kinds define the rig); without it the closed-form init is used.
        sensor: exposure and encoding of the photos (default linear, exposure 1).
        noise: the camera's noise model; enables whitening (and calibrated error bars). Without one all
            residuals weigh 1 and error bars are scaled by the reduced chi-square.
        ambient, fit_shininess, fit_ks, fit_albedo_scale: what is free (see `FreeParameters`).
        shading, specular_model: as in `Effects`.
        options: solver settings.
        specular: force the specular term on/off (default: on when ``material.ks > 0`` or ``fit_ks``).
        templates: per light, a light (or ``None``) whose fixed attributes the closed-form candidates keep
            (point attenuation; area size, normal and samples); default the initial rig's lights.
    """
    effects, free, held = prepare(mesh, material, kinds=kinds, initial_rig=initial_rig, ambient=ambient,
                                  fit_shininess=fit_shininess, fit_ks=fit_ks, fit_albedo_scale=fit_albedo_scale,
                                  shading=shading, specular_model=specular_model, specular=specular)
    sensor = Sensor() if sensor is None else sensor
    problem, _ = build_problem(mesh, material, observations, effects, sensor, noise,
                               pixel_fraction=options.pixel_fraction, seed=options.seed)
    if templates is None and initial_rig is not None:
        templates = initial_rig.lights
    result = fit_problem(problem, free, options=options, initial_rig=initial_rig, noise=noise, templates=templates)
    return dataclasses.replace(result, held=held + result.held)


def capture_noise(capture) -> NoiseModel | None:
    """The capture's noise model when it is calibrated (shot or read noise given), else ``None``."""
    noise = capture.noise
    return noise if noise.gain > 0 or noise.read_sigma > 0 else None


def capture_settings(capture, kinds=None) -> dict:
    """Keyword arguments of `fit_observations` / `prepare` that a capture folder specifies."""
    kinds = tuple(kinds) if kinds is not None else tuple(capture.rig_kinds)
    same_rig = kinds == tuple(capture.rig_kinds)
    return dict(kinds=kinds, initial_rig=capture.initial_rig if same_rig else None, ambient=capture.ambient,
                fit_shininess=capture.fit_shininess, fit_ks=capture.fit_ks,
                fit_albedo_scale=capture.fit_albedo_scale, shading=capture.shading,
                specular_model=capture.specular_model)


def capture_observations(capture) -> list[Observation]:
    return [Observation(view.camera, view.pixels, view.mask, view.saturated, view.name) for view in capture.views]


def fit(capture, *, kinds=None, options: FitOptions = FitOptions(), per_image: bool = False):
    """Fit a `lightfit.capture.Capture`: one rig shared by all its images, or with ``per_image=True`` one
    independent fit per image, solved together as a batch (a list of results, in image order).

    ``kinds`` overrides the capture's rig kinds (its initial guesses are then not used).
    """
    settings = capture_settings(capture, kinds)
    if per_image:
        from lightfit.batch import fit_per_image  # batch builds on this module

        return fit_per_image(capture, settings, options=options)
    same_rig = settings["kinds"] == tuple(capture.rig_kinds)
    templates = tuple(spec.init for spec in capture.rig_spec) if same_rig else None
    return fit_observations(capture.mesh, capture.material, capture_observations(capture), sensor=capture.sensor,
                            noise=capture_noise(capture), options=options, templates=templates, **settings)
