"""Real spherical harmonics up to order 2: the basis, the Phong-lobe convolution, lat-long images and ARCore.

**Basis and normalization.** The real, orthonormal SH basis (``integral over the sphere of Y_i Y_j =
delta_ij``) *without* the Condon-Shortley phase, indexed ``i = l (l + 1) + m``, evaluated at a unit direction
``(x, y, z)`` in **world space** (the library's frame: no axis is special)::

    i  (l, m)   Y_i                        i  (l, m)   Y_i
    0  (0,  0)  0.282095                   4  (2, -2)  1.092548 x y
    1  (1, -1)  0.488603 y                 5  (2, -1)  1.092548 y z
    2  (1,  0)  0.488603 z                 6  (2,  0)  0.315392 (3 z^2 - 1)
    3  (1,  1)  0.488603 x                 7  (2,  1)  1.092548 x z
                                           8  (2,  2)  0.546274 (x^2 - y^2)

An environment is the incoming *radiance* ``L(w) = sum_i L_i Y_i(w)`` per RGB channel, ``w`` the unit
direction from the surface *toward* where the light comes from (the library's light-direction convention). Its
coefficients are an array ``(num_coefficients, 3)``, ``num_coefficients = (order + 1)^2`` (1, 4 or 9).

**Convolution (Ramamoorthi & Hanrahan 2001).** A rotationally symmetric lobe ``h(w . a)`` convolves band by
band (Funk-Hecke): ``integral L(w) h(w . a) dw = sum_i h_l L_i Y_i(a)`` with
``h_l = 2 pi integral_0^1 h(t) P_l(t) dt``. For the Phong lobe ``h(t) = max(t, 0)^n`` (`phong_lobe`)::

    h_0 = 2 pi / (n + 1),   h_1 = 2 pi / (n + 2),   h_2 = pi (3 / (n + 3) - 1 / (n + 1))

and ``n = 1`` (the clamped cosine) gives R&H's ``A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4`` (`COSINE_LOBE`):
the irradiance ``E(N) = integral L(w) max(N . w, 0) dw = sum_i A_l L_i Y_i(N)`` (`irradiance`). For an
environment band-limited to the order used this is exact; for a real one, order 2 misses about 1% of the
irradiance on average (R&H). A `lightfit.scene.DirectionalLight` of intensity ``I`` is the environment
``L = I delta(w - d)``: both give ``E = I max(N . d, 0)``, so the units agree with the other lights.

**Lat-long images** (`latlong_directions`): row 0 at the top, ``H x W`` pixels, polar angle ``theta`` from
world ``+y`` (up) at pixel centers ``theta = pi (row + 0.5) / H``, azimuth
``phi = 2 pi (col + 0.5) / W - pi``, direction ``(sin theta sin phi, cos theta, -sin theta cos phi)``: the
image center looks toward world ``-z``,
``+x`` is to the right of it (an OpenGL-style panorama seen from inside, ``+y`` up). Each pixel holds the
radiance arriving *from* its direction.

**ARCore** (`to_arcore`, `from_arcore`): ``LightEstimate.getEnvironmentalHdrAmbientSphericalHarmonics()``
returns 27 floats, 9 coefficients times RGB interleaved (``[c0.r, c0.g, c0.b, c1.r, ...]``), coefficient order
``i = l (l + 1) + m`` as above, *unconvolved radiance* coefficients in ARCore's world frame (``+y`` up,
gravity aligned). ARCore's sample renderer multiplies them by ``{0.282095, -0.325735, 0.325735, -0.325735,
0.273137, -0.273137, 0.078848, -0.273137, 0.136569}`` (= ``Y`` constant times ``A_l / pi``, with a minus sign
on the ``m = +-1`` entries) and evaluates ``c0 + c1 y + c2 z + c3 x + c4 x y + c5 y z + c6 (3 z^2 - 1) + c7 x
z + c8 (x^2 - y^2)``: ARCore's basis carries the Condon-Shortley phase ``(-1)^m``, so its coefficients 1, 3, 5
and 7 are ours negated. `to_arcore` emits exactly that: our radiance coefficients (rotated into ARCore's frame
by an optional world-to-ARCore rotation), signs of 1, 3, 5, 7 flipped, times an optional scale (ARCore's units
are relative; ours are the capture's linear radiance units), zero-padded to order 2.
Everything taking ``jnp`` arrays here is pure and jit-able; the lat-long and ARCore helpers are host NumPy
(float64).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

#: The SH orders an environment may have.
ORDERS = (0, 1, 2)
#: Band ``l`` of each coefficient index ``i = l (l + 1) + m``.
BAND = (0, 1, 1, 1, 2, 2, 2, 2, 2)
#: The clamped-cosine lobe's convolution constants per band (R&H 2001: pi, 2 pi / 3, pi / 4).
COSINE_LOBE = (math.pi, 2.0 * math.pi / 3.0, math.pi / 4.0)
#: Names of the coefficients, ``L[l,m]``.
COEFFICIENT_NAMES = tuple(f"L[{l},{m}]" for l in range(3) for m in range(-l, l + 1))  # noqa: E741
#: Sign that turns one of our coefficients into ARCore's (the Condon-Shortley phase on m = +-1).
ARCORE_SIGN = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0)

_C0 = 0.5 / math.sqrt(math.pi)  # 0.282095
_C1 = math.sqrt(3.0 / (4.0 * math.pi))  # 0.488603
_C2 = 0.5 * math.sqrt(15.0 / math.pi)  # 1.092548
_C20 = 0.25 * math.sqrt(5.0 / math.pi)  # 0.315392
_C22 = 0.25 * math.sqrt(15.0 / math.pi)  # 0.546274


class InvalidEnvironmentError(ValueError):
    """SH coefficients or an environment image of the wrong shape or order; the message says what was
    expected."""


def num_coefficients(order: int) -> int:
    """``(order + 1)^2`` coefficients per channel for ``order`` in `ORDERS`."""
    if order not in ORDERS:
        raise InvalidEnvironmentError(f"environment.order: expected 0, 1 or 2, got {order!r}")
    return (order + 1) ** 2


def order_of(count: int) -> int:
    """The order whose coefficient count is ``count`` (1, 4 or 9)."""
    for order in ORDERS:
        if (order + 1) ** 2 == count:
            return order
    raise InvalidEnvironmentError(f"environment.coefficients: expected 1, 4 or 9 rows (order 0, 1 or 2), "
                                  f"got {count}")


def _basis(x, y, z, order: int, xp):
    one = xp.ones_like(x)
    terms = [_C0 * one]
    if order >= 1:
        terms += [_C1 * y, _C1 * z, _C1 * x]
    if order >= 2:
        terms += [_C2 * x * y, _C2 * y * z, _C20 * (3.0 * z * z - 1.0), _C2 * x * z, _C22 * (x * x - y * y)]
    return xp.stack(terms, axis=-1)


def basis(direction: Float[ArrayLike, "... 3"], order: int) -> Float[Array, "... n"]:
    """The real orthonormal SH basis ``(..., (order + 1)^2)`` at unit ``direction`` ``(..., 3)`` (module
    docstring). Not normalized here: pass unit vectors (zero vectors give the band-0 constant only)."""
    d = jnp.asarray(direction)
    return _basis(d[..., 0], d[..., 1], d[..., 2], order, jnp)


def basis_np(direction: np.ndarray, order: int) -> np.ndarray:
    """`basis` in host NumPy (float64)."""
    d = np.asarray(direction, np.float64)
    return _basis(d[..., 0], d[..., 1], d[..., 2], order, np)


def phong_lobe(shininess: Float[ArrayLike, ""], order: int) -> Float[Array, " n"]:
    """Per coefficient (``(order + 1)^2``, band values repeated), the convolution constant ``h_l`` of the
    lobe ``max(t, 0)^n``: ``2 pi / (n + 1)``, ``2 pi / (n + 2)``, ``pi (3 / (n + 3) - 1 / (n + 1))``. Valid
    for ``n > -1``; ``n = 1`` gives `COSINE_LOBE`. Jit-able and differentiable in ``n``."""
    n = jnp.asarray(shininess)
    bands = [2.0 * jnp.pi / (n + 1.0), 2.0 * jnp.pi / (n + 2.0),
             jnp.pi * (3.0 / (n + 3.0) - 1.0 / (n + 1.0))]
    return jnp.stack([bands[BAND[i]] for i in range(num_coefficients(order))])


def cosine_lobe(order: int, dtype=None) -> Float[Array, " n"]:
    """`COSINE_LOBE` per coefficient, ``(order + 1)^2`` values."""
    return jnp.asarray([COSINE_LOBE[BAND[i]] for i in range(num_coefficients(order))], dtype)


def radiance(coefficients: Float[ArrayLike, "n 3"], direction: Float[ArrayLike, "... 3"]
             ) -> Float[Array, "... 3"]:
    """The environment's radiance ``(..., 3)`` arriving from unit ``direction`` ``(..., 3)``."""
    coefficients = jnp.asarray(coefficients)
    return basis(direction, order_of(coefficients.shape[0])) @ coefficients


def irradiance(coefficients: Float[ArrayLike, "n 3"], normal: Float[ArrayLike, "... 3"]
               ) -> Float[Array, "... 3"]:
    """Irradiance ``E(N) = integral L(w) max(N . w, 0) dw`` ``(..., 3)`` at unit ``normal`` (R&H 2001)."""
    coefficients = jnp.asarray(coefficients)
    order = order_of(coefficients.shape[0])
    return basis(normal, order) @ (cosine_lobe(order, coefficients.dtype)[:, None] * coefficients)


# ------------------------------------------------------------------------------- host: images, ARCore


def latlong_directions(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions ``(H, W, 3)`` at the pixel centers of a lat-long image (module docstring) and each
    pixel's solid angle ``(H, W)`` in steradians (they sum to ``4 pi`` up to the midpoint rule's error)."""
    if height < 1 or width < 1:
        raise InvalidEnvironmentError(f"lat-long image: size must be positive, got {width}x{height}")
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width - np.pi
    theta, phi = np.meshgrid(theta, phi, indexing="ij")
    sin_theta = np.sin(theta)
    directions = np.stack([sin_theta * np.sin(phi), np.cos(theta), -sin_theta * np.cos(phi)], axis=-1)
    solid_angle = sin_theta * (np.pi / height) * (2.0 * np.pi / width)
    return directions, solid_angle


def project_latlong(image: np.ndarray, order: int = 2) -> np.ndarray:
    """SH coefficients ``((order + 1)^2, 3)`` of a lat-long radiance image ``(H, W, 3)`` (linear, e.g. an
    HDR panorama): ``L_i = sum_pixels L(w_p) Y_i(w_p) dOmega_p``, the midpoint rule on the pixel grid. The
    truncation keeps the low-frequency part; its irradiance is within ~1% of the full image's on average."""
    image = np.asarray(image, np.float64)
    if image.ndim != 3 or image.shape[2] != 3:
        raise InvalidEnvironmentError(f"lat-long image: expected shape (H, W, 3), got {image.shape}")
    if not np.all(np.isfinite(image)):
        raise InvalidEnvironmentError("lat-long image: values must be finite")
    directions, solid_angle = latlong_directions(image.shape[0], image.shape[1])
    weighted = basis_np(directions, order) * solid_angle[..., None]  # (H, W, n)
    return np.einsum("hwn,hwc->nc", weighted, image)


def render_latlong(coefficients: np.ndarray, height: int = 64, width: int | None = None) -> np.ndarray:
    """The environment's radiance as a lat-long image ``(H, W, 3)`` (``W = 2 H`` by default), float64 linear
    (it may be negative where a truncated SH series rings; clip before display)."""
    coefficients = _coefficients_np(coefficients)
    width = 2 * height if width is None else width
    directions, _ = latlong_directions(height, width)
    return basis_np(directions, order_of(coefficients.shape[0])) @ coefficients


def rotate(coefficients: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Coefficients of the environment seen in a rotated frame: ``L'(w) = L(R^T w)`` for world-to-new
    rotation ``R`` ``(3, 3)``. Each band maps into itself, so a least-squares fit on a few dozen directions
    is exact (to float64 rounding)."""
    coefficients = _coefficients_np(coefficients)
    rotation = np.asarray(rotation, np.float64)
    if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(rotation) < 0:
        raise InvalidEnvironmentError("rotation: expected a 3x3 proper rotation matrix")
    order = order_of(coefficients.shape[0])
    directions, _ = latlong_directions(8, 16)
    directions = directions.reshape(-1, 3)
    new = basis_np(directions, order)
    old = basis_np(directions @ rotation, order)  # rows: Y(R^T w)
    return np.linalg.lstsq(new, old @ coefficients, rcond=None)[0]


def to_arcore(coefficients: np.ndarray, *, world_to_arcore: np.ndarray | None = None,
              scale: float = 1.0) -> np.ndarray:
    """The 27 floats of ARCore's ``getEnvironmentalHdrAmbientSphericalHarmonics`` layout (module docstring):
    radiance coefficients, rotated by ``world_to_arcore`` (default identity: the capture's world is taken to
    be ARCore's, ``+y`` up), Condon-Shortley signs applied, times ``scale``, padded with zeros to order 2."""
    coefficients = _coefficients_np(coefficients)
    if world_to_arcore is not None:
        coefficients = rotate(coefficients, world_to_arcore)
    full = np.zeros((9, 3))
    full[:coefficients.shape[0]] = coefficients
    return (scale * full * np.asarray(ARCORE_SIGN)[:, None]).reshape(27)


def from_arcore(values: np.ndarray, *, world_to_arcore: np.ndarray | None = None,
                scale: float = 1.0) -> np.ndarray:
    """The inverse of `to_arcore`: ``(9, 3)`` coefficients in our basis and world frame."""
    values = np.asarray(values, np.float64)
    if values.shape != (27,) or not np.all(np.isfinite(values)):
        raise InvalidEnvironmentError(f"ARCore SH: expected 27 finite floats, got shape {values.shape}")
    coefficients = values.reshape(9, 3) * np.asarray(ARCORE_SIGN)[:, None] / scale
    if world_to_arcore is not None:
        coefficients = rotate(coefficients, np.asarray(world_to_arcore, np.float64).T)
    return coefficients


def _coefficients_np(coefficients) -> np.ndarray:
    coefficients = np.asarray(coefficients, np.float64)
    if coefficients.ndim != 2 or coefficients.shape[1] != 3:
        raise InvalidEnvironmentError(f"environment.coefficients: expected shape (n, 3), got "
                                      f"{coefficients.shape}")
    order_of(coefficients.shape[0])
    return coefficients
