"""Camera noise, sampled in the order a camera applies it; parameters are a `lightfit.NoiseModel`.

``stored = quantize(encode(clip(read(shot(x)), 0, 1)))`` for the clean exposed linear value ``x``, which the
renderer (``lightfit.render`` with ``Sensor(exposure, srgb=False)``) has already clipped at full scale (the
sensor's full well):

1. shot noise: ``Poisson(x / gain) * gain`` (variance ``gain * x``; skipped when ``gain == 0``);
2. read noise: ``+ Normal(0, read_sigma)``;
3. saturation: clip to ``[0, 1]`` (the ADC range);
4. encoding: sRGB when ``noise.srgb``, else linear;
5. quantization: round to ``bit_depth`` bits (8 or 16); 32 means float32, no quantization.

Everything draws from the given ``numpy.random.Generator`` in a fixed order, so a seed reproduces the image
bit for bit. `lightfit.NoiseModel.linear_variance` is the matching variance model used for fit weights.
"""

from __future__ import annotations

import numpy as np

from lightfit.sensor import NoiseModel, linear_to_srgb_np, srgb_to_linear_np

#: ``data-synth make --noise LEVEL`` sets ``read_sigma = LEVEL`` and ``gain = SHOT_GAIN_FACTOR * LEVEL**2``:
#: shot noise equals read noise at 10% of full scale and is sqrt(10) ~ 3.2 times it at full scale.
SHOT_GAIN_FACTOR = 10.0


def noise_model(level: float, *, bit_depth: int = 8, srgb: bool = True) -> NoiseModel:
    """The noise model of ``--noise LEVEL``: read sigma as a fraction of full scale (`SHOT_GAIN_FACTOR`)."""
    if not (level >= 0 and np.isfinite(level)):
        raise ValueError(f"noise level must be a finite number >= 0, got {level}")
    return NoiseModel(gain=SHOT_GAIN_FACTOR * level ** 2, read_sigma=float(level), bit_depth=bit_depth,
                      srgb=srgb)


def add_sensor_noise(linear: np.ndarray, noise: NoiseModel, rng: np.random.Generator) -> np.ndarray:
    """Shot and read noise on exposed linear values, then clipping to ``[0, 1]``: float64 linear values."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, None)
    if noise.gain > 0:
        x = rng.poisson(x / noise.gain).astype(np.float64) * noise.gain
    if noise.read_sigma > 0:
        x = x + rng.normal(0.0, noise.read_sigma, size=x.shape)
    return np.clip(x, 0.0, 1.0)


def encode(linear: np.ndarray, noise: NoiseModel) -> np.ndarray:
    """Clipped linear values to stored values: sRGB-encode (when ``noise.srgb``), then quantize to ``uint8`` /
    ``uint16`` codes, or cast to float32 for ``bit_depth == 32``."""
    encoded = linear_to_srgb_np(linear) if noise.srgb else np.asarray(linear, dtype=np.float64)
    if noise.bit_depth == 32:
        return encoded.astype(np.float32)
    top = 2 ** noise.bit_depth - 1
    codes = np.rint(np.clip(encoded, 0.0, 1.0) * top)
    return codes.astype(np.uint8 if noise.bit_depth == 8 else np.uint16)


def apply_noise(linear: np.ndarray, noise: NoiseModel, rng: np.random.Generator) -> np.ndarray:
    """What the camera stores for clean exposed linear values ``linear``: `add_sensor_noise` then `encode`."""
    return encode(add_sensor_noise(linear, noise, rng), noise)


def decode(stored: np.ndarray, noise: NoiseModel) -> np.ndarray:
    """Stored values back to linear (float64): the inverse of `encode` up to quantization."""
    stored = np.asarray(stored)
    values = stored.astype(np.float64)
    if noise.bit_depth != 32:
        values = values / (2 ** noise.bit_depth - 1)
    return srgb_to_linear_np(values) if noise.srgb else values
