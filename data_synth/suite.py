"""Named synthetic captures: the fixed suite for tests and benchmarks, and the specs behind `data-synth make`.

A `CaptureSpec` says everything about a capture (scene, cameras, lights, material, noise, file format, seed);
`build(spec)` renders it in memory (`Synthesized`) and `write_spec(spec, out)` writes its capture folder.
`suite()` lists the fixed captures, in three tiers:

* ``easy``: one directional light plus ambient on a sphere, Phong ``n = 32``, 128 px, low noise.
* ``realistic``: two or more lights of mixed kinds (directional + point, area) on the torus, the blob and the
  other scenes; sRGB 8-bit (one 16-bit) with shot and read noise; several views; vertex shading and
  Blinn-Phong.
* ``hard``: a grazing light (87 degrees from the view), a back light (140 degrees), no highlight (``ks = 0``,
  shininess not identifiable), about 30% of the pixels clipped, a very dark image (1% peak), 32 px, two lights
  1 degree apart, and shadowed cases: a light grazing the blob, a point light close to the torus' hole, one
  object shadowing the other.

Seeds: ``SeedSequence(spec.seed)`` spawns independent streams for the light rig, the material and the noise,
so changing the noise level does not move the lights.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from data_synth.noise import noise_model
from data_synth.rigs import (
    direction_at,
    place_light,
    random_material,
    random_rig,
    ring,
    single_view,
    tint,
    view_direction,
)
from data_synth.scenes import SCENES, make_scene
from data_synth.writer import Synthesized, stored_mesh, synthesize, write_synthesized
from lightfit.capture import check_destination
from lightfit.scene import AmbientLight, LightRig, Material

TIERS = ("easy", "realistic", "hard")


@dataclasses.dataclass(frozen=True)
class LightPlacement:
    """A light placed relative to the first camera.

    Attributes:
        kind: ``"directional"``, ``"point"`` or ``"area"``.
        polar_degrees: angle between the light's direction (from the object) and the direction toward the
            first camera: 0 is head-on, 90 grazing the silhouette, > 90 behind the object.
        azimuth_degrees: turn about the view direction; 0 is above, 90 to the camera's left.
        strength: irradiance at the object center, relative to the other lights (the rig is rescaled to the
            spec's brightness target afterwards).
        distance_radii, size_radii: point/area light distance and area light side, in object radii.
    """

    kind: str = "directional"
    polar_degrees: float = 30.0
    azimuth_degrees: float = 0.0
    strength: float = 1.0
    distance_radii: float = 4.0
    size_radii: float = 0.8


@dataclasses.dataclass(frozen=True)
class CaptureSpec:
    """Everything about one synthetic capture.

    Attributes:
        name: unique name, also the capture folder's name in the suite.
        tier: ``"easy"``, ``"realistic"``, ``"hard"`` or ``"custom"``.
        scene: a key of `data_synth.scenes.SCENES`.
        lights: explicit placements, or ``None`` for a random rig (`data_synth.rigs.random_rig`).
        n_lights, kinds: size and kinds of the random rig (default: 1 to 4 of random kinds).
        ambient: ambient intensity relative to a strength-1 light (``None``: random in ``[0.02, 0.12]``).
        ks, shininess: specular coefficient and Phong exponent (``None``: random, see `random_material`).
        views: number of cameras (1: `single_view`; more: a `ring`).
        arc_degrees: the ring's arc (360: the full circle).
        size: image width and height in pixels.
        noise: read-noise level (fraction of full scale); shot gain follows (see `data_synth.noise`).
        bit_depth: 8 or 16 (PNG), or 32 (float, linear only).
        srgb: sRGB-encoded files (else linear).
        exposure: sensor exposure written to the capture.
        peak: brightest clean pixel, as a fraction of full scale (after exposure).
        clip_fraction: instead of ``peak``: this fraction of the object's pixels is clipped.
        shading, specular_model: the shading model.
        seed: seed of the rig, material and noise streams.
        masks: write coverage masks.
        cameras_format: ``"scene"`` or ``"transforms"`` (NeRF-style transforms.json).
        description: one line for listings.
        expect: notes for tests and benchmarks (written to truth.json), e.g. ``"shininess unidentifiable"``.
        shadows: render cast shadows (``None``: when the scene calls for them, i.e. non-convex or several
            objects).
        environment: SH order (0, 1, 2) of an environment lighting the object besides ``lights``, or
            ``None``. Its source: ``environment_coefficients`` (``(n, 3)`` rows, as given), else
            ``environment_image`` (a lat-long HDR panorama projected onto SH, `data_synth.environments`),
            else a seeded procedural sky. With an environment the constant ambient is 0 (it is the
            environment's band 0) and the capture asks to fit the environment.
        environment_strength: the environment's mean irradiance relative to a strength-1 light (image and
            sky sources; explicit coefficients are used as given, up to the brightness normalization).
    """

    name: str
    scene: str
    tier: str = "custom"
    lights: tuple[LightPlacement, ...] | None = None
    n_lights: int | None = None
    kinds: tuple[str, ...] | None = None
    ambient: float | None = 0.05
    ks: float | None = None
    shininess: float | None = None
    views: int = 1
    arc_degrees: float = 360.0
    size: int = 128
    noise: float = 0.005
    bit_depth: int = 8
    srgb: bool = True
    exposure: float = 1.0
    peak: float | None = 0.85
    clip_fraction: float | None = None
    shading: str = "pixel"
    specular_model: str = "phong"
    seed: int = 0
    masks: bool = False
    cameras_format: str = "scene"
    description: str = ""
    shadows: bool | None = None
    expect: str = ""
    environment: int | None = None
    environment_coefficients: tuple | None = None
    environment_image: str | None = None
    environment_strength: float = 0.5

    def __post_init__(self):
        if self.environment is not None and self.environment not in (0, 1, 2):
            raise ValueError(f"spec {self.name}: environment must be an SH order 0, 1 or 2, got "
                             f"{self.environment!r}")
        if self.environment is None and (self.environment_coefficients is not None
                                         or self.environment_image is not None):
            raise ValueError(f"spec {self.name}: environment coefficients or image given without an "
                             "environment order")
        if self.scene not in SCENES:
            raise ValueError(
                f"spec {self.name}: unknown scene {self.scene!r}; expected one of {', '.join(SCENES)}")
        if self.bit_depth not in (8, 16, 32):
            raise ValueError(f"spec {self.name}: bit_depth must be 8, 16 or 32, got {self.bit_depth}")
        if self.bit_depth == 32 and self.srgb:
            raise ValueError(f"spec {self.name}: float (32-bit) captures are linear; set srgb=False")
        if self.size < 8 or self.views < 1:
            raise ValueError(
                f"spec {self.name}: need size >= 8 and views >= 1, got {self.size}, {self.views}")

    def replace(self, **changes) -> CaptureSpec:
        """A copy with some fields changed (e.g. ``spec.replace(size=48)`` for a quick test)."""
        return dataclasses.replace(self, **changes)


def cameras_for(spec: CaptureSpec, radius: float):
    if spec.views == 1:
        return single_view(radius, width=spec.size)
    return ring(radius, spec.views, width=spec.size, arc_degrees=spec.arc_degrees)


def rig_for(spec: CaptureSpec, rng: np.random.Generator, *, toward: np.ndarray, radius: float) -> LightRig:
    """The spec's light rig before brightness normalization."""
    if spec.lights is None:
        ambient = (0.02, 0.12) if spec.ambient is None else spec.ambient
        return random_rig(rng, toward=toward, radius=radius, n_lights=spec.n_lights, kinds=spec.kinds,
                          ambient=ambient)
    lights = [place_light(p.kind, direction_at(toward, p.polar_degrees, p.azimuth_degrees),
                          p.strength * tint(rng), radius=radius, distance_radii=p.distance_radii,
                          size_radii=p.size_radii) for p in spec.lights]
    ambient = rng.uniform(0.02, 0.12) if spec.ambient is None else spec.ambient
    return LightRig(lights, AmbientLight(intensity=ambient * tint(rng)))


def environment_for(spec: CaptureSpec, rng: np.random.Generator):
    """The spec's SH environment (`CaptureSpec.environment`), or ``None``."""
    from data_synth import environments

    if spec.environment is None:
        return None
    order = spec.environment
    if spec.environment_coefficients is not None:
        environment = environments.from_coefficients(spec.environment_coefficients)
        if environment.order != order:
            raise ValueError(f"spec {spec.name}: environment_coefficients have order {environment.order}, "
                             f"environment is {order}")
        return environment
    if spec.environment_image is not None:
        from lightfit.capture import read_latlong

        environment = environments.from_latlong(read_latlong(spec.environment_image), order)
        return environments.scaled_environment(environment, spec.environment_strength)
    return environments.random_environment(rng, order, strength=spec.environment_strength)


def material_for(spec: CaptureSpec, rng: np.random.Generator) -> Material:
    return random_material(rng, ks=spec.ks, shininess=spec.shininess)


def build(spec: CaptureSpec) -> Synthesized:
    """Render ``spec`` in memory: cameras, true rig (normalized), material, clean and noisy images."""
    geometry = make_scene(spec.scene)
    streams = np.random.SeedSequence(spec.seed).spawn(3)
    rig_rng, material_rng, noise_rng = (np.random.default_rng(s) for s in streams)
    cameras = cameras_for(spec, geometry.radius)
    rig = rig_for(spec, rig_rng, toward=view_direction(cameras[0]), radius=geometry.radius)
    environment = environment_for(spec, np.random.default_rng(np.random.SeedSequence(spec.seed).spawn(4)[3]))
    if environment is not None:  # the constant ambient is the environment's band 0: one gauge
        rig = LightRig(rig.lights, AmbientLight(0.0), environment)
    material = material_for(spec, material_rng)
    noise = noise_model(spec.noise, bit_depth=spec.bit_depth, srgb=spec.srgb)
    extra = {"spec": spec.name, "tier": spec.tier, "noise_level": spec.noise}
    if spec.expect:
        extra["expect"] = spec.expect
    peak = spec.peak if spec.clip_fraction is None else None
    return synthesize(geometry, cameras, rig, material, noise=noise, seed=noise_rng, exposure=spec.exposure,
                      peak=peak, clip_fraction=spec.clip_fraction,
                      shading=spec.shading, specular_model=spec.specular_model, mesh=stored_mesh(geometry),
                      extra=extra, shadows=spec.shadows)


def write_spec(spec: CaptureSpec, out: str | Path, *, overwrite: bool = False) -> Path:
    """Build ``spec`` and write it as the capture folder ``out`` (with truth.json); returns the folder."""
    check_destination(out, overwrite=overwrite)  # fail before rendering
    synth = build(spec)
    synth = dataclasses.replace(synth, seed=spec.seed)
    return write_synthesized(synth, out, name=spec.name, masks=spec.masks, fit_ks=False,
                             cameras_format=spec.cameras_format, overwrite=overwrite)


def _d(polar, azimuth=0.0, strength=1.0):
    return LightPlacement("directional", polar, azimuth, strength)


def _p(polar, azimuth=0.0, strength=1.0, distance=4.0):
    return LightPlacement("point", polar, azimuth, strength, distance_radii=distance)


def _a(polar, azimuth=0.0, strength=1.0, distance=3.5, size=0.8):
    return LightPlacement("area", polar, azimuth, strength, distance_radii=distance, size_radii=size)


def suite() -> list[CaptureSpec]:
    """The fixed, named captures, easy to hard. Names are stable; tests and benchmarks refer to them."""
    sphere_phong = dict(ks=0.3, shininess=32.0)
    return [
        # ---- easy
        CaptureSpec("easy_sphere", "sphere", "easy", lights=(_d(30, 20),), ambient=0.05, **sphere_phong,
                    noise=0.002, seed=101,
                    description="sphere, 1 directional + ambient, Phong n=32, sRGB 8-bit"),
        CaptureSpec("easy_sphere_linear", "sphere", "easy", lights=(_d(30, 20),), ambient=0.05,
                    **sphere_phong, noise=0.002, bit_depth=32, srgb=False, seed=102,
                    description="as easy_sphere, linear float32 images"),
        # ---- realistic
        CaptureSpec("realistic_torus", "torus", "realistic", lights=(_d(35, 30), _p(50, 150, 0.6)),
                    ambient=None, noise=0.01, seed=201,
                    description="torus, directional + point, sRGB 8-bit, shot + read noise"),
        CaptureSpec("realistic_blob", "blob", "realistic", lights=(_d(40, -30), _p(45, 120, 0.7)),
                    ambient=None, views=2, arc_degrees=60.0, noise=0.01, seed=202,
                    description="non-convex blob, directional + point, 2 views, shot + read noise"),
        CaptureSpec("realistic_textured_sphere", "textured_sphere", "realistic",
                    lights=(_d(30, 60), _p(55, 200, 0.5)), ambient=None, size=96, noise=0.01, seed=203,
                    description="checker-textured sphere, directional + point"),
        CaptureSpec("realistic_two_objects", "two_objects", "realistic", n_lights=3,
                    kinds=("directional", "point", "area"), ambient=None, views=3, arc_degrees=90.0, size=96,
                    noise=0.01, masks=True, seed=204,
                    description="sphere + box in one mesh, 3 random mixed lights, 3 views, masks"),
        CaptureSpec("realistic_capsule_blinn", "capsule", "realistic", lights=(_d(25, -60), _a(50, 90, 0.8)),
                    ambient=None, bit_depth=16, shading="vertex", specular_model="blinn", noise=0.005,
                    cameras_format="transforms", seed=205,
                    description="capsule, directional + area, Gouraud + Blinn, 16-bit, transforms.json"),
        # ---- hard
        CaptureSpec("hard_grazing", "sphere", "hard", lights=(_d(87, 90),), ambient=0.02, **sphere_phong,
                    noise=0.005, seed=301,
                    description="one light 87 degrees from the view: half the disk lit, much of it grazing"),
        CaptureSpec("hard_backlit", "sphere", "hard", lights=(_d(140, 30),), ambient=0.1, **sphere_phong,
                    noise=0.005, seed=302,
                    description="light 140 degrees from the view (behind): only a rim is lit"),
        CaptureSpec("hard_no_highlight", "sphere", "hard", lights=(_d(30, 0), _p(50, 140, 0.6)), ambient=0.05,
                    ks=0.0, shininess=32.0, noise=0.005, seed=303, expect="shininess unidentifiable (ks = 0)",
                    description="ks = 0: no highlight, shininess cannot be recovered"),
        CaptureSpec("hard_saturated", "torus", "hard", lights=(_d(30, 20), _p(50, 160, 0.5)), ambient=0.05,
                    ks=0.3, shininess=20.0, clip_fraction=0.3, noise=0.01, seed=304,
                    description="about 30% of the object's pixels clipped"),
        CaptureSpec("hard_dark", "sphere", "hard", lights=(_d(30, 20),), ambient=0.05, **sphere_phong,
                    exposure=0.25, peak=0.01, noise=0.002, seed=305,
                    description="very dark: peak 1% of full scale (exposure 0.25)"),
        CaptureSpec("hard_lowres", "sphere", "hard", lights=(_d(30, 20), _p(45, 150, 0.6)), ambient=0.05,
                    **sphere_phong, size=32, noise=0.01, seed=306, description="32 x 32 pixels"),
        CaptureSpec("hard_close_pair", "sphere", "hard", lights=(_d(30, 20, 1.0), _d(31, 20, 0.8)),
                    ambient=0.05, **sphere_phong, noise=0.005, seed=307,
                    expect="two directional lights 1 degree apart: nearly degenerate",
                    description="two directional lights 1 degree apart"),
        CaptureSpec("hard_shadow_grazing", "blob", "hard", lights=(_d(75, 60),), ambient=0.05, ks=0.0,
                    shininess=8.0, noise=0.005, seed=308, size=96,
                    description="a light grazing the blob's bumps (75 deg): long cast shadows"),
        CaptureSpec("hard_shadow_close_point", "torus", "hard", lights=(_p(70, 180, 1.0, distance=1.4),),
                    ambient=0.05, ks=0.0, shininess=8.0, noise=0.005, seed=309, size=96,
                    description="a point light 1.4 radii from the torus' center, low below it: the near side "
                                "of the ring shadows the far side (~9% of the pixels)"),
        CaptureSpec("hard_shadow_two_objects", "two_objects", "hard", lights=(_d(70, 110),), ambient=0.05,
                    ks=0.0, shininess=8.0, noise=0.005, seed=310, size=96,
                    description="the sphere's shadow falls on the box"),
    ]


def get_spec(name: str) -> CaptureSpec:
    """The suite entry called ``name``."""
    for spec in suite():
        if spec.name == name:
            return spec
    raise ValueError(f"unknown suite capture {name!r}; expected one of {', '.join(s.name for s in suite())}")


def select(tiers: Sequence[str] | None = None, names: Sequence[str] | None = None) -> list[CaptureSpec]:
    """Suite entries of the given tiers and/or names (all by default)."""
    for tier in tiers or ():
        if tier not in TIERS:
            raise ValueError(f"unknown tier {tier!r}; expected one of {', '.join(TIERS)}")
    specs = [get_spec(name) for name in names] if names else suite()
    return [spec for spec in specs if not tiers or spec.tier in tiers]


def write_suite(out: str | Path, *, tiers: Sequence[str] | None = None, names: Sequence[str] | None = None,
                overwrite: bool = False,
                progress: Callable[[CaptureSpec, Path], None] | None = None) -> list[Path]:
    """Write the selected suite captures as ``out/<name>/``; ``progress(spec, folder)`` after each one."""
    out = Path(out)
    folders = []
    for spec in select(tiers, names):
        folder = write_spec(spec, out / spec.name, overwrite=overwrite)
        folders.append(folder)
        if progress is not None:
            progress(spec, folder)
    return folders


def photometric_stereo(spec: CaptureSpec, n: int, *, polar_degrees: float = 35.0) -> list[Synthesized]:
    """A photometric-stereo set: ``n`` images from the spec's first camera, each lit by one directional light
    (evenly spaced on a cone of ``polar_degrees`` around the view) plus the spec's ambient.

    One capture shares one rig across its images, so each image becomes its own capture (see
    `data_synth.rigs`). Material and camera are shared; every image has its own noise stream and is normalized
    to the spec's peak on its own.
    """
    if n < 1:
        raise ValueError(f"photometric_stereo: n must be >= 1, got {n}")
    geometry = make_scene(spec.scene)
    mesh = stored_mesh(geometry)
    rig_rng, material_rng, *noise_rngs = (np.random.default_rng(s)
                                          for s in np.random.SeedSequence(spec.seed).spawn(2 + n))
    camera = cameras_for(spec.replace(views=1), geometry.radius)[0]
    material = material_for(spec, material_rng)
    noise = noise_model(spec.noise, bit_depth=spec.bit_depth, srgb=spec.srgb)
    ambient = rig_rng.uniform(0.02, 0.12) if spec.ambient is None else spec.ambient
    toward = view_direction(camera)
    captures = []
    for k in range(n):
        light = place_light("directional", direction_at(toward, polar_degrees, 360.0 * k / n), np.ones(3),
                            radius=geometry.radius)
        rig = LightRig([light], AmbientLight(intensity=np.full(3, ambient)))
        extra = {"spec": spec.name, "tier": spec.tier, "noise_level": spec.noise,
                 "photometric_stereo": [k, n]}
        captures.append(synthesize(geometry, [camera], rig, material, noise=noise, seed=noise_rngs[k],
                                   exposure=spec.exposure,
                                   peak=spec.peak if spec.clip_fraction is None else None,
                                   clip_fraction=spec.clip_fraction, shading=spec.shading,
                                   specular_model=spec.specular_model, mesh=mesh, extra=extra))
    return captures


def write_photometric_stereo(spec: CaptureSpec, n: int, out: str | Path, *, polar_degrees: float = 35.0,
                             overwrite: bool = False) -> list[Path]:
    """Write `photometric_stereo` as ``out/light_00``, ``out/light_01``, ...; returns the folders."""
    out = Path(out)
    for k in range(n):
        check_destination(out / f"light_{k:02d}", overwrite=overwrite)
    folders = []
    for k, synth in enumerate(photometric_stereo(spec, n, polar_degrees=polar_degrees)):
        synth = dataclasses.replace(synth, seed=spec.seed)
        folders.append(write_synthesized(synth, out / f"light_{k:02d}", name=f"{spec.name}_light_{k:02d}",
                                         masks=spec.masks, cameras_format=spec.cameras_format,
                                         overwrite=overwrite))
    return folders
