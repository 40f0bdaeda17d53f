"""Sensor model: linear radiance to the pixel values a camera records.

``pixel = encode(clip(exposure * radiance, 0, 1))`` where ``encode`` is the sRGB transfer curve or the
identity. Noise (shot, read, quantization) is not part of the forward model; `data_synth` adds it after this
step, and the fit excludes pixels that clipped.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from lightfit.numerics import clamp01, safe_pow

_SRGB_LINEAR_KNEE = 0.0031308  # linear value where the sRGB curve switches from linear to the power law
_SRGB_ENCODED_KNEE = 0.04045  # the same point on the encoded side


def linear_to_srgb(x: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """IEC 61966-2-1 sRGB encoding of linear values in ``[0, 1]`` (differentiable, finite gradient at 0)."""
    x = jnp.asarray(x)
    power = 1.055 * safe_pow(jnp.maximum(x, _SRGB_LINEAR_KNEE), 1.0 / 2.4) - 0.055
    return jnp.where(x <= _SRGB_LINEAR_KNEE, 12.92 * x, power)


def srgb_to_linear(x: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """Inverse of `linear_to_srgb` for encoded values in ``[0, 1]``."""
    x = jnp.asarray(x)
    power = safe_pow((jnp.maximum(x, _SRGB_ENCODED_KNEE) + 0.055) / 1.055, 2.4)
    return jnp.where(x <= _SRGB_ENCODED_KNEE, x / 12.92, power)


def linear_to_srgb_np(x: np.ndarray) -> np.ndarray:
    """Host (NumPy) version of `linear_to_srgb`, for file I/O."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= _SRGB_LINEAR_KNEE, 12.92 * x,
                    1.055 * np.maximum(x, _SRGB_LINEAR_KNEE) ** (1 / 2.4) - 0.055)


def srgb_to_linear_np(x: np.ndarray) -> np.ndarray:
    """Host (NumPy) version of `srgb_to_linear`, for file I/O."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= _SRGB_ENCODED_KNEE, x / 12.92,
                    ((np.maximum(x, _SRGB_ENCODED_KNEE) + 0.055) / 1.055) ** 2.4)


class Sensor(eqx.Module):
    """Exposure, clipping and optional sRGB encoding.

    Attributes:
        exposure: ``()`` scale from scene radiance to the sensor's linear ``[0, 1]`` range.
        srgb: encode with the sRGB curve (static); otherwise values stay linear.
    """

    exposure: Float[Array, ""] = eqx.field(converter=lambda x: jnp.asarray(x, dtype=jnp.result_type(float)),
                                           default=1.0)
    srgb: bool = eqx.field(static=True, default=False)

    def __call__(self, radiance: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        with jax.named_scope("sensor"):
            linear = clamp01(self.exposure * radiance)
            return linear_to_srgb(linear) if self.srgb else linear

    def linear(self, radiance: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        """Exposed radiance before clipping and encoding (what saturation is judged on)."""
        return self.exposure * radiance


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Camera noise, in units of the sensor's linear ``[0, 1]`` range (after exposure), applied in this order:
    Poisson shot noise, Gaussian read noise, clipping, encoding (sRGB or linear), quantization to
    ``bit_depth``.

    Attributes:
        gain: shot-noise gain; a linear value ``x`` is ``Poisson(x / gain) * gain`` (``1 / gain`` electrons at
            full scale), so its variance is ``gain * x``. 0 disables shot noise.
        read_sigma: standard deviation of the Gaussian read noise. 0 disables it.
        bit_depth: 8 or 16 for integer files; 32 means float files (no quantization).
        srgb: quantization happens on sRGB-encoded values (else on linear values).
    """

    gain: float = 0.0
    read_sigma: float = 0.0
    bit_depth: int = 8
    srgb: bool = True

    def __post_init__(self):
        if self.gain < 0 or self.read_sigma < 0:
            raise ValueError(f"noise: gain and read_sigma must be >= 0, got {self.gain}, {self.read_sigma}")
        if self.bit_depth not in (8, 16, 32):
            raise ValueError(f"noise: bit_depth must be 8, 16 or 32, got {self.bit_depth}")

    @property
    def quantization_step(self) -> float:
        """One code step in encoded units (0 for float files)."""
        return 0.0 if self.bit_depth == 32 else 1.0 / (2 ** self.bit_depth - 1)

    def linear_variance(self, linear: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
        """Variance of a recorded pixel, expressed in linear units, given its noiseless linear value.

        Shot and read noise add in the linear domain; uniform quantization noise (``step^2 / 12``) happens on
        the encoded value and maps back through the slope of the sRGB decoding curve.
        """
        return self.variance_of(linear, self.gain, self.read_sigma, self.quantization_step, self.srgb, jnp)

    def linear_variance_np(self, linear: np.ndarray) -> np.ndarray:
        """Host (NumPy, float64) version of `linear_variance`."""
        return self.variance_of(np.asarray(linear, np.float64), self.gain, self.read_sigma,
                                self.quantization_step, self.srgb, np)

    @staticmethod
    def variance_of(linear, gain, read_sigma, quantization_step, srgb, xp=jnp):
        """`linear_variance` with the calibration as values (arrays under ``jit``: one compiled fit serves
        captures with different noise levels and encodings); ``srgb`` a bool or a bool array (then both
        slopes are evaluated and one selected); ``xp`` is ``jax.numpy`` or ``numpy``."""
        linear = xp.clip(linear, 0.0, 1.0)
        variance = gain * linear + read_sigma ** 2
        known = isinstance(srgb, (bool, np.bool_))  # a Python/NumPy bool, not a (traced) array
        if known and not srgb:
            slope = 1.0
        else:
            slope = srgb_decode_slope(linear_to_srgb_np(linear) if xp is np else linear_to_srgb(linear), xp)
            if not known:
                slope = xp.where(srgb, slope, 1.0)
        return variance + (quantization_step ** 2 / 12.0) * slope ** 2


def srgb_decode_slope(encoded, xp=jnp):
    """``d srgb_to_linear / d encoded`` at ``encoded`` in ``[0, 1]`` (``xp``: ``jax.numpy`` or ``numpy``)."""
    power = (2.4 / 1.055) * ((xp.maximum(encoded, _SRGB_ENCODED_KNEE) + 0.055) / 1.055) ** 1.4
    return xp.where(encoded <= _SRGB_ENCODED_KNEE, 1.0 / 12.92, power)
