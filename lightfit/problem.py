"""The fitting problem: foreground pixels of every view, rasterized once, with observations and weights.

**Static shapes.** The pixel axis is padded to a bucket (`pixel_bucket`: 1024 pixels, then four steps per
octave, so at most ~19% padding) with rows whose ``valid`` is False and whose weight is zero: captures with
other pixel counts in the same bucket reuse every compiled program of the fit. For per-pixel shading the
per-vertex surface is not carried (one dummy vertex), so meshes of any size share them too.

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
with the model itself: in dark regions (a dim photo, a black background under a strong light) the clipped
noise averages ``0.4 sigma`` above zero, and next to saturated regions the kept readings average below full
scale; compared with the raw model both biased intensities by 2 to 4 standard errors. More than 5 standard
deviations from 0 and from full scale the two agree to float precision.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from lightfit.compiler import jit
from lightfit.effects import Effects
from lightfit.numerics import clipped_normal_mean, clipped_normal_mean_and_slope, safe_divide
from lightfit.raster import GBuffer, rasterize, silhouette_band_of
from lightfit.scene import AmbientLight, Camera, InvalidSceneError, LightRig, Material, Mesh
from lightfit.sensor import NoiseModel, Sensor, srgb_to_linear
from lightfit.shading import environment_basis, shade, shade_ambient, shade_light

# The smallest pixel bucket; above it, four buckets per octave (1, 1.25, 1.5, 1.75 times a power of two).
MIN_PIXEL_BUCKET = 1024


def pixel_bucket(num_pixels: int) -> int:
    """The padded pixel count for ``num_pixels``: >= 1024, at most ~19% more than ``num_pixels``, one of a
    few sizes per octave, so that captures of similar size compile once."""
    if num_pixels <= MIN_PIXEL_BUCKET:
        return MIN_PIXEL_BUCKET
    octave = 2 ** int(math.floor(math.log2(num_pixels)))
    step = octave // 4
    return int(-(-num_pixels // step) * step)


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
        gbuffer: compacted G-buffer of all views, ``(P,)`` (``P`` = the pixel bucket).
        observed: ``(P, 3)`` observed linear sensor values (0 on padding rows).
        weights: ``(P, 3)`` inverse standard deviations (1 without a noise model, 0 on padding rows).
        valid: ``(P,)`` True for real pixels, False for padding rows.
        exposure: ``()`` sensor exposure.
        material: the known material (free parts are overridden by the parameterization).
        length_scale: ``()`` scene radius: the unit of position parameters.
        center: ``(3,)`` the object's bounding-box center, world space (where candidate lights are placed
            around and distances are measured from).
        view_index: ``(P,)`` which view each pixel came from (-1 on padding rows).
        effects: the terms to trace (static).
        noise_known: whether ``weights`` came from a noise model (static).
    """

    gbuffer: GBuffer
    observed: Float[Array, "P 3"]
    weights: Float[Array, "P 3"]
    valid: Bool[Array, " P"]
    exposure: Float[Array, ""]
    material: Material
    length_scale: Float[Array, ""]
    center: Float[Array, "3"]
    view_index: Int[Array, " P"]
    effects: Effects = eqx.field(static=True)
    noise_known: bool = eqx.field(static=True, default=False)

    @property
    def num_pixels(self) -> int:
        """Rows of the pixel axis, padding included (the bucket)."""
        return int(self.observed.shape[0])

    @property
    def num_used(self) -> int:
        """Real (not padding) pixels."""
        return int(np.count_nonzero(np.asarray(self.valid)))

    @property
    def num_data(self) -> int:
        """Number of scalar residuals that count (3 per real pixel)."""
        return 3 * self.num_used

    def with_weights(self, weights: Float[Array, "P 3"]) -> Problem:
        return eqx.tree_at(lambda p: p.weights, self, weights)

    def with_observed(self, observed: Float[Array, "P 3"]) -> Problem:
        """The same pixels with other observations (e.g. another noise draw)."""
        return eqx.tree_at(lambda p: p.observed, self, observed)


@dataclasses.dataclass(frozen=True)
class PixelLayout:
    """Where the problem's pixels sit in the views' images (for reports and plots): view ``v``'s pixels are
    rows ``offsets[v] : offsets[v] + counts[v]`` of the problem, at flat indices ``pixel_index[v]`` into its
    ``H * W`` (read from the device when first asked for)."""

    heights: tuple[int, ...]
    widths: tuple[int, ...]
    counts: tuple[int, ...]
    names: tuple[str, ...]
    rows: Int[Array, " P"]  # per problem row, its flat index into the images laid end to end

    @property
    def offsets(self) -> tuple[int, ...]:
        return tuple(int(x) for x in np.cumsum([0, *self.counts])[:-1])

    @functools.cached_property
    def pixel_index(self) -> tuple[np.ndarray, ...]:
        """Per view, the flat indices into its ``H * W`` of its rows (host, int64)."""
        rows = np.asarray(self.rows, np.int64)
        starts = np.cumsum([0] + [h * w for h, w in zip(self.heights, self.widths, strict=True)])
        return tuple(rows[o:o + c] - start for o, c, start in zip(self.offsets, self.counts, starts,
                                                                   strict=False))


def scene_bounds(mesh: Mesh) -> tuple[np.ndarray, float]:
    """The mesh's bounding-box center ``(3,)`` and the radius of its bounding sphere about it (host)."""
    vertices = np.asarray(mesh.vertices)
    center = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    return center, float(np.max(np.linalg.norm(vertices - center, axis=1)))


def scene_radius(mesh: Mesh) -> float:
    """Radius of the mesh's bounding sphere about its bounding-box center (host)."""
    return scene_bounds(mesh)[1]


@jit(static_argnames=("keep_vertices",))
def _compact_views(gbuffers: tuple[GBuffer, ...], index: Int[Array, " P"], *, keep_vertices: bool) -> GBuffer:
    """The rows ``index`` (flat pixel indices into the views' images laid end to end) of all views' G-buffers
    as one ``(P,)`` G-buffer. One compiled gather per (view shapes, bucket): no eager ops per pixel count."""
    offsets = np.cumsum([0] + [g.vertex_surface.position.shape[0] for g in gbuffers])[:-1]
    per_pixel = []
    for gbuffer, offset in zip(gbuffers, offsets, strict=True):
        shifted = eqx.tree_at(lambda g: g.vertex_ids, gbuffer, gbuffer.vertex_ids + int(offset))
        per_pixel.append(jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]),
                                                shifted.per_pixel()))
    flat = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0)[index], *per_pixel)
    mask, depth, triangle_id, barycentrics, vertex_ids, front_facing, surface = flat
    if keep_vertices:
        vertex_surface = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0),
                                                *[g.vertex_surface for g in gbuffers])
    else:  # per-pixel shading never reads it: one dummy vertex keeps the shapes mesh-independent
        vertex_ids = jnp.zeros_like(vertex_ids)
        vertex_surface = jax.tree_util.tree_map(lambda x: jnp.zeros((1,) + x.shape[1:], x.dtype),
                                                gbuffers[0].vertex_surface)
    return GBuffer(mask, depth, triangle_id, barycentrics, vertex_ids, front_facing, surface, vertex_surface)


def pixel_bounds(position: Float[Array, "P 3"], valid: Bool[Array, " P"]) -> tuple[Array, Array]:
    """`scene_bounds` of the points ``position`` where ``valid`` (geometry without a mesh, e.g. a normal map:
    the pixels the fit uses): their bounding-box center ``(3,)`` and bounding-sphere radius ``()``, 1 when all
    points coincide (an orthographic normal map without depth). Device code."""
    low = jnp.min(jnp.where(valid[:, None], position, jnp.inf), axis=0)
    high = jnp.max(jnp.where(valid[:, None], position, -jnp.inf), axis=0)
    center = 0.5 * (low + high)
    radius = jnp.max(jnp.where(valid, jnp.linalg.norm(position - center, axis=-1), 0.0))
    return center, jnp.where(radius > 0, radius, 1.0)


def build_problem(mesh: Mesh | None, material: Material, observations: list[Observation], effects: Effects,
                  sensor: Sensor, noise: NoiseModel | None = None, *, pixel_fraction: float = 1.0,
                  seed: int = 0, gbuffers: list[GBuffer] | None = None, edge_band: int = 0
                  ) -> tuple[Problem, PixelLayout]:
    """Rasterize every view once and gather the usable pixels into one `Problem`, padded to its bucket.

    The per-pixel work is device code: per view, one program finds the usable pixels and counts them (the
    counts are the one thing the host reads back: they choose the bucket), then one program per (view shapes,
    bucket) gathers the pixels, decodes them to linear values and weighs them.

    Args:
        mesh: the object, or ``None`` when ``gbuffers`` are given.
        pixel_fraction: keep each usable pixel with this probability (a random subset, fixed by ``seed``): a
            knob that trades accuracy for time.
        gbuffers: per observation, its ``(H, W)`` G-buffer (e.g. `lightfit.raster.gbuffer_from_normal_map`)
            instead of rasterizing ``mesh``.
        edge_band: leave out foreground pixels within this many pixels of the silhouette
            (`lightfit.raster.silhouette_band`): their photo mixes object and background.

    Raises:
        InvalidSceneError: a photo of the wrong shape, non-finite values on usable pixels, or no usable pixel
            in any view.
    """
    if not 0 < pixel_fraction <= 1:
        raise InvalidSceneError(f"fit: pixel_fraction must be in (0, 1], got {pixel_fraction}")
    if (mesh is None) == (gbuffers is None):
        raise InvalidSceneError("fit: give the geometry as a mesh or as per-view G-buffers (one of the two)")
    if gbuffers is not None and len(gbuffers) != len(observations):
        raise InvalidSceneError(f"fit: {len(gbuffers)} G-buffers for {len(observations)} observations")
    if gbuffers is not None and effects.shading != "pixel":
        raise InvalidSceneError("fit: geometry without a mesh (a normal map) is shaded per pixel only")
    dtype = mesh.vertices.dtype if mesh is not None else gbuffers[0].surface.position.dtype
    # the subset's keys only where a subset is drawn (an eager split cost 0.25 ms of a 64² build's 5 ms)
    keys = jax.random.split(jax.random.PRNGKey(seed), max(len(observations), 1)) if pixel_fraction < 1 \
        else None
    given = gbuffers
    gbuffers, photos, usables, counts = [], [], [], []
    for number, view in enumerate(observations):
        camera = view.camera
        expected = (camera.height, camera.width, 3)
        if np.shape(view.pixels) != expected:
            raise InvalidSceneError(f"{view.name}: photo has shape {np.shape(view.pixels)}, "
                                    f"the camera expects {expected}")
        gbuffer = rasterize(mesh, camera) if given is None else given[number]
        if gbuffer.shape != (camera.height, camera.width):
            raise InvalidSceneError(f"{view.name}: G-buffer has shape {gbuffer.shape}, the camera expects "
                                    f"{(camera.height, camera.width)}")
        photo = jnp.asarray(view.pixels, dtype)
        usable, count = _usable_pixels(
            gbuffer.mask, photo, None if view.mask is None else jnp.asarray(view.mask, bool),
            None if view.saturated is None else jnp.asarray(view.saturated, bool),
            None if pixel_fraction == 1 else (keys[number], jnp.asarray(pixel_fraction, dtype)),
            edge_band=edge_band)
        gbuffers.append(gbuffer)
        photos.append(photo)
        usables.append(usable)
        counts.append(count)
    counts = np.asarray(jax.device_get(counts)).reshape(-1, 2)  # (views, (usable, non-finite among them))
    for view, (_, bad) in zip(observations, counts, strict=True):
        if bad:
            raise InvalidSceneError(f"{view.name}: {int(bad)} foreground pixels are NaN or infinite")
    total = int(counts[:, 0].sum())
    if total == 0:
        raise InvalidSceneError("fit: no usable pixel in any view (object not visible, masked out or "
                                "saturated)")
    size = pixel_bucket(total)
    variance = None if noise is None else jnp.asarray([noise.gain, noise.read_sigma, noise.quantization_step],
                                                      dtype)
    gbuffer, observed, weights, valid, view_index, index, bounds = _gather_pixels(
        tuple(gbuffers), tuple(photos), tuple(usables), jnp.asarray(total), variance, size=size,
        srgb=sensor.srgb, noise_srgb=noise is not None and noise.srgb,
        keep_vertices=effects.shading == "vertex")
    center, radius = scene_bounds(mesh) if mesh is not None else bounds
    problem = Problem(
        gbuffer=gbuffer,
        observed=observed,
        weights=weights,
        valid=valid,
        exposure=jnp.asarray(sensor.exposure, dtype),
        material=material,
        length_scale=jnp.asarray(radius, dtype),
        center=jnp.asarray(center, dtype),
        view_index=view_index,
        effects=effects,
        noise_known=noise is not None,
    )
    layout = PixelLayout(tuple(v.camera.height for v in observations),
                         tuple(v.camera.width for v in observations),
                         tuple(int(c) for c in counts[:, 0]), tuple(v.name for v in observations), index)
    return problem, layout


@jit(static_argnames=("edge_band",))
def _usable_pixels(mask: Bool[Array, "H W"], photo: Float[Array, "H W 3"],
                   view_mask: Bool[Array, "H W"] | None, saturated: Bool[Array, "H W"] | None, subset, *,
                   edge_band: int):
    """One view's usable pixels ``(H, W)``: covered, off the silhouette band, inside the user's mask, with no
    channel saturated (given, or stored at the top code) and, with ``subset = (key, fraction)``, drawn with
    probability ``fraction``; and ``(2,)`` int: how many, and how many of them hold a non-finite value."""
    usable = mask
    if edge_band > 0:
        usable = usable & ~silhouette_band_of(mask, edge_band)
    if view_mask is not None:
        usable = usable & view_mask
    usable = usable & ~(jnp.any(photo >= 1.0, axis=-1) if saturated is None else saturated)
    if subset is not None:
        key, fraction = subset
        usable = usable & (jax.random.uniform(key, usable.shape, photo.dtype) < fraction)
    finite = jnp.all(jnp.isfinite(photo), axis=-1)
    return usable, jnp.stack([jnp.sum(usable), jnp.sum(usable & ~finite)]).astype(jnp.int32)


@jit(static_argnames=("size", "srgb", "noise_srgb", "keep_vertices"))
def _gather_pixels(gbuffers: tuple[GBuffer, ...], photos: tuple, usables: tuple, total: Int[Array, ""],
                   variance: Float[Array, "3"] | None, *, size: int, srgb: bool, noise_srgb: bool,
                   keep_vertices: bool):
    """The usable pixels of all views (images laid end to end, raster order), padded to ``size`` rows: the
    compacted G-buffer, linear observed values, weights (``1 / sigma`` of the noise model given as ``(gain,
    read_sigma, quantization_step)``, else 1; 0 on padding), valid rows, view index (-1 on padding) and the
    flat pixel index of each row (0 on padding), and `pixel_bounds` of the rows (the unit and center of a
    fit without a mesh)."""
    index = jnp.nonzero(jnp.concatenate([u.reshape(-1) for u in usables]), size=size, fill_value=0)[0]
    index = index.astype(jnp.int32)
    valid = jnp.arange(size) < total
    stored = jnp.concatenate([p.reshape(-1, 3) for p in photos])[index]
    observed = jnp.where(valid[:, None], srgb_to_linear(stored) if srgb else stored, 0.0)
    if variance is None:
        weights = jnp.ones_like(observed)
    else:
        weights = jax.lax.rsqrt(NoiseModel.variance_of(observed, variance[0], variance[1], variance[2],
                                                       noise_srgb, jnp))
    weights = jnp.where(valid[:, None], weights, 0.0)
    ends = np.cumsum([u.size for u in usables])
    view_index = jnp.where(valid, jnp.searchsorted(jnp.asarray(ends), index, side="right"), -1)
    gbuffer = _compact_views(gbuffers, index, keep_vertices=keep_vertices)
    return gbuffer, observed, weights, valid, view_index.astype(jnp.int32), index, \
        pixel_bounds(gbuffer.surface.position, valid)


def _robust_factor(r: jnp.ndarray, loss: str, scale: float) -> jnp.ndarray:
    """``sqrt(2 rho(r)) / |r|`` so that ``factor * r`` has the loss ``rho`` as its square (smooth at 0)."""
    z = jnp.abs(r) / scale
    if loss == "huber":
        safe = jnp.maximum(z, 1.0)
        return jnp.where(z <= 1.0, 1.0, jnp.sqrt((2.0 * safe - 1.0) / (safe * safe)))
    small = z < 1e-3
    safe = jnp.where(small, 1.0, z)
    return jnp.where(small, 1.0, jnp.sqrt(jnp.log1p(safe * safe)) / safe)


def robust_weight(r: jnp.ndarray, loss: str, scale: float) -> jnp.ndarray:
    """The IRLS weight ``psi(r) / r`` of the robust loss at whitened residuals ``r`` (1 in the quadratic
    region): Huber ``min(1, scale / |r|)``, Cauchy ``1 / (1 + (r / scale)^2)``."""
    z = jnp.abs(r) / scale
    if loss == "huber":
        return jnp.where(z <= 1.0, 1.0, 1.0 / jnp.maximum(z, 1.0))
    return 1.0 / (1.0 + z * z)


def model_values(problem: Problem, rig: LightRig, material: Material) -> jnp.ndarray:
    """Predicted linear sensor values ``(P, 3)`` (before clipping: clipped pixels are not in the problem)."""
    return problem.exposure * shade(problem.gbuffer, rig, material, problem.effects)


def noise_std(problem: Problem) -> jnp.ndarray:
    """``(P, 3)`` noise standard deviation per residual (0 on padding rows, where nothing is noisy)."""
    return safe_divide(1.0, problem.weights)


def materialized(values, exposure):
    """``values`` (a pytree of arrays), computed once before their consumers.

    XLA's CPU fusion duplicates cheap producers into every consumer loop: the shading (per-pixel dot products
    read with a stride of 3) was recomputed inside each of the several loops of the clipped-reading mean
    (whitening 28672 pixels: 15-21 ms CPU, against 4 ms with the image computed once). A conditional is a
    boundary it does not fuse across, and XLA's CPU pipeline drops optimization barriers. The other branch
    (NaN) is taken only for a non-finite ``exposure``, where the image is NaN anyway. Under ``vmap`` with a
    batched ``exposure`` the conditional becomes a select (no boundary; same values).
    """
    return jax.lax.cond(jnp.isfinite(exposure), lambda v: v,
                        lambda v: jax.tree_util.tree_map(lambda x: jnp.full_like(x, jnp.nan), v), values)


def whitened(problem: Problem, predicted: jnp.ndarray, robust: str | None, robust_scale: float
             ) -> jnp.ndarray:
    """`whiten` as one flat ``(3 P,)`` array (pixel-major, RGB minor).

    Computed flat on purpose: XLA's CPU loops vectorize along an array's last axis, and with the last axis
    of 3 the erf-heavy clipped-reading mean ran ~5x slower (17 vs 3.4 ms CPU on 28672 pixels).
    """
    predicted = materialized(predicted, problem.exposure).reshape(-1)
    weights = problem.weights.reshape(-1)
    if problem.noise_known:  # the mean of a reading clipped at 0 and kept below the top (module docstring)
        predicted = clipped_normal_mean(predicted, safe_divide(1.0, weights))
    r = weights * (predicted - problem.observed.reshape(-1))
    if robust is not None:
        r = r * _robust_factor(r, robust, robust_scale)
    return r


def whiten(problem: Problem, predicted: jnp.ndarray, robust: str | None, robust_scale: float) -> jnp.ndarray:
    """Whitened (and optionally robustified) residuals ``(P, 3)`` of predicted linear values ``(P, 3)``."""
    return whitened(problem, predicted, robust, robust_scale).reshape(predicted.shape)


def residuals(theta: jnp.ndarray, args) -> jnp.ndarray:
    """Whitened (and optionally robustified) residuals ``(3 P,)`` at ``theta``; ``args = (problem, param,
    robust, robust_scale)``."""
    problem, param, robust, robust_scale = args
    rig, material = param.unpack(theta)
    return whitened(problem, model_values(problem, rig, material), robust, robust_scale)


def _diagonal_derivative(fn, x: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Value and elementwise derivative of an elementwise ``fn`` at ``x`` (one forward pass)."""
    return jax.jvp(fn, (x,), (jnp.ones_like(x),))


def _material_entries(free) -> tuple[int, ...]:
    """Entries of ``theta`` that belong to the material's free parts."""
    return tuple(i for block, where in free.block_slices().items() if block.startswith("material.")
                 for i in range(where.start, where.stop))


def _add_environment(theta, param, gbuffer, effects, model, jacobian):
    """The SH environment's image and Jacobian columns (`residuals_and_jacobian`): the image is
    ``sum_i B_i L_i`` with `environment_basis` images ``B`` (``(P, 3, n)``), so the coefficient columns are
    ``B`` times ``dL/dtheta`` (closed form), and forward mode runs only over the material's free entries."""
    rig, material = param.unpack(theta)
    order = effects.environment
    basis = environment_basis(gbuffer, material, effects, order)  # (P, 3, n)
    coefficients = rig.environment.coefficients  # (n, 3)
    model = model + jnp.einsum("pci,ic->pc", basis, coefficients)
    # L[i, c] = L0[i, c] + s * theta[start + 3 i + c] / column_scale[...] (`Parameterization.unpack`): each
    # coefficient column is one basis image in one channel (a scatter, not a dense (n, 3, p) contraction).
    n = coefficients.shape[0]
    start = param.free.block_slices()["environment.coefficients"].start
    for c in range(3):
        columns = start + 3 * np.arange(n) + c
        slope = param.environment_scale / param.column_scale[columns]  # (n,)
        jacobian = jacobian.at[:, c, columns].add(basis[:, c, :] * slope)
    entries = _material_entries(param.free)
    if entries:
        def image(t):
            mat = param.unpack(t)[1]
            return jnp.einsum("pci,ic->pc", environment_basis(gbuffer, mat, effects, order), coefficients)

        tangents = jnp.eye(theta.shape[0], dtype=theta.dtype)[np.asarray(entries)]
        image_jacobian = jax.vmap(lambda v: jax.jvp(image, (theta,), (v,))[1], out_axes=-1)(tangents)
        jacobian = jacobian.at[..., np.asarray(entries)].add(image_jacobian)
    return model, jacobian


def residuals_and_jacobian(theta: jnp.ndarray, problem: Problem, param, robust: str | None = None,
                           robust_scale: float = 3.0) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Whitened residuals ``(3 P,)`` and their Jacobian ``(3 P, p)`` at ``theta``, using the model's
    structure (`model_and_jacobian`, then `whitened_linearization`). Equals ``jax.jacfwd(residuals)``
    (tested)."""
    model, jacobian, _ = model_and_jacobian(theta, problem, param)
    return whitened_linearization(problem, model, jacobian, robust, robust_scale)


def model_and_jacobian(theta: jnp.ndarray, problem: Problem, param
                       ) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The exposed model image ``(P, 3)`` at ``theta`` (linear values before the sensor's clipping), its
    Jacobian ``(P, 3, p)``, and each light's own exposed image at its intensity ``(K, P, 3)`` (the image
    with light ``k`` switched off is the model minus row ``k``).

    The image is ``exposure * (sum_k I_k * c_k + Ia * a)``: ``c_k`` is light ``k``'s image at unit intensity
    (it depends on the light's geometry and the free material parts only), ``a = ka * albedo`` the ambient
    image. So the intensity and ambient columns are those images times ``dI/dtheta`` (closed form, no
    differentiation of the shader), and forward mode runs only over each light's own geometry and the
    material: ``sum_k (g_k + m)`` tangents through one light each, instead of ``p`` through every light.
    """
    free = param.free
    rig, material = param.unpack(theta)
    effects = problem.effects
    gbuffer = problem.gbuffer
    model = jnp.zeros_like(problem.observed)
    jacobian = jnp.zeros(problem.observed.shape + (free.size,), problem.observed.dtype)
    lit = []

    def intensity_of(index):
        def intensity(t):
            unpacked = param.unpack(t)[0]
            return unpacked.ambient.intensity if index is None else unpacked.lights[index].intensity
        return intensity

    for index, light in enumerate(rig.lights):
        dependencies = free.shading_dependencies(index)

        def unit_image(t, index=index):
            lights, mat = param.unpack(t)
            unit = eqx.tree_at(lambda li: li.intensity, lights.lights[index], jnp.ones(3, t.dtype))
            return shade_light(gbuffer, unit, mat, effects, index)

        if dependencies:
            tangents = jnp.eye(free.size, dtype=theta.dtype)[np.asarray(dependencies)]
            image, image_jacobian = jax.vmap(lambda v: jax.jvp(unit_image, (theta,), (v,)),
                                             out_axes=(None, -1))(tangents)
            jacobian = jacobian.at[..., np.asarray(dependencies)].add(light.intensity[:, None]
                                                                      * image_jacobian)
        else:
            image = unit_image(theta)
        intensity_jacobian = jax.jacfwd(intensity_of(index))(theta)  # (3, p)
        lit.append(light.intensity * image)
        model = model + lit[-1]
        jacobian = jacobian + image[..., None] * intensity_jacobian
    if effects.ambient:
        ambient_image = shade_ambient(gbuffer, AmbientLight(jnp.ones(3, theta.dtype)), material, effects)
        model = model + rig.ambient.intensity * ambient_image
        jacobian = jacobian + ambient_image[..., None] * jax.jacfwd(intensity_of(None))(theta)
    if effects.environment is not None:
        model, jacobian = _add_environment(theta, param, gbuffer, effects, model, jacobian)
    lights = jnp.stack(lit) if lit else jnp.zeros((0,) + model.shape, model.dtype)
    exposure = problem.exposure
    return exposure * model, exposure * jacobian, exposure * lights


def whitened_linearization(problem: Problem, model: jnp.ndarray, jacobian: jnp.ndarray,
                           robust: str | None, robust_scale: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Whitened (and optionally robustified) residuals ``(3 P,)`` and Jacobian ``(3 P, p)`` from the exposed
    model ``(P, 3)`` and its Jacobian ``(P, 3, p)`` (`model_and_jacobian`). The clipped-reading mean and the
    robust loss act per residual, so they scale rows."""
    # Flat rows from here (pixel-major, RGB minor): the per-residual work is erf-heavy, and XLA's CPU loops
    # vectorize along the last axis (see `whitened`).
    model, jacobian = materialized((model, jacobian), problem.exposure)
    model = model.reshape(-1)
    jacobian = jacobian.reshape(model.shape[0], -1)
    weights = problem.weights.reshape(-1)
    if problem.noise_known:
        model, slope = clipped_normal_mean_and_slope(model, safe_divide(1.0, weights))
        jacobian = slope[:, None] * jacobian
    r = weights * (model - problem.observed.reshape(-1))
    jacobian = weights[:, None] * jacobian
    if robust is not None:
        r, slope = _diagonal_derivative(lambda x: x * _robust_factor(x, robust, robust_scale), r)
        jacobian = slope[:, None] * jacobian
    # Materialize both: XLA otherwise fuses this (erf-heavy) producer into each consumer (column norms,
    # J^T J, the covariance's QR) and recomputes it per use; seen 20x slower on the CPU.
    return jax.lax.optimization_barrier((r, jacobian))
