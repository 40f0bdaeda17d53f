"""Uncertainty in words: a `FitResult` from the engine's numbers, the Cramér–Rao bound, identifiability flags.

The engine (`lightfit.engine`) re-anchors the parameterization at the solution (``theta = 0`` there) and
computes the covariance of ``theta`` on the device, in local units: radians for direction tilts, relative
units for intensities and ``n - 1``, scene radii for positions; ``factor`` (`lightfit.params.natural_units`)
turns their square roots into natural standard errors. This module only formats: standard errors,
correlations, status words and flags, on the host.

With residuals whitened by the noise model, ``J^T J`` is the Fisher information and its (pseudo-)inverse the
covariance; evaluated at the true parameters it is the Cramér–Rao bound. Without a noise model the residuals
weigh 1 and the covariance is scaled by the reduced chi-square.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from lightfit.compiler import jit
from lightfit.engine import NoiseParameters, assess_solution, covariance_from_jacobian
from lightfit.geometry import angle_between_deg
from lightfit.params import SOLUTION_INTENSITY_FLOOR, FreeParameters, Parameterization, natural_units
from lightfit.problem import Problem, residuals_and_jacobian
from lightfit.result import FitResult, status_text
from lightfit.scene import DirectionalLight, LightRig, Material, PointLight
from lightfit.sensor import NoiseModel

# Thresholds for the plain-words flags.
_UNLIT_FRACTION = 0.005  # a light that lights fewer of the visible pixels than this is "behind the object"
_COINCIDENT_DEG = 3.0  # lights closer than this (seen from the object) "nearly coincide"
_LOOSE_SHININESS = 0.5  # relative standard error of n above which the highlight does not constrain it
_HIGH_CORRELATION = 0.99
# A light is "not detected" when switching it off raises chi-square by less than this: the 99.9% point of
# chi-square with 6 degrees of freedom (its 3 intensities and up to 3 geometry parameters vanish with it).
_UNDETECTED_DELTA_CHI2 = 22.46
# An SH band whose largest standard error exceeds this fraction of the environment's band-0 coefficient (same
# channel) is "weakly constrained": the visible normals see too little of the sphere to pin it.
_LOOSE_BAND = 0.25
# A point or area light whose distance from the object has a relative standard error above this "acts as a
# directional light": its distance is not constrained.
_LOOSE_DISTANCE = 0.5


def _direction_toward(light, center: np.ndarray) -> np.ndarray:
    """Unit direction from ``center`` toward ``light`` (host)."""
    if isinstance(light, DirectionalLight):
        vector = np.asarray(light.direction, np.float64)
    else:
        target = light.position if isinstance(light, PointLight) else light.center
        vector = np.asarray(target, np.float64) - center
    norm = np.linalg.norm(vector)
    return vector / norm if norm > 0 else vector


def correlation_of(covariance: np.ndarray) -> np.ndarray:
    """Correlation matrix of a covariance (1 on the diagonal, 0 where a variance is 0)."""
    std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
    outer = np.outer(std, std)
    corr = np.divide(covariance, outer, out=np.zeros_like(covariance), where=outer > 0)
    np.fill_diagonal(corr, 1.0)
    return np.clip(corr, -1.0, 1.0)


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


def _flags(numbers: dict, free: FreeParameters, rig: LightRig, names, values, std, constrained, correlation,
           reduced_chi2, noise_known: bool, limit: float) -> tuple[str, ...]:
    """Identifiability warnings in plain words, from the engine's numbers (host formatting only)."""
    flags = []
    explained = set()
    center = np.asarray(numbers["center"], np.float64)
    for index, light in enumerate(rig.lights):
        if float(numbers["lit_fraction"][index]) < _UNLIT_FRACTION:
            flags.append(f"lights[{index}] ({light.kind}) lights none of the visible pixels (it is behind "
                         "the object): its direction and intensity are not constrained")
            explained.update(name for name in names if name.startswith(f"lights[{index}]."))
    covariance = correlation * np.outer(std, std)
    chi2_on = float(numbers["chi2_plain"])
    for index, light in enumerate(rig.lights):
        if free.held_intensity == index or f"lights[{index}].intensity.r" in explained:
            continue
        # Likelihood ratio for "this light is off" (unweighted residuals: in units of the reduced chi-square).
        # Not the intensity's own error bar: a point light far away has an intensity error bar as large as
        # its value (intensity trades against distance) while it lights the whole object.
        delta = (float(numbers["chi2_off"][index]) - chi2_on) / (1.0 if noise_known else reduced_chi2)
        if delta >= _UNDETECTED_DELTA_CHI2:
            continue
        where = "direction" if light.kind == "directional" else "position"
        causes = "behind the object or too dim to detect"
        if len(rig.lights) > 1:
            causes += ", or it nearly coincides with another light that took its share"
        flags.append(f"lights[{index}] ({light.kind}) is not detected: switching it off raises chi-square by "
                     f"only {delta:.3g}, so its intensity and {where} are not constrained "
                     f"(it may be {causes})")
        explained.update(name for name in names if name.startswith(f"lights[{index}]."))
    for index, light in enumerate(rig.lights):
        if light.kind == "directional" or f"lights[{index}].position.x" in explained:
            continue
        block = [names.index(f"lights[{index}].position.{c}") for c in "xyz"]
        offset = values[block] - np.asarray(center, np.float64)
        distance = float(np.linalg.norm(offset))
        radial = offset / max(distance, 1e-30)
        radial_std = float(np.sqrt(max(radial @ covariance[np.ix_(block, block)] @ radial, 0.0)))
        # The signature of "only I / d^2 is seen": the distance trades against the intensity. A linearized
        # error bar alone misses it (the likelihood has a flat tail toward infinity that a quadratic cannot
        # show).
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
    directions = [_direction_toward(light, center) for light in rig.lights]
    for i in range(len(directions)):
        for j in range(i + 1, len(directions)):
            angle = float(angle_between_deg(directions[i], directions[j]))
            # Seen by the data: their intensities trade one for one in every channel. The fitted angle alone
            # misses lights 1 degree apart when the fit parks one of them a few degrees off at a small
            # intensity.
            rho = _intensity_correlation(names, correlation, i, j)
            if angle < _COINCIDENT_DEG or rho < -_HIGH_CORRELATION:
                flags.append(f"lights[{i}] and lights[{j}] nearly coincide ({angle:.2f} deg apart in the "
                             f"fit, intensities correlated {rho:+.3f}): only their combined intensity is "
                             "constrained, not the split")
                explained.update(name for name in names
                                 if name.startswith((f"lights[{i}].", f"lights[{j}].")))
    if free.environment is not None:
        flags.extend(_environment_flags(names, values, std, constrained, correlation, free, explained))
        specular = bool(np.any(np.asarray(numbers["material"].ks) > 0))
        if free.environment >= 1 and not specular:
            for index, light in enumerate(rig.lights):
                exactly = "" if light.kind == "directional" else "nearly "
                flags.append(f"lights[{index}] ({light.kind}): with an SH environment of order >= 1 and no "
                             f"specular term its direction is {exactly}ambiguous with the opposite one: "
                             "max(N.L, 0) = max(-N.L, 0) + N.L and the environment's band 1 takes the N.L "
                             "part, so the diffuse image cannot tell them apart (a highlight or cast shadows "
                             "would); the fit tried both and kept the better, which may be noise")
    if free.shininess:
        k = names.index("material.shininess")
        flag = shininess_flag(values[k], std[k], constrained[k])
        if flag is not None:
            flags.append(flag)
            explained.add("material.shininess")
    loose = [name for name, ok in zip(names, constrained, strict=True) if not ok and name not in explained]
    if loose:
        flags.append("not constrained by the data: " + ", ".join(loose))
    p = len(names)
    for i in range(p):
        for j in range(i + 1, p):
            if constrained[i] and constrained[j] and abs(correlation[i, j]) > _HIGH_CORRELATION \
                    and names[i] not in explained and names[j] not in explained:
                flags.append(f"{names[i]} and {names[j]} are almost fully correlated "
                             f"(rho = {correlation[i, j]:+.3f}):"
                             " only a combination of them is constrained")
    if noise_known and reduced_chi2 > limit:
        flags.append(f"reduced chi-square is {reduced_chi2:.2f} with a known noise model: the model does not "
                     "explain the photos (unmodelled shadows or interreflection, wrong material or rig?)")
    return tuple(flags)


def shininess_flag(value: float, std: float, constrained: bool) -> str | None:
    """The flag for a fitted shininess ``n = value`` that the data do not constrain (not constrained at all,
    or a relative standard error above `_LOOSE_SHININESS`: no highlight visible), else ``None``."""
    relative = std / max(value, 1e-12)
    if constrained and not relative > _LOOSE_SHININESS:  # (a NaN standard error raises no flag, as before)
        return None
    detail = (f"relative standard error {relative:.2g}" if constrained
              else "the data carry no information on it")
    return f"no highlight visible: shininess not constrained (n = {value:.3g}, {detail})"


def inadequacy(numbers: dict, options, noise_known: bool, nfree: int) -> str:
    """The status of a converged fit that `lightfit.engine.verdict` did not accept, in words."""
    reduced = float(numbers["reduced_chi2_plain"])
    limit = float(options.reduced_chi2_limit(nfree))
    if noise_known and reduced > limit:
        return (f"inadequate: reduced chi-square {reduced:.3g} with a known noise model (accepted up to "
                f"{limit:.3g}) after {int(numbers['starts'])} starts: the data contradict the "
                "fitted rig")
    return (f"inadequate: a start of the search scored a cost of {float(numbers['best_start_cost']):.4g}, "
            f"below the solution's {float(numbers['solution_start_cost']):.4g}: a better basin was not "
            "reached")


def _environment_flags(names, values, std, constrained, correlation, free: FreeParameters,
                       explained: set) -> list[str]:
    """Identifiability of an SH environment, in words, per band: not constrained (it loads on the null
    space), trading against another band (coefficients of different bands correlated beyond
    `_HIGH_CORRELATION`: the visible normals see only part of the sphere, e.g. one view of a convex object
    sees half of it and its zonal bands along the view axis nearly coincide there), or weakly constrained
    (standard error above `_LOOSE_BAND` of the band-0 coefficient). Marks the names it explains."""
    flags = []
    prefix = "environment."
    reference = max(max(abs(values[names.index(f"{prefix}L[0,0].{c}")]) for c in "rgb"), 1e-12)
    bands = {band: [names.index(f"{prefix}L[{band},{m}].{c}") for m in range(-band, band + 1) for c in "rgb"]
             for band in range(free.environment + 1)}
    advice = ("the visible normals (and mirror directions) do not cover enough of the sphere (one view of a "
              "convex object sees about half of it); add views from other sides or fit a lower order")
    for band, entries in bands.items():
        loose = [names[k] for k in entries if not constrained[k]]
        worst = max(float(std[k]) for k in entries)
        if loose:
            flags.append(f"environment band {band} is not constrained by the data ({', '.join(loose)}): "
                         + advice)
            explained.update(names[k] for k in entries)
        elif band > 0 and worst > _LOOSE_BAND * reference:
            flags.append(f"environment band {band} is weakly constrained: its largest standard error "
                         f"({worst:.3g}) is {worst / reference:.2f} of the band-0 coefficient; " + advice)
            explained.update(names[k] for k in entries)
    pairs = []
    for band, entries in bands.items():
        for other in range(band + 1, free.environment + 1):
            for i in entries:
                for j in bands[other]:
                    if names[i] in explained or names[j] in explained \
                            or not (constrained[i] and constrained[j]):
                        continue
                    if abs(correlation[i, j]) > _HIGH_CORRELATION and names[i][-1] == names[j][-1]:
                        pairs.append((names[i], names[j], float(correlation[i, j])))
    if pairs:
        shown = "; ".join(f"{a[len(prefix):-2]} ~ {b[len(prefix):-2]} (rho {rho:+.3f}, {a[-1]})"
                          for a, b, rho in pairs[:6])
        more = "; ..." if len(pairs) > 6 else ""
        flags.append(f"environment bands trade against each other ({shown}{more}): only combinations of them "
                     "are constrained, because " + advice)
        explained.update(name for pair in pairs for name in pair[:2])
    return flags


def _finite_tree(tree):
    return jax.tree_util.tree_map(lambda x: np.nan_to_num(np.asarray(x), nan=0.0, posinf=0.0, neginf=0.0)
                                  if np.issubdtype(np.asarray(x).dtype, np.floating) else x, tree)


def result_from_output(numbers: dict, free: FreeParameters, *, options, noise_known: bool, precision: str,
                       time_s: float, held: tuple[str, ...] = ()) -> FitResult:
    """A `FitResult` from one member's engine numbers (host NumPy leaves: `EngineOutput` fields plus
    ``center``, and optionally ``solution``: its ``(rig, material)`` as device arrays, used as the result's
    when finite): standard errors, correlations, status and flags in words."""
    names = free.names()
    rig, material = numbers["rig"], numbers["material"]
    covariance = np.asarray(numbers["covariance"], np.float64)
    values = np.asarray(numbers["values"], np.float64)
    factor = np.asarray(numbers["factor"], np.float64)
    std = np.sqrt(np.clip(np.diag(covariance), 0.0, None)) * np.abs(factor)
    constrained = ~np.asarray(numbers["unconstrained"], bool)
    correlation = correlation_of(covariance)
    ndata = int(numbers["ndata"])
    nfree = max(ndata - len(names), 1)
    chi2 = float(numbers["chi2"])
    reduced = chi2 / nfree
    status, success = status_text(int(numbers["status"]))
    if not bool(numbers["adequate"]):  # said also when the solver did not converge either
        words = inadequacy(numbers, options, noise_known, nfree)
        status, success = (words if success else f"{status}; {words}"), False
    history = None
    if options.record_history:
        history = np.asarray(numbers["history"], np.float64)[:int(numbers["history_length"])]
    all_finite = bool(numbers["finite"]) and np.all(np.isfinite(values)) \
        and np.all(np.isfinite(covariance))
    if all_finite:
        flags = _flags(numbers, free, rig, names, values, std, constrained, correlation, reduced, noise_known,
                       float(options.reduced_chi2_limit(nfree)))
    else:
        # Keep the result free of NaN/Inf: zeros with a status and a flag that say what happened.
        status, success = "non-finite values met", False
        values = np.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0)
        std = np.nan_to_num(std, nan=0.0, posinf=0.0, neginf=0.0)
        covariance = np.nan_to_num(covariance, nan=0.0, posinf=0.0, neginf=0.0)
        chi2 = reduced = 0.0
        rig, material = _finite_tree((rig, material))
        flags = ("the residuals or their Jacobian are not finite at the solution: nothing is constrained",)
    if numbers.get("solution") is not None and all_finite:
        rig, material = numbers["solution"]  # the engine's own device arrays (`lightfit.fitting._unstack`)
    else:
        rig, material = jax.device_put((rig, material))  # one call for every leaf (not one transfer per leaf)
    return FitResult(
        rig=rig, material=material, names=names, values=values, std=std, constrained=constrained,
        covariance=covariance, correlation=correlation, direction_std_deg=_direction_std(names, std, free),
        cost=0.5 * chi2, chi2=chi2, reduced_chi2=reduced, ndata=ndata, nfree=int(nfree), status=status,
        success=success, steps=int(numbers["steps"]), starts=int(numbers["starts"]), flags=flags, held=held,
        time_s=float(time_s), solver=options.solver, linear_solver=options.linear_solver, precision=precision,
        noise_known=noise_known, history=history, misfit_ratio=float(numbers["misfit"]))


@jit(static_argnames=("free", "options"))
def _assess_jit(problem: Problem, free: FreeParameters, rig: LightRig, material: Material, options):
    return assess_solution(problem, free, rig, material, options)


def assess(problem: Problem, free: FreeParameters, rig: LightRig, material: Material, *, options,
           status_index: int, steps: int, starts: int, start_time: float,
           history: np.ndarray | None = None) -> FitResult:
    """A `FitResult` at a given solution (covariance, standard errors and flags there), outside the engine:
    for solutions found by other means (tests, Monte-Carlo studies)."""
    numbers = jax.device_get(_assess_jit(problem, free, rig, material, dataclasses.replace(
        options, record_history=False)))
    ndata = int(numbers["ndata"])
    reduced = float(numbers["chi2_plain"]) / max(ndata - free.size, 1)
    # Adequacy here is the noise test alone (no search was run to compare basins with).
    numbers = dict(numbers, status=status_index, steps=steps, starts=starts,
                   center=np.asarray(problem.center),
                   adequate=not (problem.noise_known and options.robust is None
                                 and reduced > float(options.reduced_chi2_limit(max(ndata - free.size, 1)))),
                   reduced_chi2_plain=reduced, best_start_cost=np.inf, solution_start_cost=np.inf)
    result = result_from_output(numbers, free, options=dataclasses.replace(options, record_history=False),
                                noise_known=problem.noise_known,
                                precision=str(np.dtype(problem.observed.dtype)),
                                time_s=time.perf_counter() - start_time)
    return dataclasses.replace(result, history=history) if history is not None else result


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


@jit(static_argnames=("free",))
def _bound(problem: Problem, free: FreeParameters, rig: LightRig, material: Material,
           noise: NoiseParameters | None):
    param = Parameterization.anchored(rig, material, free, problem.length_scale, SOLUTION_INTENSITY_FLOOR)
    rig, material = param.unpack(param.zeros())
    if noise is not None:
        problem = problem.with_weights(noise.weights_at(problem, rig, material))
    _, jacobian = residuals_and_jacobian(param.zeros(), problem, param)
    covariance, _, _ = covariance_from_jacobian(jacobian, 1.0)
    _, factor = natural_units(rig, material, free, problem.length_scale, SOLUTION_INTENSITY_FLOOR)
    return covariance, factor


def cramer_rao_bound(problem: Problem, free: FreeParameters, rig: LightRig, material: Material,
                     noise: NoiseModel | None = None) -> CramerRaoBound:
    """The bound for the true ``rig``/``material``: inverse Fisher information ``(J^T J)^-1`` with residuals
    whitened by ``noise`` evaluated at the true model (or by the problem's weights when ``noise`` is None)."""
    dtype = problem.observed.dtype
    parameters = None if noise is None else NoiseParameters.of(noise, dtype)
    covariance, factor = jax.device_get(_bound(problem, free, rig, material, parameters))
    covariance = np.asarray(covariance, np.float64)
    std = np.sqrt(np.clip(np.diag(covariance), 0.0, None)) * np.abs(np.asarray(factor, np.float64))
    names = free.names()
    return CramerRaoBound(names, std, covariance, _direction_std(names, std, free))
