"""Render a scene through lightfit's own forward model, add camera noise and write a capture folder.

The mesh is rendered exactly as `lightfit.capture.read_capture` will load it (written to PLY and read back:
float32 vertices and normals; the texture through its 8-bit sRGB PNG), so a noise-free synthetic capture is
reproduced by the fit's forward model to float precision.

Rendering is ``lightfit.rasterize`` + ``lightfit.render_gbuffer`` (what ``lightfit.render`` does, keeping the
coverage mask) with ``Sensor(exposure, srgb=False)``: the clean exposed *linear* image, clipped at full scale.
`data_synth.noise` then adds shot and read noise, clips, encodes and quantizes.
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from data_synth.noise import apply_noise
from data_synth.rigs import scale_rig
from data_synth.scenes import SceneGeometry
from lightfit.capture import LightSpec, Truth, load_mesh, write_capture
from lightfit.compiler import jit
from lightfit.effects import Effects
from lightfit.raster import rasterize
from lightfit.render import render_gbuffer
from lightfit.scene import AreaLight, Camera, LightRig, Material, Mesh, Scene, with_area_samples
from lightfit.sensor import NoiseModel, Sensor, linear_to_srgb_np, srgb_to_linear_np
from lightfit.shading import shade
from lightfit.shadows import with_visibility


@dataclasses.dataclass(frozen=True, eq=False)
class Synthesized:
    """A synthetic capture in memory.

    Attributes:
        geometry: the object.
        mesh: the `lightfit.Mesh` as a reader of the capture will load it.
        cameras: one camera per image.
        rig: the true light rig (after brightness normalization).
        material: the true material.
        sensor: exposure and color space of the files (``sensor.srgb``).
        noise: the noise model applied (bit depth included).
        clean: per view, the noiseless exposed linear image ``(H, W, 3)`` float32, clipped at 1.
        images: per view, the stored image (``uint8``/``uint16`` codes or float32).
        coverage: per view, ``(H, W)`` bool: pixels covered by the mesh.
        seed: the seed the noise was drawn with (``None`` if a generator was passed).
        shading, specular_model: the shading model rendered.
        extra: JSON-compatible notes written to ``truth.json`` (spec name, tier, clipped fraction, ...).
        shadows: cast shadows as forced when rendering (``None``: derived from the mesh); the capture
            states a forced value so that the fit matches.
    """

    geometry: SceneGeometry
    mesh: Mesh
    cameras: tuple[Camera, ...]
    rig: LightRig
    material: Material
    sensor: Sensor
    noise: NoiseModel
    clean: tuple[np.ndarray, ...]
    images: tuple[np.ndarray, ...]
    coverage: tuple[np.ndarray, ...]
    seed: int | None = None
    shading: str = "pixel"
    specular_model: str = "phong"
    extra: dict = dataclasses.field(default_factory=dict)
    shadows: bool | None = None

    @property
    def clipped_fraction(self) -> float:
        """Fraction of covered pixels whose clean exposed value reaches full scale in some channel."""
        total = sum(int(c.sum()) for c in self.coverage)
        clipped = sum(int((np.max(image, axis=2) >= 1.0)[covered].sum())
                      for image, covered in zip(self.clean, self.coverage, strict=True))
        return clipped / max(total, 1)

    def truth(self) -> Truth:
        extra = dict(self.extra)
        extra.setdefault("clipped_fraction", round(self.clipped_fraction, 6))
        extra.setdefault("exposure", float(self.sensor.exposure))
        return Truth(rig=self.rig, material=self.material, noise=self.noise, seed=self.seed,
                     scene=self.geometry.name, extra=extra)


def stored_texture(texture: np.ndarray) -> np.ndarray:
    """A linear texture as it comes back from its 8-bit sRGB PNG."""
    codes = np.rint(linear_to_srgb_np(np.clip(texture, 0.0, 1.0)) * 255.0)
    return srgb_to_linear_np(codes / 255.0)


def stored_mesh(geometry: SceneGeometry) -> Mesh:
    """The `lightfit.Mesh` a reader gets from the capture's ``mesh.ply`` (and ``texture.png``)."""
    import trimesh

    texture = None if geometry.texture is None else stored_texture(geometry.texture)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "mesh.ply"
        data = trimesh.exchange.ply.export_ply(geometry.mesh, encoding="binary", vertex_normal=True)
        path.write_bytes(data)
        return load_mesh(path, texture=texture)


#: Relative irradiance error of the area-light grid the photos are rendered with (`area_samples_for`).
TRUTH_AREA_TOLERANCE = 1e-3


def _effects(scene: Scene, shading: str, specular_model: str, shadows: bool | None = None) -> Effects:
    return Effects.of(scene, shading=shading, specular_model=specular_model, shadows=shadows)


# One compiled program per G-buffer shape (called op by op, the shader compiled ~40 small XLA programs).
_shade = jit(shade, static_argnames=("effects",))


def _gbuffer(mesh: Mesh, camera: Camera, rig: LightRig, effects: Effects):
    """The camera's G-buffer, with the rig's visibility when the effects call for cast shadows."""
    gbuffer = rasterize(mesh, camera)
    if effects.shadows:
        gbuffer = with_visibility(gbuffer, mesh, rig, vertices=effects.shading == "vertex")
    return gbuffer


def gbuffers_for(mesh: Mesh, cameras: Sequence[Camera], rig: LightRig, material: Material, *,
                 shading: str = "pixel", specular_model: str = "phong", shadows: bool | None = None) -> list:
    """Each camera's G-buffer, with the rig's visibility when the effects call for cast shadows. The
    visibility depends on the lights' geometry only, so the G-buffers serve the rig at any intensity
    (`normalize_brightness`, then `render_clean` of the rescaled rig: the shadow rays are cast once)."""
    effects = _effects(Scene(mesh, material, rig=rig), shading, specular_model, shadows)
    return [_gbuffer(mesh, camera, rig, effects) for camera in cameras]


def normalize_brightness(mesh: Mesh, cameras: Sequence[Camera], rig: LightRig, material: Material, *,
                         exposure: float = 1.0, peak: float | None = None, clip_fraction: float | None = None,
                         shading: str = "pixel", specular_model: str = "phong",
                         shadows: bool | None = None, gbuffers: Sequence | None = None) -> LightRig:
    """Scale every intensity of ``rig`` so that the brightest covered pixel of all views reaches ``peak`` (of
    full scale, after exposure), or so that a fraction ``clip_fraction`` of the covered pixels is clipped.
    ``gbuffers``: the cameras' `gbuffers_for` this mesh, rig geometry and effects (default: made here)."""
    if (peak is None) == (clip_fraction is None):
        raise ValueError("normalize_brightness: give exactly one of peak and clip_fraction")
    effects = _effects(Scene(mesh, material, rig=rig), shading, specular_model, shadows)
    if gbuffers is None:
        gbuffers = gbuffers_for(mesh, cameras, rig, material, shading=shading, specular_model=specular_model,
                                shadows=shadows)
    values = []
    for gbuffer in gbuffers:
        radiance = np.asarray(_shade(gbuffer, rig, material, effects), np.float64) * exposure
        values.append(radiance.max(axis=2)[np.asarray(gbuffer.mask)])
    values = np.concatenate(values)
    if values.size == 0 or values.max() <= 0:
        raise ValueError("normalize_brightness: no camera sees a lit pixel")
    reference = values.max() / peak if peak is not None else np.quantile(values, 1.0 - clip_fraction)
    if reference <= 0:
        raise ValueError("normalize_brightness: too many dark pixels to clip that fraction")
    return scale_rig(rig, 1.0 / float(reference))


def render_clean(mesh: Mesh, cameras: Sequence[Camera], rig: LightRig, material: Material, *,
                 exposure: float = 1.0, shading: str = "pixel", specular_model: str = "phong",
                 shadows: bool | None = None, gbuffers: Sequence | None = None
                 ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Noiseless exposed linear images ``(H, W, 3)`` float32 (clipped at 1) and coverage masks, per camera.

    ``shadows``: render cast shadows (default: when the mesh calls for them, `lightfit.effects.shadows_for`).
    ``gbuffers``: the cameras' `gbuffers_for` this mesh, rig geometry and effects (default: made here).
    """
    scene = Scene(mesh, material, rig=rig)
    effects = _effects(scene, shading, specular_model, shadows)
    sensor = Sensor(exposure=exposure, srgb=False)
    if gbuffers is None:
        gbuffers = gbuffers_for(mesh, cameras, rig, material, shading=shading, specular_model=specular_model,
                                shadows=shadows)
    images, coverage = [], []
    for gbuffer in gbuffers:
        images.append(np.asarray(render_gbuffer(gbuffer, rig, material, sensor, effects), np.float32))
        coverage.append(np.asarray(gbuffer.mask))
    return images, coverage


def synthesize(geometry: SceneGeometry, cameras: Sequence[Camera], rig: LightRig, material: Material, *,
               noise: NoiseModel, seed: int | np.random.Generator = 0, exposure: float = 1.0,
               peak: float | None = 0.85, clip_fraction: float | None = None, shading: str = "pixel",
               specular_model: str = "phong", mesh: Mesh | None = None,
               extra: dict | None = None, shadows: bool | None = None) -> Synthesized:
    """Render ``geometry`` lit by ``rig`` from every camera, normalize the brightness, add noise.

    Args:
        geometry: the object.
        cameras: one camera per image.
        rig: the lights; their intensities are rescaled (see `normalize_brightness`) unless ``peak`` and
            ``clip_fraction`` are both ``None``.
        material: the material rendered.
        noise: the camera noise and file encoding.
        seed: seed (or generator) of the noise draws.
        exposure: the sensor exposure written to the capture.
        peak, clip_fraction: the brightness target (peak wins if both given).
        shading, specular_model: the shading model.
        mesh: the `lightfit.Mesh` to render (default `stored_mesh(geometry)`; pass it to save the round trip).
        extra: notes for ``truth.json``.
        shadows: render cast shadows; default on for a non-convex mesh or several objects.
    """
    mesh = stored_mesh(geometry) if mesh is None else mesh
    cameras = tuple(cameras)
    # Area lights: the photos are rendered with a grid fine enough for TRUTH_AREA_TOLERANCE, the capture
    # states the grid for the default tolerance (the fit's model): fits are tested against a better truth
    # than their own approximation.
    vertices = np.asarray(mesh.vertices)
    model_samples = [light.samples_per_side if light.kind == "area" else None
                     for light in with_area_samples(rig, vertices).lights]
    rig = with_area_samples(rig, vertices, tolerance=TRUTH_AREA_TOLERANCE)
    looks = dict(shading=shading, specular_model=specular_model, shadows=shadows)
    gbuffers = gbuffers_for(mesh, cameras, rig, material, **looks)  # rasterized and shadow-traced once
    if peak is not None or clip_fraction is not None:
        rig = normalize_brightness(mesh, cameras, rig, material, exposure=exposure, peak=peak,
                                   clip_fraction=None if peak is not None else clip_fraction,
                                   gbuffers=gbuffers, **looks)
    clean, coverage = render_clean(mesh, cameras, rig, material, exposure=exposure, gbuffers=gbuffers,
                                   **looks)
    extra = dict(extra or {})
    if any(n is not None for n in model_samples):  # the grid the photos were rendered with, per light
        extra["render_area_samples"] = [light.samples_per_side if light.kind == "area" else None
                                        for light in rig.lights]
    rig = LightRig([light if n is None else AreaLight(light.center, light.normal, light.size, light.intensity,
                                                      samples_per_side=n)
                    for light, n in zip(rig.lights, model_samples, strict=True)], rig.ambient,
                   rig.environment)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    images = [apply_noise(image, noise, rng) for image in clean]
    return Synthesized(geometry=geometry, mesh=mesh, cameras=cameras, rig=rig, material=material,
                       sensor=Sensor(exposure=exposure, srgb=noise.srgb), noise=noise, clean=tuple(clean),
                       images=tuple(images), coverage=tuple(coverage),
                       seed=None if isinstance(seed, np.random.Generator) else int(seed), shading=shading,
                       specular_model=specular_model, extra=extra, shadows=shadows)


def write_synthesized(synth: Synthesized, out: str | Path, *, name: str | None = None, masks: bool = False,
                      fit_shininess: bool = True, fit_ks: bool = False, cameras_format: str = "scene",
                      overwrite: bool = False) -> Path:
    """Write ``synth`` as a capture folder with its ``truth.json``.

    The rig to fit has the true rig's kinds and an ambient term (or, when the true rig has an SH environment,
    an environment of its order instead), without initial guesses (the fit must find them). ``masks=True``
    also writes the coverage masks. The noise calibration is recorded in ``scene.json``.
    """
    rig_spec = [LightSpec(light.kind, None, getattr(light, "samples_per_side", 4))
                for light in synth.rig.lights]
    return write_capture(
        out, mesh=synth.geometry.mesh, material=synth.material, cameras=synth.cameras, images=synth.images,
        masks=list(synth.coverage) if masks else None, rig_spec=rig_spec,
        ambient=synth.rig.environment is None, environment=synth.rig.environment_order, sensor=synth.sensor,
        noise=synth.noise,
        texture=None if synth.geometry.texture is None else stored_texture(synth.geometry.texture),
        fit_shininess=fit_shininess, fit_ks=fit_ks, shading=synth.shading,
        specular_model=synth.specular_model, cameras_format=cameras_format, name=name or synth.geometry.name,
        truth=synth.truth(), overwrite=overwrite, shadows=synth.shadows)
