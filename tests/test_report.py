"""`lightfit.report`: the text report and the JSON of a hand-built `FitResult` (no fitting, so fast).

What is checked: truth errors of tiny angles from float32 directions that are not exactly unit; every held
value of each light stated (report and JSON); the layout (verdict and warnings first, only strong correlations
listed and the rest counted); truth errors in percent for intensities, ambient and shininess; the JSON's unit
directions, whole material and tilt entries that do not pose as values.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

import lightfit as lf
from lightfit.params import FreeParameters
from lightfit.report import fit_report, result_to_json

TRUE_DIRECTION = np.array([0.70223975, 0.5141469, 0.4924554])


def _tilted(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    across = np.cross(axis, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    return np.cos(np.radians(degrees)) * axis + np.sin(np.radians(degrees)) * across


def _rig(direction, scale: float = 1.0) -> lf.LightRig:
    """directional + point (attenuation 0.5, 0, 1) + area (2 x 0.5, facing -z, 3 x 3 samples) + ambient."""
    return lf.LightRig(
        [lf.DirectionalLight(np.asarray(direction, np.float32),
                             np.float32(scale) * np.float32([0.8, 0.82, 0.84])),
         lf.PointLight((1.0, 2.0, 3.0), scale * np.array([2.0, 2.0, 2.0]), attenuation=(0.5, 0.0, 1.0)),
         lf.AreaLight((0.0, 0.0, 4.0), (0.0, 0.0, -2.0), size=(2.0, 0.5), intensity=scale * 3.0,
                      samples_per_side=3)],
        lf.AmbientLight(scale * np.array([0.04, 0.05, 0.06])))


def _natural_values(rig: lf.LightRig, shininess: float) -> np.ndarray:
    values = []
    for light in rig.lights:
        if isinstance(light, lf.DirectionalLight):
            values += [0.0, 0.0]
        else:
            where = light.position if isinstance(light, lf.PointLight) else light.center
            values += np.asarray(where).tolist()
        values += np.asarray(light.intensity).tolist()
    return np.array(values + np.asarray(rig.ambient.intensity).tolist() + [shininess])


def make_result(rig: lf.LightRig, *, correlation=None, flags=(), success=True, shininess=32.0):
    """A `FitResult` as `lightfit.fit` returns for ``rig`` (its kinds, ambient and shininess free)."""
    names = FreeParameters(rig.kinds).names()
    p = len(names)
    std = np.full(p, 0.01)
    correlation = np.eye(p) if correlation is None else correlation
    return lf.FitResult(
        rig=rig, material=lf.Material(ka=0.6, kd=0.6, ks=0.3, shininess=shininess), names=names,
        values=_natural_values(rig, shininess), std=std, constrained=np.ones(p, bool),
        covariance=correlation * np.outer(std, std), correlation=correlation,
        direction_std_deg=tuple(0.02 if kind == "directional" else None for kind in rig.kinds),
        cost=100.0, chi2=200.0, reduced_chi2=1.01, ndata=300, nfree=300 - p,
        status="converged" if success else "stopped at max_steps without converging", success=success,
        steps=7, starts=1, flags=tuple(flags),
        held=(), time_s=1.5, solver="lm", linear_solver="cholesky", precision="float32", noise_known=True)


def _number_after(text: str, label: str) -> float:
    match = re.search(re.escape(label) + r" ([-+0-9.e]+)", text)
    assert match, f"{label!r} not in the report:\n{text}"
    return float(match.group(1))


@pytest.mark.parametrize("degrees", [0.002, 0.011, 0.0285])
@pytest.mark.parametrize("norm", [1.0 + 2.5e-7, 1.0 - 2.5e-7])
def test_truth_direction_error_of_tiny_angles(degrees, norm):
    """A float32 fitted direction 0.002-0.03 deg off, its norm off by 2.5e-7 as float32 fits leave it: the
    report's direction error is the angle to 1% (``arccos`` of the raw dot read 0.0000 or ~0.02 deg off)."""
    fitted = np.asarray(norm * _tilted(TRUE_DIRECTION, degrees), np.float32)
    result = make_result(_rig(fitted))
    text = fit_report(result, truth=_rig(TRUE_DIRECTION))
    exact = lf.angle_between_deg(np.asarray(fitted, np.float64), TRUE_DIRECTION)
    assert exact == pytest.approx(degrees, rel=1e-3)
    assert _number_after(text, "vs truth: direction error") == pytest.approx(exact, rel=0.01)


def test_every_held_light_value_is_stated():
    """The point light's attenuation and the area light's size, normal and sample grid: in the report's
    [[Held]] section and in the JSON's ``held`` words and per-light ``held`` values."""
    result = make_result(_rig(TRUE_DIRECTION))
    text = fit_report(result)
    held = text.split("[[Held]]", 1)[1].split("[[", 1)[0]
    assert "lights[1] (point): attenuation 1 / (0.5 + 0 d + 1 d^2)" in held
    assert "lights[2] (area): size 2 x 0.5" in held and "normal (0, 0, -1)" in held and "3 x 3" in held
    data = json.loads(json.dumps(result_to_json(result), allow_nan=False))
    assert any("attenuation" in words for words in data["held"])
    assert any("size 2 x 0.5" in words for words in data["held"])
    assert data["lights"][1]["held"] == {"attenuation": [0.5, 0.0, 1.0]}
    area = {"size": [2.0, 0.5], "normal": [0.0, 0.0, -1.0], "samples_per_side": 3}
    assert data["lights"][2]["held"] == area


def _many_correlations(p: int, strong: int, weak: int) -> np.ndarray:
    """A symmetric ``(p, p)`` matrix with ones on the diagonal, ``strong`` pairs at |rho| 0.75-0.95 and
    ``weak`` pairs at 0.2, the rest 0."""
    rho = np.eye(p)
    pairs = [(i, j) for i in range(p) for j in range(i + 1, p)]
    for k, (i, j) in enumerate(pairs[:strong + weak]):
        rho[i, j] = rho[j, i] = (-1) ** k * (0.95 - 0.02 * k) if k < strong else 0.2
    return rho


def test_layout_verdict_and_warnings_first_strong_correlations_only():
    """Verdict, then warnings, before the statistics; of 10 strong and 40 weak correlations, 5 are listed
    (strongest first) and the rest counted; the JSON keeps the whole matrix and lists every strong pair."""
    rig = _rig(TRUE_DIRECTION)
    p = len(FreeParameters(rig.kinds).names())
    result = make_result(rig, correlation=_many_correlations(p, 10, 40), flags=("something to read",))
    lines = fit_report(result).splitlines()
    assert lines[0] == "[[Verdict]]"
    assert lines[1] == "    converged, with 1 warning below: read them before using the values"
    assert lines[2] == "[[Warnings]]" and lines[3] == "    something to read"
    assert lines.index("[[Fit Statistics]]") > lines.index("[[Warnings]]")
    listed = [line for line in lines if line.startswith("    C(")]
    assert len(listed) == 5
    assert listed[0].endswith("+0.9500") and listed[1].endswith("-0.9300")
    assert "    ... and 5 more with |rho| >= 0.7" in lines
    assert "    40 weaker pairs with 0.1 <= |rho| < 0.7 not listed" in lines
    assert len(lines) < 50
    data = result_to_json(result)
    assert len(data["strong_correlations"]) == 10 and np.shape(data["correlation"]) == (p, p)
    assert list(data)[:5] == ["format_version", "verdict", "status", "success", "flags"]
    # Python callers keep the old keyword: a lower threshold lists more.
    assert sum(line.startswith("    C(") for line in fit_report(result, min_correlation=0.1,
                                                                max_correlations=100).splitlines()) == 50


def test_not_converged_verdict():
    result = make_result(_rig(TRUE_DIRECTION), success=False)
    assert fit_report(result).splitlines()[1].startswith("    NOT converged (stopped at max_steps")
    assert result_to_json(result)["verdict"].startswith("NOT converged")


def test_truth_errors_in_percent_for_lights_ambient_and_shininess():
    """Everything 1% high against the truth (shininess 2% low): each "vs truth" line says +1% (or -2%)."""
    result = make_result(_rig(TRUE_DIRECTION, scale=1.01), shininess=31.36)
    truth_material = lf.Material(ka=0.6, kd=0.6, ks=0.3, shininess=32.0)
    text = fit_report(result, truth=_rig(TRUE_DIRECTION), truth_material=truth_material)
    truth_lines = [line.strip() for line in text.splitlines() if "vs truth" in line]
    intensity = [line for line in truth_lines if "intensity error" in line]
    assert len(intensity) == 4  # three lights and the ambient
    for line in intensity:
        assert line.endswith("error (+1%, +1%, +1%)"), line
    assert "vs truth: position error 0 (world units)" in truth_lines
    assert "vs truth: center error 0 (world units)" in truth_lines
    assert "vs truth: shininess error -2% (n = 31.36, true 32)" in truth_lines
    fewer = lf.LightRig(_rig(TRUE_DIRECTION).lights[:1], _rig(TRUE_DIRECTION).ambient)
    text = fit_report(result, truth=fewer)
    assert "vs truth: the truth has no light here: not compared" in text
    assert "vs truth: the truth has 1 lights, the fit 3" in text
    # Without truth_material (the old call), no shininess comparison, and nothing breaks.
    assert "shininess error" not in fit_report(result, truth=_rig(TRUE_DIRECTION))


def test_standard_errors_have_their_relative_size():
    """lmfit style: ``value +/- std (relative %)`` for entries with a nonzero value."""
    text = fit_report(make_result(_rig(TRUE_DIRECTION)))
    assert "shininess  = 32 +/- 0.01 (0.031%)" in text


def test_json_unit_directions_whole_material_and_tilts_without_values():
    fitted = np.asarray((1.0 + 2.5e-7) * _tilted(TRUE_DIRECTION, 0.01), np.float32)
    data = json.loads(json.dumps(result_to_json(make_result(_rig(fitted))), allow_nan=False))
    assert data["format_version"] == 2
    direction = np.array(data["lights"][0]["direction"])
    assert np.linalg.norm(direction) == pytest.approx(1.0, abs=1e-12)
    assert lf.angle_between_deg(direction, np.asarray(fitted, np.float64)) < 1e-9
    assert data["lights"][0]["direction_std_deg"] == 0.02
    assert data["lights"][1]["position"] == [1.0, 2.0, 3.0]
    assert data["lights"][1]["position_std"] == [0.01] * 3
    assert data["lights"][2]["center"] == [0.0, 0.0, 4.0]
    assert set(data["material"]) >= {"ka", "kd", "ks", "shininess", "shininess_std"}
    assert data["material"]["ka"] == pytest.approx([0.6] * 3) and data["material"]["shininess_std"] == 0.01
    tilt = data["parameters"]["lights[0].direction.u"]
    assert tilt["value"] is None and tilt["unit"] == "deg" and tilt["tilt_of"] == "lights[0].direction"
    assert tilt["std"] == 0.01
    assert data["parameters"]["lights[1].position.x"]["value"] == 1.0
