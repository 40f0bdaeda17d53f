"""The fitting problem: foreground pixels of every view, rasterized once, with observations and weights.

Geometry and cameras are known, so each view is rasterized once and compacted to the pixels that carry
information (foreground, inside the user's mask, not saturated); every solver iteration only re-shades that
``(P,)`` array.

**Residual model.** Photos are compared in the sensor's *linear* domain: 8/16-bit sRGB values are decoded with
the sRGB curve, so the model is ``exposure * radiance`` and the noise model's shot and read noise add there
directly. With a known `NoiseModel`, each channel is whitened by its standard deviation
``sqrt(gain * x + read_sigma^2 + step^2 / 12 * (d linear / d code)^2)``: quantization noise is uniform on the
encoded value and is carried to the linear domain through the decoding curve's slope. Without one, all
residuals weigh 1 and the covariance is scaled by the reduced chi-square (as lmfit does). Pixels with any
channel at the top code are dropped: a clipped value says only "at least this bright".

**Clipping in the mean.** The camera clips its noisy reading at 0, and the pixels kept are those whose reading
stayed below the top. With a noise model the residual therefore compares the photo with the mean of such a
reading, `lightfit.numerics.clipped_normal_mean` of the model at the pixel's noise standard deviation, not
with the model itself: in dark regions (a dim photo, a black background under a strong light) the clipped noise
averages ``0.4 sigma`` above zero, and next to saturated regions the kept readings average below full scale;
compared with the raw model both biased intensities by 2 to 4 standard errors. More than 5 standard deviations
from 0 and from full scale the two agree to float precision.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from lightfit.effects import Effects
from lightfit.numerics import clipped_normal_mean
from lightfit.raster import GBuffer, concatenate_gbuffers, rasterize
from lightfit.scene import Camera, InvalidSceneError, LightRig, Material, Mesh
from lightfit.sensor import NoiseModel, Sensor, srgb_to_linear_np
from lightfit.shading import shade

ROBUST_LOSSES = ("huber", "cauchy")


@dataclasses.dataclass(frozen=True)
class Observation:
    """One photo and its camera, as the fit consumes it.

    Attributes:
        camera: the view's camera.
        pixels: ``(H, W, 3)`` stored values in ``[0, 1]`` (sRGB-encoded when the sensor is sRGB).
        mask: ``(H, W)`` bool, True where the pixel may be used, or ``None`` for all.
        saturated: ``(H, W)`` bool, True where any channel reached the top code, or ``None`` to derive it
            from ``pixels >= 1``.
        name: label for reports.
    """

    camera: Camera
    pixels: np.ndarray
    mask: np.ndarray | None = None
    saturated: np.ndarray | None = None
    name: str = "view"


class Problem(eqx.Module):
    """Everything the residual needs; arrays are leaves, the structure is static.

    Attributes:
        gbuffer: compacted G-buffer of all views, ``(P,)``.
        observed: ``(P, 3)`` observed linear sensor values.
        weights: ``(P, 3)`` inverse standard deviations (1 without a noise model).
        exposure: ``()`` sensor exposure.
        material: the known material (free parts are overridden by the parameterization).
        length_scale: ``()`` scene radius: the unit of position parameters.
        view_index: ``(P,)`` which view each pixel came from.
        effects: the terms to trace (static).
        noise_known: whether ``weights`` came from a noise model (static).
    """

    gbuffer: GBuffer
    observed: Float[Array, "P 3"]
    weights: Float[Array, "P 3"]
    exposure: Float[Array, ""]
    material: Material
    length_scale: Float[Array, ""]
    view_index: Int[Array, " P"]
    effects: Effects = eqx.field(static=True)
    noise_known: bool = eqx.field(static=True, default=False)

    @property
    def num_pixels(self) -> int:
        return int(self.observed.shape[0])

    @property
    def num_data(self) -> int:
        """Number of scalar residuals (3 per pixel)."""
        return 3 * self.num_pixels

    def with_weights(self, weights: Float[Array, "P 3"]) -> Problem:
        return eqx.tree_at(lambda p: p.weights, self, weights)

    def with_observed(self, observed: Float[Array, "P 3"]) -> Problem:
        """The same pixels with other observations (e.g. another noise draw)."""
        return eqx.tree_at(lambda p: p.observed, self, observed)


@dataclasses.dataclass(frozen=True)
class PixelLayout:
    """Where the problem's pixels sit in the views' images (host data, for reports and plots)."""

    heights: tuple[int, ...]
    widths: tuple[int, ...]
    pixel_index: tuple[np.ndarray, ...]  # flat indices into H * W, per view
    names: tuple[str, ...]


def scene_radius(mesh: Mesh) -> float:
    """Radius of the mesh's bounding sphere about its bounding-box center (host)."""
    vertices = np.asarray(mesh.vertices)
    center = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    return float(np.max(np.linalg.norm(vertices - center, axis=1)))


def to_linear(pixels: np.ndarray, sensor: Sensor) -> np.ndarray:
    """Stored pixel values to linear sensor values (host)."""
    return srgb_to_linear_np(pixels) if sensor.srgb else np.asarray(pixels, dtype=np.float64)


def build_problem(mesh: Mesh, material: Material, observations: list[Observation], effects: Effects,
                  sensor: Sensor, noise: NoiseModel | None = None, *, pixel_fraction: float = 1.0,
                  seed: int = 0) -> tuple[Problem, PixelLayout]:
    """Rasterize every view once and gather the usable pixels into one `Problem`.

    Args:
        pixel_fraction: keep this fraction of usable pixels (a random subset, fixed by ``seed``): a knob that
            trades accuracy for time.

    Raises:
        InvalidSceneError: a photo of the wrong shape, or no usable pixel in any view.
    """
    if not 0 < pixel_fraction <= 1:
        raise InvalidSceneError(f"fit: pixel_fraction must be in (0, 1], got {pixel_fraction}")
    rng = np.random.default_rng(seed)
    gbuffers, observed, view_index, indices = [], [], [], []
    for number, view in enumerate(observations):
        camera = view.camera
        expected = (camera.height, camera.width, 3)
        if view.pixels.shape != expected:
            raise InvalidSceneError(f"{view.name}: photo has shape {view.pixels.shape}, the camera expects {expected}")
        gbuffer = rasterize(mesh, camera)
        usable = np.array(gbuffer.mask)
        if view.mask is not None:
            usable &= np.asarray(view.mask, dtype=bool)
        saturated = view.saturated if view.saturated is not None else np.any(view.pixels >= 1.0, axis=-1)
        usable &= ~np.asarray(saturated, dtype=bool)
        index = np.flatnonzero(usable)
        if pixel_fraction < 1:
            keep = max(1, int(round(pixel_fraction * len(index))))
            index = np.sort(rng.choice(index, size=keep, replace=False)) if len(index) else index
        compact, index = gbuffer.compact(index)
        values = to_linear(view.pixels, sensor).reshape(-1, 3)[index]
        if not np.all(np.isfinite(values)):
            raise InvalidSceneError(f"{view.name}: {int(np.sum(~np.isfinite(values).all(axis=1)))} foreground "
                                    "pixels are NaN or infinite")
        gbuffers.append(compact)
        observed.append(values)
        view_index.append(np.full(len(index), number))
        indices.append(index)
    total = sum(len(index) for index in indices)
    if total == 0:
        raise InvalidSceneError("fit: no usable pixel in any view (object not visible, masked out or saturated)")
    dtype = mesh.vertices.dtype
    observed_all = np.concatenate(observed)
    if noise is not None:
        weights = 1.0 / np.sqrt(np.asarray(noise.linear_variance(jnp.asarray(observed_all, dtype))))
    else:
        weights = np.ones_like(observed_all)
    problem = Problem(
        gbuffer=concatenate_gbuffers(gbuffers),
        observed=jnp.asarray(observed_all, dtype),
        weights=jnp.asarray(weights, dtype),
        exposure=jnp.asarray(sensor.exposure, dtype),
        material=material,
        length_scale=jnp.asarray(scene_radius(mesh), dtype),
        view_index=jnp.asarray(np.concatenate(view_index), jnp.int32),
        effects=effects,
        noise_known=noise is not None,
    )
    layout = PixelLayout(tuple(v.camera.height for v in observations), tuple(v.camera.width for v in observations),
                         tuple(indices), tuple(v.name for v in observations))
    return problem, layout


def _robust_factor(r: jnp.ndarray, loss: str, scale: float) -> jnp.ndarray:
    """``sqrt(2 rho(r)) / |r|`` so that ``factor * r`` has the loss ``rho`` as its square (smooth at 0)."""
    z = jnp.abs(r) / scale
    if loss == "huber":
        safe = jnp.maximum(z, 1.0)
        return jnp.where(z <= 1.0, 1.0, jnp.sqrt((2.0 * safe - 1.0) / (safe * safe)))
    small = z < 1e-3
    safe = jnp.where(small, 1.0, z)
    return jnp.where(small, 1.0, jnp.sqrt(jnp.log1p(safe * safe)) / safe)


def model_values(problem: Problem, rig: LightRig, material: Material) -> jnp.ndarray:
    """Predicted linear sensor values ``(P, 3)`` (before clipping: clipped pixels are not in the problem)."""
    return problem.exposure * shade(problem.gbuffer, rig, material, problem.effects)


def residuals(theta: jnp.ndarray, args) -> jnp.ndarray:
    """Whitened (and optionally robustified) residuals ``(3 P,)`` at ``theta``; ``args = (problem, param,
    robust, robust_scale)``."""
    problem, param, robust, robust_scale = args
    rig, material = param.unpack(theta)
    predicted = model_values(problem, rig, material)
    if problem.noise_known:  # the mean of a reading clipped at 0 and kept below the top (module docstring)
        predicted = clipped_normal_mean(predicted, 1.0 / problem.weights)
    r = problem.weights * (predicted - problem.observed)
    if robust is not None:
        r = r * _robust_factor(r, robust, robust_scale)
    return r.reshape(-1)
