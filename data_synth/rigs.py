"""Camera rigs and random light rigs and materials, all seeded.

Cameras use `lightfit.Camera.look_at` (world ``+y`` up, OpenCV convention). Random light rigs place every
light within ``max_angle_degrees`` (default 70) of the direction toward the (first) camera, so that each one
lights the side being photographed.

Photometric stereo (one fixed camera, a different single light per image) does not fit one capture folder:
a capture shares one light rig across all its images. It is represented as one capture folder per image,
each with the same camera and a one-directional-light rig (`photometric_stereo_lights`, ``data-synth make
--photometric-stereo N``); a fit recovers each folder's light on its own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import numpy as np

from lightfit.scene import (
    AmbientLight,
    AreaLight,
    Camera,
    DirectionalLight,
    LightRig,
    Material,
    PointLight,
    SHLight,
)

#: Default viewing direction: from the object toward the camera, front, a little right and above.
DEFAULT_VIEW = (0.3, 0.35, 1.0)
LIGHT_KIND_CHOICES = ("directional", "point", "area")


def unit(v: Sequence[float]) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def camera_distance(radius: float, *, fov_y_degrees: float = 40.0, fill: float = 0.75) -> float:
    """Distance at which a sphere of ``radius`` spans ``fill`` of the vertical field of view."""
    return radius / math.sin(fill * math.radians(fov_y_degrees) / 2.0)


def single_view(radius: float, *, width: int = 128, height: int | None = None, direction=DEFAULT_VIEW,
                fov_y_degrees: float = 40.0) -> list[Camera]:
    """One camera looking at the origin from ``direction``."""
    height = width if height is None else height
    eye = unit(direction) * camera_distance(radius, fov_y_degrees=fov_y_degrees)
    return [Camera.look_at(eye, fov_y_degrees=fov_y_degrees, width=width, height=height)]


def ring(radius: float, n: int, *, width: int = 128, height: int | None = None,
         elevation_degrees: float = 20.0, arc_degrees: float = 360.0, start_degrees: float = 16.7,
         fov_y_degrees: float = 40.0) -> list[Camera]:
    """``n`` cameras on a ring around the world ``y`` axis at ``elevation_degrees``, all looking at the
    origin.

    ``arc_degrees`` < 360 spreads them over an arc (both ends included) instead of the full circle.
    """
    if n < 1:
        raise ValueError(f"ring: n must be >= 1, got {n}")
    height = width if height is None else height
    distance = camera_distance(radius, fov_y_degrees=fov_y_degrees)
    if arc_degrees >= 360.0:
        azimuths = start_degrees + 360.0 * np.arange(n) / n
    else:
        azimuths = start_degrees + (np.linspace(-0.5, 0.5, n) * arc_degrees if n > 1 else np.zeros(1))
    elevation = math.radians(elevation_degrees)
    cameras = []
    for azimuth in np.radians(azimuths):
        direction = (math.cos(elevation) * math.sin(azimuth), math.sin(elevation),
                     math.cos(elevation) * math.cos(azimuth))
        cameras.append(Camera.look_at(np.asarray(direction) * distance, fov_y_degrees=fov_y_degrees,
                                      width=width, height=height))
    return cameras


def view_direction(camera: Camera) -> np.ndarray:
    """Unit vector from the origin (the object) toward the camera center."""
    return unit(np.asarray(camera.center, np.float64))


def _tangent_frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([0.0, 1.0, 0.0]) if abs(axis[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    first = unit(np.cross(helper, axis))
    return first, np.cross(axis, first)


def direction_at(axis: Sequence[float], polar_degrees: float, azimuth_degrees: float = 0.0) -> np.ndarray:
    """The unit vector ``polar_degrees`` away from ``axis``, turned ``azimuth_degrees`` about it (azimuth 0 is
    toward world ``+y`` projected onto the plane normal to ``axis``, i.e. "above")."""
    axis = unit(axis)
    across, up = _tangent_frame(axis)
    polar, azimuth = math.radians(polar_degrees), math.radians(azimuth_degrees)
    sideways = math.cos(azimuth) * up + math.sin(azimuth) * across
    return unit(math.cos(polar) * axis + math.sin(polar) * sideways)


def random_direction_in_cone(rng: np.random.Generator, axis: Sequence[float], max_angle_degrees: float
                             ) -> np.ndarray:
    """A direction uniformly distributed (by solid angle) within ``max_angle_degrees`` of ``axis``."""
    cos_max = math.cos(math.radians(max_angle_degrees))
    cos_polar = rng.uniform(cos_max, 1.0)
    azimuth = rng.uniform(0.0, 360.0)
    return direction_at(axis, math.degrees(math.acos(cos_polar)), azimuth)


def tint(rng: np.random.Generator, strength: float = 0.1) -> np.ndarray:
    """A near-white RGB multiplier with a mild random tint (each channel in ``[1 - strength, 1]``, max 1)."""
    color = 1.0 - strength * rng.uniform(0.0, 1.0, 3)
    return color / color.max()


def place_light(kind: str, direction: np.ndarray, irradiance: np.ndarray, *, radius: float,
                distance_radii: float = 4.0, size_radii: float = 0.8, area_samples: int = 3):
    """A light of ``kind`` in ``direction`` (from the object) giving about ``irradiance`` at the object
    center.

    Point and area lights sit ``distance_radii * radius`` away; their intensities compensate the
    inverse-square fall-off (and, for area lights, the emitting area) so that all kinds are equally bright.
    """
    direction = unit(direction)
    irradiance = np.asarray(irradiance, dtype=np.float64)
    if kind == "directional":
        return DirectionalLight(direction=direction, intensity=irradiance)
    distance = distance_radii * radius
    if kind == "point":
        return PointLight(position=direction * distance, intensity=irradiance * distance ** 2)
    if kind == "area":
        side = size_radii * radius
        return AreaLight(center=direction * distance, normal=-direction, size=(side, side),
                         intensity=irradiance * distance ** 2 / (side * side), samples_per_side=area_samples)
    raise ValueError(f"unknown light kind {kind!r}; expected one of {LIGHT_KIND_CHOICES}")


def random_rig(rng: np.random.Generator, *, toward: Sequence[float], radius: float = 1.0,
               n_lights: int | None = None, kinds: Sequence[str] | None = None,
               max_angle_degrees: float = 70.0,
               ambient: float | tuple[float, float] = (0.02, 0.12), area_samples: int = 3) -> LightRig:
    """A random rig: 1 to 4 lights of mixed kinds within ``max_angle_degrees`` of ``toward`` (the camera
    side), near-white tinted intensities (the first light brightest), and a tinted ambient term.

    Args:
        rng: the random generator (every draw comes from it, in a fixed order).
        toward: direction from the object toward the camera.
        radius: object radius, for point and area light placement.
        n_lights: number of lights (default: uniform in 1..4; ``len(kinds)`` when ``kinds`` is given).
        kinds: the kinds in order (default: random from directional, point, area).
        max_angle_degrees: half-angle of the cone around ``toward`` the lights are drawn from.
        ambient: ambient intensity relative to the first light, or a ``(low, high)`` range to draw from.
        area_samples: ``samples_per_side`` of area lights.
    """
    if kinds is not None:
        kinds = tuple(kinds)
        if n_lights is not None and n_lights != len(kinds):
            raise ValueError(f"random_rig: n_lights={n_lights} but {len(kinds)} kinds given")
        n_lights = len(kinds)
    elif n_lights is None:
        n_lights = int(rng.integers(1, 5))
    if not 0 <= n_lights <= 8:
        raise ValueError(f"random_rig: n_lights must be in 0..8, got {n_lights}")
    lights = []
    for index in range(n_lights):
        kind = kinds[index] if kinds is not None else LIGHT_KIND_CHOICES[int(rng.integers(0, 3))]
        direction = random_direction_in_cone(rng, toward, max_angle_degrees)
        strength = 1.0 if index == 0 else rng.uniform(0.3, 0.8)
        lights.append(place_light(kind, direction, strength * tint(rng), radius=radius,
                                  distance_radii=rng.uniform(3.0, 5.0), size_radii=rng.uniform(0.5, 1.0),
                                  area_samples=area_samples))
    level = ambient if np.isscalar(ambient) else rng.uniform(*ambient)
    return LightRig(lights, AmbientLight(intensity=float(level) * tint(rng)))


def random_shininess(rng: np.random.Generator, low: float = 1.0, high: float = 1000.0) -> float:
    """Phong exponent, log-uniform over ``[low, high]``."""
    return float(np.exp(rng.uniform(np.log(low), np.log(high))))


def random_material(rng: np.random.Generator, *, ks: float | None = None, shininess: float | None = None
                    ) -> Material:
    """A plausible plastic: gray-ish tinted ``kd`` around 0.7, ``ka = kd``, gray ``ks`` (default uniform in
    ``[0.15, 0.5]``), shininess log-uniform in ``[1, 1000]`` unless given."""
    kd = 0.7 * tint(rng, 0.25)
    ks_value = rng.uniform(0.15, 0.5) if ks is None else ks
    n = random_shininess(rng) if shininess is None else shininess
    return Material(ka=kd, kd=kd, ks=np.full(3, ks_value), shininess=n)


def scale_rig(rig: LightRig, factor: float) -> LightRig:
    """Every intensity (ambient and SH environment included) times ``factor``: the image scales by the same
    factor."""
    lights = [eqx.tree_at(lambda light: light.intensity, light, light.intensity * factor)
              for light in rig.lights]
    environment = None if rig.environment is None else SHLight(rig.environment.coefficients * factor)
    return LightRig(lights, AmbientLight(intensity=rig.ambient.intensity * factor), environment)


def photometric_stereo_lights(n: int, *, toward: Sequence[float], polar_degrees: float = 35.0) -> list[
        DirectionalLight]:
    """``n`` unit-intensity directional lights evenly spaced on a cone of half-angle ``polar_degrees`` around
    ``toward`` (the classic photometric-stereo ring around the camera)."""
    return [DirectionalLight(direction=direction_at(toward, polar_degrees, 360.0 * k / n),
                             intensity=np.ones(3)) for k in range(n)]
