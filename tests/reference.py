"""Independent NumPy references for the tests, written from the formulas in lightfit's docstrings.

Nothing here calls lightfit's rasterizer, shader or sensor; lightfit objects are only read as containers of
numbers (``np.asarray(light.position)``). Everything is float64.

* `phong`: the shading formula of ``lightfit/shading.py``::

      I = ka * albedo * Ia + sum_k att_k * Ip_k * (kd * albedo * max(N.L, 0) + ks * max(R.V, 0)^n * [N.L > 0])

  with ``R = 2 (N.L) N - L`` (Phong) or ``N.H, H = normalize(L + V)`` (Blinn-Phong); ``att = 1`` for
  directional lights, ``1 / (c + l d + q d^2)`` for point lights, and for an area light the midpoint rule on
  its ``s x s`` grid of cell centers, each weighted ``cell_area * max(cos_emit, 0) / d^2``.
* `gouraud`: per-vertex colors interpolated with barycentrics.
* `sensor`: ``encode(clip(exposure * radiance, 0, 1))`` with the IEC 61966-2-1 sRGB curve.
* `camera_rays`, `ray_sphere`, `ray_plane`: analytic ray casting through pixel centers of an OpenCV camera.
"""

from __future__ import annotations

import numpy as np


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(norm > 0, v / np.where(norm > 0, norm, 1.0), 0.0)


def _rgb(x) -> np.ndarray:
    return np.broadcast_to(_np(x), (3,))


# ------------------------------------------------------------------------------------------------ shading


def area_samples(center, normal, size, samples_per_side: int) -> tuple[np.ndarray, float]:
    """Cell centers ``(s*s, 3)`` of a rectangle and one cell's area.

    The rectangle's first axis is horizontal (perpendicular to world y) unless the normal is nearly vertical
    (|n_y| > 0.9), then perpendicular to world x. The sign of an axis does not matter: the grid of cell
    centers is symmetric about the center.
    """
    n = _unit(_np(normal))
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[1]) > 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(n, helper))
    v = np.cross(u, n)
    s = samples_per_side
    size = _np(size)
    offsets = (np.arange(s) + 0.5) / s - 0.5  # cell centers in [-1/2, 1/2]
    points = [_np(center) + a * size[0] * u + b * size[1] * v for a in offsets for b in offsets]
    return np.array(points), float(size[0] * size[1]) / (s * s)


def _lobe(normal, to_light, view_dir, shininess, model):
    n_dot_l = np.sum(normal * to_light, axis=-1)
    if model == "phong":
        reflected = 2.0 * n_dot_l[..., None] * normal - to_light
        cosine = np.sum(reflected * view_dir, axis=-1)
    else:
        cosine = np.sum(normal * _unit(to_light + view_dir), axis=-1)
    return np.where(n_dot_l > 0, np.maximum(cosine, 0.0) ** shininess, 0.0)


def _reflectance(normal, to_light, view_dir, kd_albedo, ks, shininess, model, specular):
    n_dot_l = np.sum(normal * to_light, axis=-1)
    out = kd_albedo * np.maximum(n_dot_l, 0.0)[..., None]
    if specular:
        out = out + ks * _lobe(normal, to_light, view_dir, shininess, model)[..., None]
    return out


def phong(
    position,
    normal,
    view_dir,
    albedo,
    *,
    ka,
    kd,
    ks,
    shininess,
    ambient,
    lights,
    model: str = "phong",
    specular: bool = True,
) -> np.ndarray:
    """Outgoing radiance ``(..., 3)`` at points ``(..., 3)``; ``lights`` are lightfit light objects."""
    position, normal, view_dir, albedo = (_np(a) for a in (position, normal, view_dir, albedo))
    ka, kd, ks, ambient = (_rgb(c) for c in (ka, kd, ks, ambient))
    shininess = float(np.asarray(shininess))
    kd_albedo = kd * albedo
    radiance = ka * albedo * ambient
    for light in lights:
        intensity = _rgb(light.intensity)
        if light.kind == "directional":
            to_light = np.broadcast_to(_unit(_np(light.direction)), position.shape)
            radiance = radiance + intensity * _reflectance(
                normal, to_light, view_dir, kd_albedo, ks, shininess, model, specular
            )
        elif light.kind == "point":
            offset = _np(light.position) - position
            d = np.linalg.norm(offset, axis=-1)
            c, lin, q = _np(light.attenuation)
            att = 1.0 / (c + lin * d + q * d * d)
            radiance = radiance + intensity * att[..., None] * _reflectance(
                normal, _unit(offset), view_dir, kd_albedo, ks, shininess, model, specular
            )
        elif light.kind == "area":
            points, cell_area = area_samples(light.center, light.normal, light.size, light.samples_per_side)
            emitter = _unit(_np(light.normal))
            total = np.zeros_like(position)
            for point in points:  # one point light per cell
                offset = point - position
                to_light = _unit(offset)
                cos_emit = np.maximum(-np.sum(to_light * emitter, axis=-1), 0.0)
                weight = cell_area * cos_emit / np.sum(offset * offset, axis=-1)
                total = total + weight[..., None] * _reflectance(
                    normal, to_light, view_dir, kd_albedo, ks, shininess, model, specular
                )
            radiance = radiance + intensity * total
        else:
            raise ValueError(f"unknown light kind {light.kind!r}")
    return radiance


def gouraud(vertex_radiance, vertex_ids, barycentrics) -> np.ndarray:
    """Per-vertex colors ``(V, 3)`` interpolated at points with ``vertex_ids (..., 3)``, ``barycentrics``."""
    vertex_radiance, barycentrics = _np(vertex_radiance), _np(barycentrics)
    return np.einsum("...k,...kc->...c", barycentrics, vertex_radiance[np.asarray(vertex_ids)])


def linear_to_srgb(x) -> np.ndarray:
    x = _np(x)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.abs(x) ** (1 / 2.4) - 0.055)


def sensor(radiance, *, exposure: float = 1.0, srgb: bool = False) -> np.ndarray:
    linear = np.clip(exposure * _np(radiance), 0.0, 1.0)
    return linear_to_srgb(linear) if srgb else linear


# ----------------------------------------------------------------------------------------------- geometry


def camera_rays(camera) -> tuple[np.ndarray, np.ndarray]:
    """Camera center ``(3,)`` and world-space ray directions ``(H, W, 3)`` through pixel centers, scaled so
    that their camera-space ``z`` is 1 (a ray parameter is then the camera-space depth)."""
    K, R, t = _np(camera.K), _np(camera.R), _np(camera.t)
    rows, cols = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    pixels = np.stack([cols, rows, np.ones_like(cols)], axis=-1)
    cam_dirs = pixels @ np.linalg.inv(K).T
    return -R.T @ t, cam_dirs @ R  # world = R^T cam


def ray_sphere(camera, center, radius: float) -> dict[str, np.ndarray]:
    """Nearest ray-sphere hit per pixel: ``mask, depth, position, normal`` and ``miss_distance`` (the ray's
    closest approach to the center, in world units)."""
    origin, dirs = camera_rays(camera)
    oc = origin - _np(center)
    a = np.sum(dirs * dirs, -1)
    b = np.sum(dirs * oc, -1)
    c = np.sum(oc * oc) - radius**2
    disc = b * b - a * c
    mask = disc >= 0
    s = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    mask &= s > 0
    position = origin + s[..., None] * dirs
    normal = (position - _np(center)) / radius
    closest = np.linalg.norm(oc - (b / a)[..., None] * dirs, axis=-1)
    return {
        "mask": mask,
        "depth": np.where(mask, s, 0.0),
        "position": position,
        "normal": normal,
        "miss_distance": closest,
    }


def ray_plane(camera, point, normal, *, near: float = 0.0) -> dict[str, np.ndarray]:
    """Ray-plane hit per pixel: ``hit`` (in front of ``near``), ``depth`` and ``position``."""
    origin, dirs = camera_rays(camera)
    normal = _np(normal)
    denom = dirs @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom != 0, (_np(point) - origin) @ normal / denom, -np.inf)
    hit = s > near
    return {
        "hit": hit,
        "depth": np.where(hit, s, 0.0),
        "position": origin + np.where(hit, s, 0.0)[..., None] * dirs,
    }
