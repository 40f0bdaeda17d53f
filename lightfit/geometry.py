"""Host-side geometry helpers (NumPy, float64) for reports, tests and benchmarks; not for jitted code."""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike, Float


def angle_between_deg(a: Float[ArrayLike, "... 3"], b: Float[ArrayLike, "... 3"]) -> Float[np.ndarray, "..."]:
    """The angle in degrees, in ``[0, 180]``, between the 3-vectors ``a`` and ``b`` (broadcast over ``...``).

    Both are converted to float64 and normalized first, then the angle is ``atan2(|a x b|, a . b)``: accurate
    for every angle, the tiny ones included. ``arccos(a . b)`` is not: near 0 its result moves by
    ``sqrt(2 * dot error)``, so a float32 dot (or a vector whose norm is off by 1e-7) puts errors of about
    0.02 deg on angles of 0.01 deg, or clips them to 0. Inputs need not be unit vectors; a zero vector has no
    direction and gives NaN.

    Returns:
        a float64 array of shape ``broadcast(a.shape, b.shape)[:-1]`` (a NumPy scalar for two single vectors).
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape[-1:] != (3,) or b.shape[-1:] != (3,):
        raise ValueError(f"angle_between_deg: expected shapes (..., 3), got {a.shape} and {b.shape}")
    norm_a = np.linalg.norm(a, axis=-1, keepdims=True)
    norm_b = np.linalg.norm(b, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(norm_a > 0, a / norm_a, np.nan)
        b = np.where(norm_b > 0, b / norm_b, np.nan)
    sine = np.linalg.norm(np.cross(a, b), axis=-1)
    cosine = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(sine, cosine))[()]
