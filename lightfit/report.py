"""Reports of a `FitResult`: text in the style of lmfit's ``fit_report``, and a JSON-ready dict."""

from __future__ import annotations

import math

import numpy as np

from lightfit.result import FitResult
from lightfit.scene import AreaLight, DirectionalLight, PointLight

JSON_FORMAT_VERSION = 1
_CORRELATION_SHOWN = 0.1  # correlations below this are left out of the text report, as lmfit does


def _vector(values) -> str:
    return "(" + ", ".join(f"{v:.5g}" for v in np.asarray(values).tolist()) + ")"


def _entry(result: FitResult, name: str) -> str:
    i = result.names.index(name)
    if not result.constrained[i]:
        return f"{result.values[i]:.6g} (not constrained)"
    return f"{result.values[i]:.6g} +/- {result.std[i]:.3g}"


def fit_report(result: FitResult, *, truth=None, min_correlation: float = _CORRELATION_SHOWN) -> str:
    """A multi-line, human-readable report: statistics, values with standard errors, flags, correlations.

    ``truth``: an optional `LightRig` to print errors against (for synthetic data).
    """
    lines = ["[[Fit Statistics]]",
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
        lines.append(f"    {prefix}: {light.kind}")
        if isinstance(light, DirectionalLight):
            sigma = result.direction_std_deg[index]
            u = result.names.index(f"{prefix}.direction.u")
            shown = "not constrained" if not result.constrained[u] else f"+/- {sigma:.3g} deg (RMS angle)"
            lines.append(f"        direction  = {_vector(light.direction)} {shown}")
        elif isinstance(light, (PointLight, AreaLight)):
            label = "position" if isinstance(light, PointLight) else "center"
            parts = [_entry(result, f"{prefix}.position.{axis}") for axis in "xyz"]
            lines.append(f"        {label:<10} = " + ", ".join(parts))
        if f"{prefix}.intensity.r" in result.names:
            parts = [_entry(result, f"{prefix}.intensity.{c}") for c in "rgb"]
            lines.append("        intensity  = " + ", ".join(parts))
        else:
            lines.append(f"        intensity  = {_vector(light.intensity)} (held)")
        if truth is not None and index < len(truth.lights):
            lines.extend(f"        vs truth: {text}" for text in _truth_errors(light, truth.lights[index]))
    if "ambient.intensity.r" in result.names:
        lines.append("    ambient: " + ", ".join(_entry(result, f"ambient.intensity.{c}") for c in "rgb"))
    lines.append("[[Material]]")
    if "material.shininess" in result.names:
        lines.append(f"    shininess  = {_entry(result, 'material.shininess')}")
    else:
        lines.append(f"    shininess  = {float(result.material.shininess):.6g} (held)")
    for name in ("material.ks_scale", "material.albedo_scale"):
        if name in result.names:
            lines.append(f"    {name.split('.')[1]:<10} = {_entry(result, name)}")
    if result.held:
        lines.append("[[Held]]")
        lines.extend(f"    {text}" for text in result.held)
    if result.flags:
        lines.append("[[Warnings]]")
        lines.extend(f"    {text}" for text in result.flags)
    pairs = []
    for i in range(result.nvarys):
        for j in range(i + 1, result.nvarys):
            rho = result.correlation[i, j]
            if abs(rho) >= min_correlation and result.constrained[i] and result.constrained[j]:
                pairs.append((abs(rho), f"    C({result.names[i]}, {result.names[j]}) = {rho:+.4f}"))
    if pairs:
        lines.append(f"[[Correlations]] (unreported correlations are < {min_correlation:.3f})")
        lines.extend(text for _, text in sorted(pairs, key=lambda pair: -pair[0]))
    return "\n".join(lines)


def _truth_errors(light, true_light) -> list[str]:
    out = []
    if isinstance(light, DirectionalLight) and isinstance(true_light, DirectionalLight):
        a = np.asarray(light.direction, np.float64)
        b = np.asarray(true_light.direction, np.float64)
        b = b / np.linalg.norm(b)
        out.append(f"direction error {np.degrees(np.arccos(np.clip(a @ b, -1, 1))):.4f} deg")
    elif isinstance(light, PointLight) and isinstance(true_light, PointLight):
        out.append(f"position error {np.linalg.norm(np.asarray(light.position) - np.asarray(true_light.position)):.4g}")
    relative = np.asarray(light.intensity) / np.maximum(np.asarray(true_light.intensity), 1e-12) - 1.0
    out.append("intensity relative error " + _vector(relative))
    return out


def _finite_or_none(x: float):
    x = float(x)
    return x if math.isfinite(x) else None


def result_to_json(result: FitResult, *, extra: dict | None = None) -> dict:
    """A JSON-serializable dict: the fitted rig (capture-format lights), values with standard errors
    (``null`` where not constrained), covariance and correlations, statistics, status, flags and timing."""
    from lightfit.capture.serialize import rig_to_json  # the capture format owns light serialization

    parameters = {
        name: {"value": float(value), "std": float(std) if ok else None, "constrained": bool(ok)}
        for name, value, std, ok in zip(result.names, result.values, result.std, result.constrained)}
    out = {
        "format_version": JSON_FORMAT_VERSION,
        "status": result.status,
        "success": bool(result.success),
        "rig": rig_to_json(result.rig),
        "material": {"shininess": float(result.material.shininess),
                     "ks": np.asarray(result.material.ks).tolist(), "kd": np.asarray(result.material.kd).tolist()},
        "direction_std_deg": [None if s is None else float(s) for s in result.direction_std_deg],
        "parameters": parameters,
        "names": list(result.names),
        "covariance": np.asarray(result.covariance).tolist(),
        "correlation": np.asarray(result.correlation).tolist(),
        "statistics": {"chi2": _finite_or_none(result.chi2), "reduced_chi2": _finite_or_none(result.reduced_chi2),
                       "ndata": result.ndata, "nfree": result.nfree, "nvarys": result.nvarys,
                       "noise_model": bool(result.noise_known)},
        "solver": {"name": result.solver, "linear_solver": result.linear_solver, "precision": result.precision,
                   "steps": result.steps, "starts": result.starts},
        "time_s": result.time_s,
        "flags": list(result.flags),
        "held": list(result.held),
    }
    if result.history is not None:
        out["history"] = [float(c) for c in result.history]
    if extra:
        out.update(extra)
    return out
