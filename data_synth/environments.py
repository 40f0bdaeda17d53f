"""Environment lighting for synthetic captures: SH environments (`lightfit.scene.SHLight`) from explicit
coefficients, from a lat-long HDR panorama projected onto SH, or from a procedural sky.

Projection (`from_latlong`): ``L_i = sum_pixels L(w_p) Y_i(w_p) dOmega_p`` over the panorama's pixel grid
(`lightfit.sh.project_latlong`), in the panorama's frame as `lightfit.sh` defines it (row 0 toward world
``+y``, the center column toward ``-z``); the SH truncation keeps the low frequencies, so the rendered
capture is lit by the order-``k`` part of the panorama (irradiance within ~1% on average for order 2, R&H
2001), which is exactly what a fit of that order can recover.

Strength: `scaled_environment` sets the mean irradiance over all normals, ``pi Y_00 L_00`` per channel (the
irradiance a constant ambient of the same band 0 gives), relative to a strength-1 light's irradiance.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lightfit import sh
from lightfit.scene import SHLight

_Y00 = 0.5 / np.sqrt(np.pi)


def sky_latlong(rng: np.random.Generator, *, height: int = 64, sun: Sequence[float] | None = None,
                sun_sharpness: float = 6.0) -> np.ndarray:
    """A procedural outdoor-like panorama ``(H, 2H, 3)`` linear: a blue sky brighter toward the zenith, a
    warm sun lobe ``exp(k (w . s - 1))`` toward ``sun`` (random above the horizon by default) and a dim
    brown ground below the horizon."""
    directions, _ = sh.latlong_directions(height, 2 * height)
    if sun is None:
        azimuth = rng.uniform(0, 2 * np.pi)
        elevation = rng.uniform(np.radians(20), np.radians(70))
        sun = (np.cos(elevation) * np.sin(azimuth), np.sin(elevation), -np.cos(elevation) * np.cos(azimuth))
    sun = np.asarray(sun, np.float64) / np.linalg.norm(sun)
    up = directions[..., 1]
    sky = (0.25 + 0.35 * np.clip(up, 0, None))[..., None] * np.array([0.45, 0.6, 1.0]) * (up >= 0)[..., None]
    ground = 0.12 * np.array([0.5, 0.4, 0.3]) * (up < 0)[..., None]
    lobe = np.exp(sun_sharpness * (directions @ sun - 1.0))[..., None] * np.array([1.0, 0.9, 0.75])
    return sky + ground + 1.5 * lobe


def from_latlong(image: np.ndarray, order: int = 2) -> SHLight:
    """The order-``order`` SH environment of a lat-long radiance panorama ``(H, W, 3)`` (module docstring)."""
    return SHLight(sh.project_latlong(image, order))


def from_coefficients(coefficients) -> SHLight:
    """An `SHLight` from ``(n, 3)`` coefficients (n = 1, 4 or 9) in `lightfit.sh`'s basis."""
    return SHLight(np.asarray(coefficients, np.float64))


def scaled_environment(environment: SHLight, strength: float) -> SHLight:
    """``environment`` scaled so that its mean irradiance (channel mean of ``pi Y00 L00``) is ``strength``."""
    mean = float(np.mean(np.asarray(environment.coefficients[0], np.float64))) * np.pi * _Y00
    if mean <= 0:
        raise ValueError("environment: its band 0 (mean radiance) must be positive to be scaled")
    return SHLight(np.asarray(environment.coefficients, np.float64) * (strength / mean))


def random_environment(rng: np.random.Generator, order: int = 2, *, strength: float = 0.5) -> SHLight:
    """A procedural sky (`sky_latlong`) projected to ``order`` and scaled to ``strength``."""
    return scaled_environment(from_latlong(sky_latlong(rng), order), strength)
