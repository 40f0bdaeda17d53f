"""Uncertainty: covariance from the whitened Jacobian, the Cramér–Rao bound, and identifiability in words.

At the solution the parameterization is re-anchored (``theta = 0`` there), so the covariance of ``theta`` is
in local units: radians for direction tilts, relative units for intensities and ``n - 1``, scene radii for
positions. `lightfit.params.natural_units` turns their square roots into natural standard errors.

With residuals whitened by the noise model, ``J^T J`` is the Fisher information and its (pseudo-)inverse the
covariance; evaluated at the true parameters it is the Cramér–Rao bound. Without a noise model the residuals
weigh 1 and the covariance is scaled by the reduced chi-square.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lightfit.init import lit_fraction, unit_direction_toward
from lightfit.params import FreeParameters, Parameterization, natural_units
from lightfit.problem import Problem, model_values, residuals
from lightfit.result import FitResult, status_text
from lightfit.scene import LightRig, Material
from lightfit.sensor import NoiseModel

# Singular values of the whitened Jacobian below this fraction of the largest span the null space.
RCOND = {np.dtype(np.float32): 1e-5, np.dtype(np.float64): 1e-9}
# A parameter whose squared loading on the null space exceeds this is reported as not constrained.
NULL_LOADING = 0.5


@dataclasses.dataclass(frozen=True)
class Covariance:
    """Covariance of local parameters from a Jacobian.

    Attributes:
        matrix: ``(p, p)`` covariance (pseudo-inverse on the identifiable subspace).
        singular_values: of the column-equilibrated whitened Jacobian, descending.
        rank: numerical rank.
        unconstrained: ``(p,)`` bool, parameters that load mainly on the null space.
    """

    matrix: np.ndarray
    singular_values: np.ndarray
    rank: int
    unconstrained: np.ndarray

    @property
    def std(self) -> np.ndarray:
        """Standard errors (from the pseudo-inverse; meaningless where ``unconstrained``)."""
        return np.sqrt(np.clip(np.diag(self.matrix), 0.0, None))

    @property
    def correlation(self) -> np.ndarray:
        std = np.sqrt(np.clip(np.diag(self.matrix), 0.0, None))
        outer = np.outer(std, std)
        corr = np.divide(self.matrix, outer, out=np.zeros_like(self.matrix), where=outer > 0)
        np.fill_diagonal(corr, 1.0)
        return np.clip(corr, -1.0, 1.0)


def covariance_from_jacobian(jacobian: np.ndarray, *, scale: float = 1.0, rcond: float | None = None) -> Covariance:
    """``scale * (J^T J)^+`` from the whitened Jacobian ``(N, p)`` via an SVD in float64.

    The rank is decided on the column-equilibrated Jacobian ``J D^-1`` (``D`` its column norms), so that what
    counts as "not constrained" is a linear dependence between parameters, not a parameter measured in small
    units: an intensity anchored at its floor (a log-parameter near zero) has a column ~1e-8 of the others and
    fell below ``rcond`` in raw units, reported "not constrained" with an error bar of ~0, although the data
    pin it to ``0 +- sigma``. Columns that are exactly zero (a light that reaches no pixel) stay in the null
    space. ``singular_values`` are those of the equilibrated Jacobian.
    """
    jacobian = np.asarray(jacobian)
    if rcond is None:
        rcond = RCOND.get(jacobian.dtype, 1e-9)
    jacobian = jacobian.astype(np.float64)
    p = jacobian.shape[1]
    if not np.all(np.isfinite(jacobian)):
        return Covariance(np.zeros((p, p)), np.zeros(p), 0, np.ones(p, bool))
    norms = np.sqrt(np.sum(jacobian ** 2, axis=0))
    seen = norms > 1e-30
    column = np.where(seen, norms, 1.0)
    _, s, vt = np.linalg.svd(jacobian / column, full_matrices=False)
    keep = s > rcond * (s[0] if len(s) and s[0] > 0 else 1.0)
    v_keep, v_null = vt[keep].T, vt[~keep].T
    matrix = scale * ((v_keep / s[keep] ** 2) @ v_keep.T) / np.outer(column, column)
    loading = np.sum(v_null ** 2, axis=1) if v_null.size else np.zeros(p)
    return Covariance(matrix, s, int(keep.sum()), (loading > NULL_LOADING) | ~seen)


# Thresholds for the plain-words flags.
_UNLIT_FRACTION = 0.005  # a light that lights fewer of the visible pixels than this is "behind the object"
_COINCIDENT_DEG = 3.0  # lights closer than this (seen from the object) "nearly coincide"
_LOOSE_SHININESS = 0.5  # relative standard error of n above which the highlight does not constrain it
_HIGH_CORRELATION = 0.99
_BAD_REDUCED_CHI2 = 2.0
# A light is "not detected" when switching it off raises chi-square by less than this: the 99.9% point of
# chi-square with 6 degrees of freedom (its 3 intensities and up to 3 geometry parameters vanish with it).
_UNDETECTED_DELTA_CHI2 = 22.46
# A point or area light whose distance from the object has a relative standard error above this "acts as a
# directional light": its distance is not constrained.
_LOOSE_DISTANCE = 0.5


@functools.partial(jax.jit, static_argnums=(2, 3))
def _residuals_and_jacobian(problem: Problem, param: Parameterization, robust, robust_scale):
    args = (problem, param, robust, robust_scale)
    theta = param.zeros()
    return residuals(theta, args), jax.jacfwd(residuals)(theta, args)


def _local_jacobian(problem: Problem, param: Parameterization, robust, robust_scale) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residuals ``(N,)`` and their Jacobian ``(N, p)`` at the anchor, forward mode (p is small)."""
    r, jac = _residuals_and_jacobian(problem, param, robust, robust_scale)
    return np.asarray(r), np.asarray(jac)


def _direction_std(names, std, free: FreeParameters) -> tuple[float | None, ...]:
    out = []
    for index, kind in enumerate(free.kinds):
        if kind != "directional":
            out.append(None)
            continue
        u = names.index(f"lights[{index}].direction.u")
        out.append(float(np.hypot(std[u], std[u + 1])))
    return tuple(out)


def _intensity_correlation(names, correlation, i: int, j: int) -> float:
    """The largest (least negative) per-channel correlation between the intensities of lights ``i`` and ``j``
    (0 if either intensity is not fitted)."""
    pairs = [(f"lights[{i}].intensity.{c}", f"lights[{j}].intensity.{c}") for c in "rgb"]
    if not all(a in names and b in names for a, b in pairs):
        return 0.0
    return max(float(correlation[names.index(a), names.index(b)]) for a, b in pairs)


def _chi2(problem: Problem, free: FreeParameters, rig: LightRig, material: Material) -> float:
    """Plain (not robustified) chi-square of ``rig``/``material``, through the compiled residual Jacobian."""
    r, _ = _local_jacobian(problem, Parameterization.anchored(rig, material, free, problem.length_scale), None, 0.0)
    return float(np.sum(np.asarray(r, np.float64) ** 2))


def _flags(problem: Problem, free: FreeParameters, rig: LightRig, material: Material, names, values, std,
           constrained, correlation, reduced_chi2) -> tuple[str, ...]:
    flags = []
    explained = set()
    center = jnp.mean(problem.gbuffer.vertex_surface.position, axis=0)
    for index, light in enumerate(rig.lights):
        if lit_fraction(problem, light) < _UNLIT_FRACTION:
            flags.append(f"lights[{index}] ({light.kind}) lights none of the visible pixels (it is behind the "
                         "object): its direction and intensity are not constrained")
            explained.update(name for name in names if name.startswith(f"lights[{index}]."))
    covariance = correlation * np.outer(std, std)
    chi2_on = None
    for index, light in enumerate(rig.lights):
        if free.held_intensity == index or f"lights[{index}].intensity.r" in explained:
            continue
        # Likelihood ratio for "this light is off" (unweighted residuals: in units of the reduced chi-square).
        # Not the intensity's own error bar: a point light far away has an intensity error bar as large as
        # its value (intensity trades against distance) while it lights the whole object.
        if chi2_on is None:
            chi2_on = _chi2(problem, free, rig, material)
        off = LightRig([eqx.tree_at(lambda li: li.intensity, li, jnp.zeros_like(li.intensity)) if i == index
                        else li for i, li in enumerate(rig.lights)], rig.ambient)
        delta = (_chi2(problem, free, off, material) - chi2_on) / (1.0 if problem.noise_known else reduced_chi2)
        if delta >= _UNDETECTED_DELTA_CHI2:
            continue
        where = "direction" if light.kind == "directional" else "position"
        causes = "behind the object or too dim to detect"
        if len(rig.lights) > 1:
            causes += ", or it nearly coincides with another light that took its share"
        flags.append(f"lights[{index}] ({light.kind}) is not detected: switching it off raises chi-square by "
                     f"only {delta:.3g}, so its intensity and {where} are not constrained (it may be {causes})")
        explained.update(name for name in names if name.startswith(f"lights[{index}]."))
    for index, light in enumerate(rig.lights):
        if light.kind == "directional" or f"lights[{index}].position.x" in explained:
            continue
        block = [names.index(f"lights[{index}].position.{c}") for c in "xyz"]
        offset = values[block] - np.asarray(center, np.float64)
        distance = float(np.linalg.norm(offset))
        radial = offset / max(distance, 1e-30)
        radial_std = float(np.sqrt(max(radial @ covariance[np.ix_(block, block)] @ radial, 0.0)))
        # The signature of "only I / d^2 is seen": the distance trades against the intensity. A linearized error
        # bar alone misses it (the likelihood has a flat tail toward infinity that a quadratic cannot show).
        rho = 0.0
        if f"lights[{index}].intensity.r" in names and radial_std > 0:
            for c in "rgb":
                k = names.index(f"lights[{index}].intensity.{c}")
                if std[k] > 0:
                    rho = max(rho, abs(float(radial @ covariance[block, k])) / (radial_std * std[k]))
        if not all(constrained[k] for k in block) or radial_std > _LOOSE_DISTANCE * distance \
                or rho > _HIGH_CORRELATION:
            detail = (f"radial standard error {radial_std:.3g}, correlation with its intensity {rho:.3f}"
                      if all(constrained[k] for k in block) else "the data carry no information on it")
            flags.append(f"lights[{index}] ({light.kind}) is far from the object ({distance:.3g} world units "
                         f"away, {detail}): its distance is not constrained, only its direction and its "
                         "irradiance at the object (it acts as a directional light)")
            explained.update(name for name in names if name.startswith(f"lights[{index}]."))
    directions = [np.asarray(unit_direction_toward(light, center)) for light in rig.lights]
    for i in range(len(directions)):
        for j in range(i + 1, len(directions)):
            angle = np.degrees(np.arccos(np.clip(directions[i] @ directions[j], -1.0, 1.0)))
            # Seen by the data: their intensities trade one for one in every channel. The fitted angle alone misses
            # lights 1 degree apart when the fit parks one of them a few degrees off at a small intensity.
            rho = _intensity_correlation(names, correlation, i, j)
            if angle < _COINCIDENT_DEG or rho < -_HIGH_CORRELATION:
                flags.append(f"lights[{i}] and lights[{j}] nearly coincide ({angle:.2f} deg apart in the fit, "
                             f"intensities correlated {rho:+.3f}): only their combined intensity is constrained, "
                             "not the split")
                explained.update(name for name in names if name.startswith((f"lights[{i}].", f"lights[{j}].")))
    if free.shininess:
        k = names.index("material.shininess")
        relative = std[k] / max(values[k], 1e-12)
        if not constrained[k] or relative > _LOOSE_SHININESS:
            detail = (f"relative standard error {relative:.2g}" if constrained[k]
                      else "the data carry no information on it")
            flags.append(f"no highlight visible: shininess not constrained (n = {values[k]:.3g}, {detail})")
            explained.add("material.shininess")
    loose = [name for name, ok in zip(names, constrained) if not ok and name not in explained]
    if loose:
        flags.append("not constrained by the data: " + ", ".join(loose))
    p = len(names)
    for i in range(p):
        for j in range(i + 1, p):
            if constrained[i] and constrained[j] and abs(correlation[i, j]) > _HIGH_CORRELATION \
                    and names[i] not in explained and names[j] not in explained:
                flags.append(f"{names[i]} and {names[j]} are almost fully correlated (rho = {correlation[i, j]:+.3f}):"
                             " only a combination of them is constrained")
    if problem.noise_known and reduced_chi2 > _BAD_REDUCED_CHI2:
        flags.append(f"reduced chi-square is {reduced_chi2:.2f} with a known noise model: the model does not "
                     "explain the photos (unmodelled shadows or interreflection, wrong material or rig?)")
    return tuple(flags)


def assess(problem: Problem, free: FreeParameters, rig: LightRig, material: Material, *, options,
           status_index: int, steps: int, starts: int, start_time: float,
           history: np.ndarray | None = None) -> FitResult:
    """Covariance, standard errors and flags at a solution; assembles the `FitResult`."""
    length_scale = float(problem.length_scale)
    param = Parameterization.anchored(rig, material, free, problem.length_scale)
    rig, material = param.unpack(param.zeros())  # the anchored (floored, normalized) solution itself
    r, jac = _local_jacobian(problem, param, options.robust, options.robust_scale)
    names = free.names()
    ndata, nvarys = r.size, len(names)
    nfree = max(ndata - nvarys, 1)
    chi2 = float(np.sum(np.asarray(r, np.float64) ** 2))
    reduced = chi2 / nfree
    finite = bool(np.isfinite(chi2) and np.all(np.isfinite(jac)))
    covariance = covariance_from_jacobian(jac, scale=1.0 if problem.noise_known else reduced)
    values, factor = natural_units(rig, material, free, length_scale)
    std = covariance.std * np.abs(factor)
    constrained = ~covariance.unconstrained
    correlation = covariance.correlation
    status, success = status_text(status_index)
    if finite and np.all(np.isfinite(values)):
        flags = _flags(problem, free, rig, material, names, values, std, constrained, correlation, reduced)
    else:
        # Keep the result free of NaN/Inf: zeros with a status and a flag that say what happened.
        status, success = "non-finite values met", False
        values = np.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0)
        std = np.nan_to_num(std, nan=0.0, posinf=0.0, neginf=0.0)
        chi2 = reduced = 0.0
        rig, material = jax.tree_util.tree_map(lambda x: jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
                                               if jnp.issubdtype(x.dtype, jnp.floating) else x, (rig, material))
        flags = ("the residuals or their Jacobian are not finite at the solution: nothing is constrained",)
    return FitResult(
        rig=rig, material=material, names=names, values=values, std=std, constrained=constrained,
        covariance=covariance.matrix, correlation=correlation, direction_std_deg=_direction_std(names, std, free),
        cost=0.5 * chi2, chi2=chi2, reduced_chi2=reduced, ndata=int(ndata), nfree=int(nfree), status=status,
        success=success, steps=int(steps), starts=int(starts), flags=flags, held=(),
        time_s=time.perf_counter() - start_time, solver=options.solver, linear_solver=options.linear_solver,
        precision=str(np.dtype(problem.observed.dtype)), noise_known=problem.noise_known, history=history)


@dataclasses.dataclass(frozen=True)
class CramerRaoBound:
    """The Cramér–Rao lower bound on the standard error of each fitted entry, at given true parameters.

    Attributes:
        names: as in `FitResult.names`.
        std: natural-unit bound per entry (degrees for tilts, world units, linear intensities, n).
        covariance: local-unit bound (see the module docstring).
        direction_std_deg: per light, RMS angular bound of a directional light's direction, else ``None``.
    """

    names: tuple[str, ...]
    std: np.ndarray
    covariance: np.ndarray
    direction_std_deg: tuple[float | None, ...]


def cramer_rao_bound(problem: Problem, free: FreeParameters, rig: LightRig, material: Material,
                     noise: NoiseModel | None = None) -> CramerRaoBound:
    """The bound for the true ``rig``/``material``: inverse Fisher information ``(J^T J)^-1`` with residuals
    whitened by ``noise`` evaluated at the true model (or by the problem's weights when ``noise`` is None)."""
    param = Parameterization.anchored(rig, material, free, problem.length_scale)
    rig, material = param.unpack(param.zeros())
    if noise is not None:
        problem = problem.with_weights(1.0 / jnp.sqrt(noise.linear_variance(model_values(problem, rig, material))))
    _, jac = _local_jacobian(problem, param, None, 0.0)
    covariance = covariance_from_jacobian(jac)
    _, factor = natural_units(rig, material, free, float(problem.length_scale))
    std = covariance.std * np.abs(factor)
    names = free.names()
    return CramerRaoBound(names, std, covariance.matrix, _direction_std(names, std, free))
