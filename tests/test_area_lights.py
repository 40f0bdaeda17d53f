"""Area lights to a stated accuracy: the sample grid `area_samples_for` picks keeps the shader's irradiance
within its tolerance of an independently written analytic reference (Lambert's polygon formula)."""

from __future__ import annotations

import numpy as np
import pytest

import lightfit as lf
from lightfit.compiler import jit
from lightfit.scene import area_samples_for


def _corners(light: lf.AreaLight) -> np.ndarray:
    """The rectangle's corners ``(4, 3)``, counter-clockwise about its normal."""
    u, v = (np.asarray(a, np.float64) for a in lf.area_light_axes(light.normal))
    c = np.asarray(light.center, np.float64)
    a, b = np.asarray(light.size, np.float64) / 2
    return np.array([c - a * u - b * v, c + a * u - b * v, c + a * u + b * v, c - a * u + b * v])


def _clip_to_half_space(polygon: np.ndarray, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the part of ``polygon`` above the plane through ``point`` with ``normal``."""
    out = []
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        da, db = (a - point) @ normal, (b - point) @ normal
        if da >= 0:
            out.append(a)
        if da * db < 0:
            out.append(a + (b - a) * da / (da - db))
    return np.array(out)


def analytic_irradiance(light: lf.AreaLight, point: np.ndarray, normal: np.ndarray) -> float:
    """``integral of cos_emit cos_receive / d^2 dA`` over the part of the rectangle above the receiver's
    horizon (zero behind the emitter): Lambert's formula ``1/2 sum_i gamma_i n . unit(r_i x r_i+1)``."""
    polygon = _corners(light)
    emitter = np.asarray(lf.safe_normalize(light.normal), np.float64)
    if (point - np.asarray(light.center)) @ emitter <= 0:
        return 0.0
    polygon = _clip_to_half_space(polygon, point, normal)
    if len(polygon) < 3:
        return 0.0
    total = 0.0
    for i in range(len(polygon)):
        a, b = polygon[i] - point, polygon[(i + 1) % len(polygon)] - point
        cross = np.cross(a, b)
        gamma = np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))
        total += gamma * (cross / np.linalg.norm(cross)) @ normal
    return abs(total) / 2.0


def _configurations(rng, count: int, near: bool):
    """Random lights and receivers that see the whole rectangle above their horizon."""
    out = []
    while len(out) < count:
        size = rng.uniform(0.2, 1.5, 2)
        center = rng.normal(size=3)
        center *= (rng.uniform(0.7, 1.2) if near else rng.uniform(1.2, 4.0)) / np.linalg.norm(center)
        light = lf.AreaLight(center=center, normal=-center + 0.5 * rng.normal(size=3), size=size,
                             intensity=1.0)
        point = rng.normal(size=3)
        point *= rng.uniform(0.2, 0.5) / np.linalg.norm(point)
        normal = point / np.linalg.norm(point) + 0.3 * rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        emitter = np.asarray(lf.safe_normalize(light.normal))
        if np.any((_corners(light) - point) @ normal <= 0) or (point - center) @ emitter <= 0:
            continue
        out.append((light, point, normal))
    return out


def _shaded(light: lf.AreaLight, point, normal) -> float:
    """The shader's diffuse radiance (kd = 1, intensity 1, no ambient) at one point."""
    surface = lf.Surface(*(np.asarray(x, np.float64)[None] for x in (point, normal, np.ones(3), normal)))
    effects = lf.Effects(light_kinds=("area",), ambient=False)
    rig = lf.LightRig([light])
    return float(np.asarray(jit(lf.shade_surface, static_argnames="effects")(
        surface, rig, lf.Material(ka=0.0, kd=1.0), effects))[0, 0])


def test_reference_agrees_with_a_fine_midpoint_grid(x64):
    light = lf.AreaLight(center=(0.0, 0.0, 1.0), normal=(0.0, 0.0, -1.0), size=(1.0, 0.5))
    point, normal = np.zeros(3), np.array([0.0, 0.0, 1.0])
    fine = lf.AreaLight(light.center, light.normal, light.size, samples_per_side=256)
    assert analytic_irradiance(light, point, normal) == pytest.approx(_shaded(fine, point, normal), rel=1e-5)


@pytest.mark.parametrize("near", [False, True])
def test_chosen_grid_meets_the_tolerance(x64, near):
    tolerance = 0.005
    rng = np.random.default_rng(3 if near else 4)
    errors, counts = [], []
    for light, point, normal in _configurations(rng, 16, near):
        n = area_samples_for(light, point[None], tolerance=tolerance, max_per_side=64)
        sampled = lf.AreaLight(light.center, light.normal, light.size, samples_per_side=n)
        reference = analytic_irradiance(light, point, normal)
        errors.append(abs(_shaded(sampled, point, normal) / reference - 1.0))
        counts.append(n)
    assert max(errors) < tolerance, (max(errors), counts)
    if near:  # the default 4 x 4 grid is not enough there: the rule had to refine
        assert max(counts) > lf.scene.DEFAULT_AREA_SAMPLES


def test_default_grid_misses_the_bound_for_a_close_light(x64):
    """Why the rule exists: 4 x 4 samples for a light 0.56 radii from the surface is off by percents."""
    light = lf.AreaLight(center=(0.0, 0.0, 1.56), normal=(0.0, 0.0, -1.0), size=(1.0, 1.0),
                         samples_per_side=4)
    point, normal = np.array([0.3, 0.1, 1.0]), np.array([0.0, 0.0, 1.0])
    error = abs(_shaded(light, point, normal) / analytic_irradiance(light, point, normal) - 1.0)
    assert error > 0.005
    n = area_samples_for(light, point[None])
    fine = lf.AreaLight(light.center, light.normal, light.size, samples_per_side=n)
    assert abs(_shaded(fine, point, normal) / analytic_irradiance(light, point, normal) - 1.0) < 0.005


def test_rule_rejects_a_bad_tolerance():
    light = lf.AreaLight(center=(0.0, 0.0, 2.0), normal=(0.0, 0.0, -1.0))
    with pytest.raises(lf.InvalidSceneError, match="tolerance"):
        area_samples_for(light, np.zeros((1, 3)), tolerance=0.0)


def test_the_fit_refines_an_area_grid_until_its_bias_is_below_the_asked_standard_errors():
    """``FitOptions(area_grid_bias=z)``: after the fit `lightfit.fitting.area_grid_bias` estimates how far
    the area light's quadrature moves the fitted parameters (Richardson against a grid twice as fine,
    projected on the Jacobian) and, above ``z`` standard errors, the fit is solved again on a finer grid.
    On data_synth's area capture (rendered on a 0.1% grid, stating a 0.5% one) at 64²: the stated grid's
    estimated bias is above 0.25 standard errors; with z = 0.25 the fit ends on a finer grid and says that
    its bias is below 0.25. Without the option nothing is checked."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    common = pytest.importorskip("benchmarks.common", reason="benchmarks/ is part of the repository")
    from lightfit.fitting import area_grid_bias, with_area_grid

    capture = common.build_capture("area", 64)
    plain = common.full_fit(capture, lf.FitOptions())
    assert plain.success and not any("area light grid" in words for words in plain.held)
    effects = common.effects_for(capture)
    problem = common.build(capture, effects)
    stated = plain.rig.lights[0].samples_per_side
    finer = with_area_grid(plain.rig, 2.0)
    before = float(area_grid_bias(problem, common.free_for(effects), plain.rig, finer, plain.material))
    assert before > 0.25, before
    refined = common.full_fit(capture, lf.FitOptions(area_grid_bias=0.25))
    assert refined.success and refined.rig.lights[0].samples_per_side > stated
    words = [w for w in refined.held if w.startswith("area light grid")]
    assert len(words) == 1 and "moves no fitted parameter by more than" in words[0], refined.held
    assert float(words[0].split("more than ")[1].split(" ")[0]) <= 0.25
