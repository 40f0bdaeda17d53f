"""The capture format's types: `Capture`, `View`, `LightSpec`, `Truth`, `CaptureError` and the format's
constants. No file I/O here."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from lightfit.effects import Effects, shadows_for
from lightfit.raster import GBuffer, gbuffer_from_normal_map, rasterize
from lightfit.scene import (
    DEFAULT_AREA_SAMPLES,
    LIGHT_KINDS,
    AmbientLight,
    Camera,
    Light,
    LightRig,
    Material,
    Mesh,
    Scene,
    SHLight,
)
from lightfit.sensor import NoiseModel, Sensor, srgb_to_linear_np

FORMAT_VERSION = 1
SCENE_FILE = "scene.json"
TRUTH_FILE = "truth.json"
SHADING_MODES = ("pixel", "vertex")
SPECULAR_MODELS = ("phong", "blinn")
COLOR_SPACES = ("srgb", "linear")
BIT_DEPTHS = (8, 16, 32)


class CaptureError(ValueError):
    """A capture folder that cannot be read or written; the message names the file, the field and what was
    expected."""


# ------------------------------------------------------------------------------------------ data classes


@dataclasses.dataclass(frozen=True, eq=False)
class View:
    """One photograph and the camera that took it.

    Attributes:
        name: a short unique name (the image file's stem, e.g. ``"view_000"``).
        camera: the OpenCV pinhole camera; ``camera.width x camera.height`` is the image size.
        pixels: ``(H, W, 3)`` float32 stored values in ``[0, 1]`` (code / max code for integer files),
            *encoded as stored*: sRGB-encoded when the capture's sensor is sRGB. See `Capture.linear_pixels`.
        mask: ``(H, W)`` bool, True where the pixel may be used, or ``None`` (use every pixel).
        saturated: ``(H, W)`` bool, True where any channel sits at the top code (``>= 1.0`` for float files);
            a fit should leave these pixels out.
        file: the image path relative to the capture folder.
        mask_file: the mask path relative to the capture folder, or ``None``.
    """

    name: str
    camera: Camera
    pixels: np.ndarray
    mask: np.ndarray | None
    saturated: np.ndarray
    file: str = ""
    mask_file: str | None = None

    @property
    def usable(self) -> np.ndarray:
        """``(H, W)`` bool: inside the mask (everywhere without one) and not saturated."""
        mask = np.ones(self.saturated.shape, bool) if self.mask is None else self.mask
        return mask & ~self.saturated


@dataclasses.dataclass(frozen=True, eq=False)
class NormalMap:
    """Geometry as a per-pixel normal map on one camera's pixel grid, instead of a mesh.

    Attributes:
        camera: the camera the maps are seen by; every image of the capture is taken by it.
        normals: ``(H, W, 3)`` world-space unit normals pointing outward (zero off the object).
        mask: ``(H, W)`` bool, True on the object.
        depth: optional ``(H, W)`` camera-space ``z`` of the surface.
        position: optional ``(H, W, 3)`` world positions.
        files: the files' paths relative to the capture folder, by field (``normals``, ``mask``, ...).
    """

    camera: Camera
    normals: np.ndarray
    mask: np.ndarray
    depth: np.ndarray | None = None
    position: np.ndarray | None = None
    files: dict = dataclasses.field(default_factory=dict)

    def gbuffer(self) -> GBuffer:
        """The ``(H, W)`` `GBuffer` of the maps (`lightfit.raster.gbuffer_from_normal_map`)."""
        return gbuffer_from_normal_map(self.camera, self.normals, self.mask, depth=self.depth,
                                       position=self.position)


@dataclasses.dataclass(frozen=True, eq=False)
class LightSpec:
    """One light of the rig to fit: its kind, an optional initial guess and, for area lights, the static
    sample grid.

    Attributes:
        kind: ``"directional"``, ``"point"`` or ``"area"``.
        init: an initial guess of that kind, or ``None``.
        samples_per_side: area lights only: the integration grid (static structure of the rig).
    """

    kind: str
    init: Light | None = None
    samples_per_side: int = DEFAULT_AREA_SAMPLES

    def __post_init__(self):
        if self.kind not in LIGHT_KINDS:
            raise CaptureError(f"light spec: unknown light kind {self.kind!r}; "
                               f"expected one of {sorted(LIGHT_KINDS)}")
        if self.init is not None and self.init.kind != self.kind:
            raise CaptureError(f"light spec: a {self.kind} light cannot start from a {self.init.kind} guess")


@dataclasses.dataclass(frozen=True, eq=False)
class Capture:
    """A capture folder, read and validated: what `lightfit fit` consumes.

    Attributes:
        root: the folder.
        mesh: the object, world space (with its texture, if any); ``None`` when the geometry is a normal map.
        material: the known material; ``material.shininess`` is the initial value when it is fitted.
        rig_spec: the lights to fit, in order (kind, optional initial guess).
        ambient: whether the rig has an ambient term to fit.
        initial_ambient: the ambient initial guess, or ``None``.
        fit_shininess, fit_ks, fit_albedo_scale: which material quantities are free in the fit.
        shading: ``"pixel"`` or ``"vertex"``.
        specular_model: ``"phong"`` or ``"blinn"``.
        sensor: exposure and encoding (``sensor.srgb`` is the file's color space).
        noise: the known noise calibration and file encoding (``bit_depth``, ``srgb``, ``gain``,
            ``read_sigma``).
        views: the photographs, in ``scene.json`` order.
        name: an optional scene name.
        shadows: ``scene.json``'s optional ``"shadows"`` (true / false): force cast shadows on or off; absent
            (``None``), they are traced for a non-convex mesh or several objects.
        environment: the SH order (0, 1, 2) of an environment to fit (``rig.environment.order``), or
            ``None``. With one, the constant ambient is not fitted (it is the environment's band 0).
        initial_environment: its initial coefficients, or ``None``.
        normal_map: the geometry as a `NormalMap` (``mesh`` is then ``None``), or ``None``.
        per_image_lights: every image has its own rig of ``rig_spec`` (photometric stereo: one light per
            photo, material shared) instead of one rig shared by all images (``rig.per_image`` in scene.json).
    """

    root: Path
    mesh: Mesh | None
    material: Material
    rig_spec: tuple[LightSpec, ...]
    ambient: bool
    views: tuple[View, ...]
    sensor: Sensor = dataclasses.field(default_factory=Sensor)
    noise: NoiseModel = dataclasses.field(default_factory=NoiseModel)
    initial_ambient: AmbientLight | None = None
    fit_shininess: bool = True
    fit_ks: bool = False
    fit_albedo_scale: bool = False
    shading: str = "pixel"
    specular_model: str = "phong"
    name: str | None = None
    shadows: bool | None = None
    environment: int | None = None
    initial_environment: SHLight | None = None
    normal_map: NormalMap | None = None
    per_image_lights: bool = False

    @property
    def albedo_source(self) -> str:
        """Where the per-point albedo multiplier comes from (`Mesh.albedo_source`; ``"constant"`` for a
        normal map)."""
        return self.mesh.albedo_source if self.mesh is not None else "constant"

    def gbuffer(self, view: View | int) -> GBuffer:
        """The ``(H, W)`` `GBuffer` a view sees: the mesh rasterized, or the normal map read as it is."""
        view = self.views[view] if isinstance(view, int) else view
        if self.normal_map is not None:
            return self.normal_map.gbuffer()
        return rasterize(self.mesh, view.camera)

    @property
    def rig_kinds(self) -> tuple[str, ...]:
        """The kinds of the lights to fit, in order."""
        return tuple(spec.kind for spec in self.rig_spec)

    @property
    def initial_rig(self) -> LightRig | None:
        """The initial guess as a rig when *every* light has one (ambient defaults to zero), else ``None``."""
        if any(spec.init is None for spec in self.rig_spec):
            return None
        environment = self.initial_environment
        if environment is None and self.environment is not None:
            environment = SHLight.zeros(self.environment)
        return LightRig([spec.init for spec in self.rig_spec], self.initial_ambient, environment)

    @property
    def cameras(self) -> tuple[Camera, ...]:
        return tuple(view.camera for view in self.views)

    def scene(self, rig: LightRig) -> Scene:
        """The scene to render: this capture's mesh and material lit by ``rig`` (mesh captures only; shade
        `gbuffer` for a normal map)."""
        if self.mesh is None:
            raise CaptureError(f"{self.root / SCENE_FILE}: a normal-map capture has no mesh to make a scene "
                               "of; shade capture.gbuffer(view) instead")
        if rig.kinds != self.rig_kinds:
            raise CaptureError(f"{self.root / SCENE_FILE}: rig: the capture fits lights {self.rig_kinds}, "
                               f"got a rig of {rig.kinds}")
        return Scene(self.mesh, self.material, rig=rig)

    def effects(self) -> Effects:
        """The terms a fit of this capture traces.

        Unlike ``Effects.of(scene)`` this does not look at light values: ambient is traced whenever the rig
        has an ambient term (and ``ka`` is not zero), specular whenever ``ks > 0`` or ``ks`` is fitted.
        """
        ka = np.asarray(self.material.ka)
        ks = np.asarray(self.material.ks)
        ambient = bool(self.ambient and np.any(ka > 0))
        if self.environment is not None:  # the ambient is held (gauge): traced only when it is not zero
            initial = self.initial_ambient
            ambient = bool(initial is not None and np.any(ka * np.asarray(initial.intensity) != 0))
        return Effects(light_kinds=self.rig_kinds, ambient=ambient,
                       specular=bool(self.fit_ks or np.any(ks > 0)), specular_model=self.specular_model,
                       shading=self.shading, albedo=self.albedo_source,
                       shadows=False if self.mesh is None else shadows_for(self.mesh, self.shadows),
                       environment=self.environment)

    def linear_pixels(self, view: View | int) -> np.ndarray:
        """A view's pixels as linear sensor values ``(H, W, 3)`` float32: sRGB decoded when the file is sRGB.

        These are ``exposure * radiance`` (clipped, noisy); the exposure stays in `sensor`.
        """
        view = self.views[view] if isinstance(view, int) else view
        if self.sensor.srgb:
            return srgb_to_linear_np(view.pixels).astype(np.float32)
        return view.pixels


@dataclasses.dataclass(frozen=True, eq=False)
class Truth:
    """What data_synth knows about a synthetic capture (``truth.json``); for tests and benchmarks only.

    Attributes:
        rig: the true lights, ambient included.
        material: the true material (``ks``, ``shininess`` as rendered).
        noise: the noise model applied.
        seed: the random seed, or ``None``.
        scene: the scene's name (``"sphere"``, ``"torus"``, ...).
        extra: anything else data_synth records (tier, spec name, clipped fraction, ...), JSON-compatible.
    """

    rig: LightRig
    material: Material
    noise: NoiseModel
    seed: int | None = None
    scene: str = ""
    extra: dict = dataclasses.field(default_factory=dict)
