"""`lightfit.geometry.angle_between_deg`: exact on a table of angles, tiny ones and float32 inputs too."""

from __future__ import annotations

import numpy as np
import pytest

from lightfit.geometry import angle_between_deg


def _tilted(axis, degrees: float) -> np.ndarray:
    """``axis`` (unit, float64) rotated by ``degrees`` toward a perpendicular direction."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    across = np.cross(axis, helper)
    across /= np.linalg.norm(across)
    return np.cos(np.radians(degrees)) * axis + np.sin(np.radians(degrees)) * across


AXIS = np.array([0.70223975, 0.5141469, 0.4924554])  # the bundled example's light direction


@pytest.mark.parametrize("degrees", [0.0, 1e-6, 1e-4, 0.002, 0.0285, 1.0, 45.0, 90.0, 135.0, 179.99, 180.0])
def test_known_angles_float64(degrees):
    """float64 unit vectors: the angle to 1e-9 deg (arccos of the dot is ~1e-6 deg off near 0 and 180)."""
    assert angle_between_deg(AXIS, _tilted(AXIS, degrees)) == pytest.approx(degrees, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("degrees", [0.002, 0.011, 0.0285, 0.5])
@pytest.mark.parametrize("scale", [1.0, 1.0 + 3e-7, 1.0 - 3e-7, 5.0])
def test_small_angles_of_float32_vectors_that_are_not_unit(degrees, scale):
    """A fitted float32 direction whose norm is off by up to 3e-7 (or 5x): the angle of the vectors as stored,
    to 0.1% of it. A plain ``arccos`` of the dot reads 0.0 deg or errors of ~0.02 deg here."""
    a = AXIS.astype(np.float32)
    b = (scale * _tilted(AXIS, degrees)).astype(np.float32)
    exact = np.degrees(np.arctan2(np.linalg.norm(np.cross(a.astype(np.float64), b.astype(np.float64))),
                                  a.astype(np.float64) @ b.astype(np.float64)))
    assert abs(exact - degrees) < 2e-5 * max(degrees, 1.0) + 1e-3 * degrees  # float32 storage moves it little
    assert angle_between_deg(a, b) == pytest.approx(exact, rel=1e-6)
    assert angle_between_deg(a, b) == pytest.approx(degrees, rel=1e-3)


def test_broadcasts_over_leading_axes():
    """``(N, 3)`` against ``(3,)`` and ``(2, N, 3)`` against ``(N, 3)``: one angle per row, shape kept."""
    angles = np.array([0.01, 3.0, 60.0, 120.0])
    rows = np.stack([_tilted(AXIS, d) for d in angles])
    out = angle_between_deg(rows, AXIS)
    assert out.shape == (4,) and out.dtype == np.float64
    np.testing.assert_allclose(out, angles, rtol=1e-9)
    both = angle_between_deg(np.stack([rows, rows]), rows)
    assert both.shape == (2, 4)
    np.testing.assert_allclose(both, 0.0, atol=1e-12)


def test_zero_vector_is_nan_and_bad_shape_raises():
    assert np.isnan(angle_between_deg([0.0, 0.0, 0.0], AXIS))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        angle_between_deg([1.0, 0.0], [0.0, 1.0])
