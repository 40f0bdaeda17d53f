"""Reports of a `FitResult`: text in the style of lmfit's ``fit_report``, and a JSON-ready dict.

Both put what a reader needs first: the verdict and the warnings, then the statistics, the fitted values with
their standard errors (and, for synthetic data, their errors against the truth), the material, every held
value in words, and only the strong correlations (the full matrix is in the JSON).
"""

from __future__ import annotations

import math

import numpy as np

from lightfit.geometry import angle_between_deg
from lightfit.result import FitResult
from lightfit.scene import AreaLight, DirectionalLight, LightRig, Material, PointLight

JSON_FORMAT_VERSION = 2  # 2: "parameters" tilts have "value": null; "verdict", "lights", material ka
STRONG_CORRELATION = 0.7  # the text report shows correlations with |rho| at or above this ...
MAX_CORRELATIONS_SHOWN = 5  # ... at most this many, strongest first
_CORRELATION_COUNTED = 0.1  # weaker pairs down to this are counted in one line (lmfit's threshold)


# ------------------------------------------------------------------------------------------------ words


def verdict(result: FitResult) -> str:
    """One line: did the fit converge, and are there warnings to read before using its values."""
    count = len(result.flags)
    warnings = f"{count} warning{'s' if count != 1 else ''}"
    if not result.success:
        return (f"NOT converged ({result.status}): the values are where the solver stopped, not a fit"
                + (f"; {warnings} below" if count else ""))
    if count:
        return f"converged, with {warnings} below: read them before using the values"
    return "converged, no warnings"


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    norm = np.linalg.norm(v)
    return v / norm if norm > 0 else v


def _vector(values, digits: int = 5) -> str:
    return "(" + ", ".join(f"{v:.{digits}g}" for v in np.asarray(values, np.float64).tolist()) + ")"


def _percent(x: float) -> str:
    return f"{100.0 * x:+.3g}%"


def held_light_values(result: FitResult) -> list[str]:
    """Per light, in words, every attribute the fit does not free (it keeps the rig's value): a point light's
    attenuation; an area light's size, normal and integration grid. Ambient too, when it is not fitted."""
    out = []
    for index, light in enumerate(result.rig.lights):
        prefix = f"lights[{index}] ({light.kind})"
        if isinstance(light, PointLight):
            c, lin, q = np.asarray(light.attenuation, np.float64).tolist()
            kind = " (inverse-square)" if (c, lin, q) == (0.0, 0.0, 1.0) else ""
            out.append(f"{prefix}: attenuation 1 / ({c:.4g} + {lin:.4g} d + {q:.4g} d^2){kind}: held")
        elif isinstance(light, AreaLight):
            width, height = np.asarray(light.size, np.float64).tolist()
            s = light.samples_per_side
            out.append(f"{prefix}: size {width:.4g} x {height:.4g} (world units), normal "
                       f"{_vector(_unit(light.normal), 4)}, {s} x {s} integration samples: held")
    ambient_said = any(text.startswith("ambient") for text in result.held)
    if "ambient.intensity.r" not in result.names and not ambient_said:
        out.append(f"ambient.intensity: held at {_vector(result.rig.ambient.intensity)}")
    return out


def _held(result: FitResult) -> list[str]:
    return list(result.held) + held_light_values(result)


def _correlated_pairs(result: FitResult, threshold: float) -> list[tuple[float, str, str]]:
    """``(rho, name_i, name_j)`` for constrained pairs with ``|rho| >= threshold``, strongest first."""
    pairs = []
    for i in range(result.nvarys):
        for j in range(i + 1, result.nvarys):
            rho = float(result.correlation[i, j])
            if abs(rho) >= threshold and result.constrained[i] and result.constrained[j]:
                pairs.append((rho, result.names[i], result.names[j]))
    return sorted(pairs, key=lambda pair: -abs(pair[0]))


# ----------------------------------------------------------------------------------------------- report


def _entry(result: FitResult, name: str) -> str:
    """``value +/- std (relative %)``, or ``value (not constrained)``; no relative size for positions (their
    values depend on where the world origin is)."""
    i = result.names.index(name)
    value, std = float(result.values[i]), float(result.std[i])
    if not result.constrained[i]:
        return f"{value:.6g} (not constrained)"
    relative = f" ({100.0 * std / abs(value):.2g}%)" if value != 0 and ".position." not in name else ""
    return f"{value:.6g} +/- {std:.3g}{relative}"


def fit_report(result: FitResult, *, truth: LightRig | None = None, truth_material: Material | None = None,
               min_correlation: float = STRONG_CORRELATION,
               max_correlations: int = MAX_CORRELATIONS_SHOWN) -> str:
    """A multi-line, human-readable report, in this order: verdict, warnings, fit statistics, lights, ambient,
    material, held values, strong correlations.

    Args:
        result: the fit.
        truth: an optional true `LightRig` (synthetic data): each light and the ambient get a "vs truth" line
            (direction error in degrees, position error in world units, intensity errors in percent).
        truth_material: an optional true `Material`: adds "vs truth" for shininess (and ks / kd when scaled).
        min_correlation: correlations with ``|rho|`` below this are only counted, not listed.
        max_correlations: at most this many correlations are listed, strongest first; the JSON has them all.
    """
    lines = ["[[Verdict]]", f"    {verdict(result)}"]
    if result.flags:
        lines.append("[[Warnings]]")
        lines.extend(f"    {text}" for text in result.flags)
    if result.rig_evidence:
        lines.append("[[Rig chosen from the data]]")
        lines.extend(f"    {text}" for text in result.rig_evidence)
    lines += ["[[Fit Statistics]]",
              f"    status             = {result.status}",
              f"    solver             = {result.solver} ({result.linear_solver}), {result.precision}",
              f"    # starts / steps   = {result.starts} / {result.steps}",
              f"    # data points      = {result.ndata}",
              f"    # variables        = {result.nvarys}",
              f"    chi-square         = {result.chi2:.6g}",
              f"    reduced chi-square = {result.reduced_chi2:.6g}"
              + ("" if result.noise_known else "  (no noise model: error bars scaled by it)"),
              f"    time               = {result.time_s:.3f} s",
              "[[Lights]]"]
    for index, light in enumerate(result.rig.lights):
        prefix = f"lights[{index}]"
        lit = f" (image {result.light_views[index]} only)" if result.light_views else ""
        lines.append(f"    {prefix}: {light.kind}{lit}")
        if isinstance(light, DirectionalLight):
            sigma = result.direction_std_deg[index]
            u = result.names.index(f"{prefix}.direction.u")
            shown = "not constrained" if not result.constrained[u] else f"+/- {sigma:.3g} deg (RMS angle)"
            lines.append(f"        direction  = {_vector(_unit(light.direction))} (unit) {shown}")
        elif isinstance(light, (PointLight, AreaLight)):
            label = "position" if isinstance(light, PointLight) else "center"
            parts = [_entry(result, f"{prefix}.position.{axis}") for axis in "xyz"]
            lines.append(f"        {label:<10} = " + ", ".join(parts))
        if f"{prefix}.intensity.r" in result.names:
            parts = [_entry(result, f"{prefix}.intensity.{c}") for c in "rgb"]
            lines.append("        intensity  = " + ", ".join(parts))
        else:
            lines.append(f"        intensity  = {_vector(light.intensity)} (held)")
        if truth is not None:
            true_light = truth.lights[index] if index < len(truth.lights) else None
            lines.extend(f"        vs truth: {text}" for text in _light_vs_truth(light, true_light))
    if truth is not None and len(truth.lights) != len(result.rig.lights):
        counts = f"the truth has {len(truth.lights)} lights, the fit {len(result.rig.lights)}"
        lines.append(f"    vs truth: {counts}")
    if "ambient.intensity.r" in result.names:
        lines.append("    ambient: " + ", ".join(_entry(result, f"ambient.intensity.{c}") for c in "rgb"))
    else:
        lines.append(f"    ambient: {_vector(result.rig.ambient.intensity)} (held)")
    if truth is not None:
        lines.append("        vs truth: intensity error "
                     + _relative_errors(result.rig.ambient.intensity, truth.ambient.intensity))
    if result.rig.environment is not None:
        lines.extend(_environment_lines(result, truth))
    lines.append("[[Material]]")
    material = result.material
    if "material.shininess" in result.names:
        lines.append(f"    shininess  = {_entry(result, 'material.shininess')}")
    else:
        lines.append(f"    shininess  = {float(material.shininess):.6g} (held)")
    for name in ("material.ks_scale", "material.albedo_scale"):
        if name in result.names:
            lines.append(f"    {name.split('.')[1]:<10} = {_entry(result, name)}")
    given = ", ".join(f"{field} {_vector(getattr(material, field), 4)}" for field in ("ka", "kd", "ks"))
    scaled = any(name in result.names for name in ("material.ks_scale", "material.albedo_scale"))
    lines.append(f"    {given} " + ("(with the fitted scales applied)" if scaled else "(given, not fitted)"))
    if truth_material is not None:
        lines.extend(f"        vs truth: {text}" for text in _material_vs_truth(result, truth_material))
    held = _held(result)
    if held:
        lines.append("[[Held]] (not fitted)")
        lines.extend(f"    {text}" for text in held)
    lines.extend(_correlation_lines(result, min_correlation, max_correlations))
    return "\n".join(lines)


def _relative_errors(fitted, true) -> str:
    """Per channel ``fitted / true - 1`` in percent; the absolute difference where the truth is 0."""
    fitted, true = np.asarray(fitted, np.float64), np.asarray(true, np.float64)
    parts = [_percent(f / t - 1.0) if t != 0 else f"{f - t:+.3g} (true 0)"
             for f, t in zip(fitted, true, strict=True)]
    return "(" + ", ".join(parts) + ")"


def _light_vs_truth(light, true_light) -> list[str]:
    if true_light is None:
        return ["the truth has no light here: not compared"]
    if true_light.kind != light.kind:
        return [f"the truth is a {true_light.kind} light here: not compared"]
    out = []
    if isinstance(light, DirectionalLight):
        angle = float(angle_between_deg(light.direction, true_light.direction))
        out.append(f"direction error {angle:.3g} deg")
    else:
        get = (lambda li: li.position) if isinstance(light, PointLight) else (lambda li: li.center)
        error = np.linalg.norm(np.asarray(get(light), np.float64) - np.asarray(get(true_light), np.float64))
        label = "position" if isinstance(light, PointLight) else "center"
        out.append(f"{label} error {error:.3g} (world units)")
    out.append("intensity error " + _relative_errors(light.intensity, true_light.intensity))
    return out


def _material_vs_truth(result: FitResult, true: Material) -> list[str]:
    fitted = result.material
    true_n = float(true.shininess)
    out = [f"shininess error {_percent(float(fitted.shininess) / true_n - 1.0)} "
           f"(n = {float(fitted.shininess):.4g}, true {true_n:.4g})"
           + ("" if "material.shininess" in result.names else " (held)")]
    if "material.ks_scale" in result.names:
        out.append("ks error " + _relative_errors(fitted.ks, true.ks))
    if "material.albedo_scale" in result.names:
        out.append("kd error " + _relative_errors(fitted.kd, true.kd))
    return out


def _correlation_lines(result: FitResult, threshold: float, limit: int) -> list[str]:
    strong = _correlated_pairs(result, threshold)
    weaker = len(_correlated_pairs(result, min(_CORRELATION_COUNTED, threshold))) - len(strong)
    shown = strong[:limit]
    lines = [f"[[Correlations]] (|rho| >= {threshold:.2g}; the full matrix is 'correlation' in the JSON)"]
    lines.extend(f"    C({a}, {b}) = {rho:+.4f}" for rho, a, b in shown)
    if not strong:
        lines.append(f"    none with |rho| >= {threshold:.2g}")
    if len(strong) > len(shown):
        lines.append(f"    ... and {len(strong) - len(shown)} more with |rho| >= {threshold:.2g}")
    if weaker > 0:
        lines.append(f"    {weaker} weaker pair{'s' if weaker != 1 else ''} with "
                     f"{min(_CORRELATION_COUNTED, threshold):.2g} <= |rho| < {threshold:.2g} not listed")
    return lines


# ------------------------------------------------------------------------------------------------- JSON


ENVIRONMENT_CONVENTION = (
    "radiance L(w) = sum_i c_i Y_i(w), w the unit world-space direction toward the light; real "
    "orthonormal SH without the Condon-Shortley phase, i = l(l+1)+m; irradiance E(N) = sum_i A_l c_i Y_i(N), "
    "A = (pi, 2pi/3, pi/4). arcore_27: ARCore's getEnvironmentalHdrAmbientSphericalHarmonics layout "
    "(9 x RGB interleaved, Condon-Shortley signs, unconvolved radiance, the capture's world frame taken as "
    "ARCore's, zero-padded to order 2)")


def _environment_lines(result: FitResult, truth: LightRig | None) -> list[str]:
    """The SH environment's coefficients with standard errors (and their errors against the truth)."""
    from lightfit.sh import COEFFICIENT_NAMES

    environment = result.rig.environment
    lines = [f"    environment: SH order {environment.order}, radiance coefficients (real orthonormal basis, "
             "world frame; lightfit.sh)"]
    true = None if truth is None or truth.environment is None else np.asarray(truth.environment.coefficients)
    for index in range(environment.coefficients.shape[0]):
        name = f"environment.{COEFFICIENT_NAMES[index]}"
        if f"{name}.r" in result.names:
            parts = ", ".join(_entry(result, f"{name}.{c}") for c in "rgb")
        else:
            parts = f"{_vector(environment.coefficients[index])} (held)"
        line = f"        {COEFFICIENT_NAMES[index]:<7} = {parts}"
        if true is not None and index < true.shape[0]:
            error = np.asarray(environment.coefficients[index], np.float64) - true[index]
            line += f"   (vs truth {_vector(error, 3)})"
        lines.append(line)
    return lines


def environment_json(result: FitResult) -> dict | None:
    """The fitted environment for people and tools: order, ``coefficients`` ``(n, 3)`` and
    ``coefficients_std`` (``None`` entries where not constrained), the ARCore 27-float layout and the
    convention in words; ``None`` without an environment."""
    from lightfit import sh

    environment = result.rig.environment
    if environment is None:
        return None
    coefficients = np.asarray(environment.coefficients, np.float64)
    std = []
    for index in range(coefficients.shape[0]):
        _, row = _values_and_std(result, f"environment.{sh.COEFFICIENT_NAMES[index]}", "rgb")
        std.append(row)
    return {"order": int(environment.order), "coefficients": coefficients.tolist(),
            "coefficients_std": std, "names": list(sh.COEFFICIENT_NAMES[:coefficients.shape[0]]),
            "arcore_27": sh.to_arcore(coefficients).tolist(),
            "convention": ENVIRONMENT_CONVENTION}


def _finite_or_none(x: float):
    x = float(x)
    return x if math.isfinite(x) else None


def _values_and_std(result: FitResult, block: str, labels) -> tuple[list[float] | None, list | None]:
    """A block's natural values and standard errors (``None`` per entry not constrained), or ``None, None``
    when the block is not fitted."""
    names = [f"{block}.{label}" for label in labels]
    if names[0] not in result.names:
        return None, None
    index = [result.names.index(name) for name in names]
    std = [float(result.std[i]) if result.constrained[i] else None for i in index]
    return [float(result.values[i]) for i in index], std


def _light_json(result: FitResult, index: int, light) -> dict:
    """One fitted light for people: unit direction or position, standard errors, held attributes."""
    prefix = f"lights[{index}]"
    out: dict = {"kind": light.kind}
    if result.light_views:  # one light per image: the image it lights
        out["image"] = result.light_views[index]
    if isinstance(light, DirectionalLight):
        u = result.names.index(f"{prefix}.direction.u")
        sigma = result.direction_std_deg[index]
        out["direction"] = _unit(light.direction).tolist()
        out["direction_std_deg"] = float(sigma) if sigma is not None and result.constrained[u] else None
        out["held"] = {}
    else:
        key = "position" if isinstance(light, PointLight) else "center"
        _, std = _values_and_std(result, f"{prefix}.position", "xyz")
        out[key] = np.asarray(light.position if isinstance(light, PointLight) else light.center,
                              np.float64).tolist()
        out[f"{key}_std"] = std
        if isinstance(light, PointLight):
            out["held"] = {"attenuation": np.asarray(light.attenuation, np.float64).tolist()}
        else:
            out["held"] = {"size": np.asarray(light.size, np.float64).tolist(),
                           "normal": _unit(light.normal).tolist(),
                           "samples_per_side": int(light.samples_per_side)}
    out["intensity"] = np.asarray(light.intensity, np.float64).tolist()
    _, std = _values_and_std(result, f"{prefix}.intensity", "rgb")
    out["intensity_std"] = std
    if std is None:
        out["held"]["intensity"] = out["intensity"]
    return out


def result_to_json(result: FitResult, *, extra: dict | None = None) -> dict:
    """A JSON-serializable dict, the readable part first.

    Keys: ``verdict``, ``status``, ``success``, ``flags`` (warnings), ``held`` (every held value, in words);
    ``lights`` (per light: unit ``direction`` with ``direction_std_deg``, or ``position``/``center`` with
    per-axis ``*_std``; ``intensity``, ``intensity_std``; ``held`` attributes), ``ambient``, ``material``
    (``ka``, ``kd``, ``ks``, ``shininess``, ``shininess_std``); ``rig`` (the capture format); statistics,
    solver, time; ``strong_correlations``; then for machines ``parameters`` (one entry per fitted entry,
    the rows of ``covariance`` and ``correlation`` in ``names`` order; standard errors ``null`` where not
    constrained; a direction's two tilt entries have ``"value": null`` and ``"unit": "deg"``: they are local
    coordinates around the fitted direction, which ``lights`` gives) and the cost ``history`` when recorded.
    """
    from lightfit.capture.serialize import rig_to_json  # the capture format owns light serialization

    parameters = {}
    for name, value, std, ok in zip(result.names, result.values, result.std, result.constrained, strict=True):
        entry = {"value": float(value), "std": float(std) if ok else None, "constrained": bool(ok)}
        if ".direction." in name:
            entry.update(value=None, unit="deg", tilt_of=name.rsplit(".", 1)[0])
        parameters[name] = entry
    _, ambient_std = _values_and_std(result, "ambient.intensity", "rgb")
    _, shininess_std = _values_and_std(result, "material", ("shininess",))
    material = result.material
    out = {
        "format_version": JSON_FORMAT_VERSION,
        "verdict": verdict(result),
        "status": result.status,
        "success": bool(result.success),
        "flags": list(result.flags),
        "rig_evidence": list(result.rig_evidence),
        "held": _held(result),
        "lights": [_light_json(result, index, light) for index, light in enumerate(result.rig.lights)],
        "ambient": {"intensity": np.asarray(result.rig.ambient.intensity, np.float64).tolist(),
                    "intensity_std": ambient_std, "fitted": ambient_std is not None},
        "material": {"ka": np.asarray(material.ka, np.float64).tolist(),
                     "kd": np.asarray(material.kd, np.float64).tolist(),
                     "ks": np.asarray(material.ks, np.float64).tolist(),
                     "shininess": float(material.shininess),
                     "shininess_std": None if shininess_std is None else shininess_std[0],
                     "fitted": [name.split(".", 1)[1] for name in result.names
                                if name.startswith("material.")]},
        "rig": rig_to_json(result.rig),
        "environment": environment_json(result),
        "direction_std_deg": [None if s is None else float(s) for s in result.direction_std_deg],
        "statistics": {"chi2": _finite_or_none(result.chi2),
                       "reduced_chi2": _finite_or_none(result.reduced_chi2), "ndata": result.ndata,
                       "nfree": result.nfree, "nvarys": result.nvarys,
                       "misfit_ratio": _finite_or_none(result.misfit_ratio),
                       "noise_model": bool(result.noise_known)},
        "solver": {"name": result.solver, "linear_solver": result.linear_solver,
                   "precision": result.precision, "steps": result.steps, "starts": result.starts},
        "time_s": result.time_s,
        "strong_correlations": [{"a": a, "b": b, "rho": rho}
                                for rho, a, b in _correlated_pairs(result, STRONG_CORRELATION)],
        "parameters": parameters,
        "names": list(result.names),
        "covariance": np.asarray(result.covariance).tolist(),
        "correlation": np.asarray(result.correlation).tolist(),
    }
    if result.history is not None:
        out["history"] = [float(c) for c in result.history]
    if extra:
        out.update(extra)
    return out
