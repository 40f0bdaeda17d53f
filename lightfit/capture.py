"""Capture folders (``format_version`` 1): the one reader, the one writer, and JSON for lights and materials.

A capture folder holds everything a fit needs about one object: its mesh, its known material, the light rig to
fit (kinds and counts, optional initial guesses), the sensor (color space, bit depth, exposure, optional noise
calibration) and its photographs with their cameras. The format is described field by field in
"The capture folder" in README.md; in short::

    capture/
      scene.json          the description (required)
      mesh.ply            any mesh trimesh reads: .obj .ply .stl .glb ...
      texture.png         optional sRGB 8-bit albedo texture (needs mesh UVs)
      images/view_000.png 8/16-bit PNG (sRGB unless the sensor is linear) or float32 EXR/TIFF (linear)
      masks/view_000.png  optional 8-bit masks, nonzero = use the pixel
      transforms.json     optional NeRF-style cameras instead of per-image cameras in scene.json
      truth.json          written by data_synth only: the true rig, for tests and benchmarks

Every problem with a capture raises `CaptureError` (a ``ValueError``) whose message names the file, the JSON
path of the field and what was expected, e.g.
``scene.json: images[2].camera.K: expected a 3x3 array of numbers, got [[1, 2]]``. Values are validated here,
where data enters the library; nothing downstream (and nothing inside ``jit``) checks them again.

File paths inside ``scene.json`` are relative to the folder; absolute paths and paths that leave the folder
(``..``, or a symbolic link pointing outside) are refused.

Images are read and written with OpenCV (BGR on disk, RGB here). OpenEXR support is enabled through
``OPENCV_IO_ENABLE_OPENEXR`` when this module is imported before OpenCV reads its first EXR; OpenCV builds
without OpenEXR (some pip wheels) read and write linear float32 TIFF instead, which this module treats the
same.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # must be set before OpenCV opens its first EXR

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from lightfit.effects import Effects  # noqa: E402
from lightfit.scene import (  # noqa: E402
    LIGHT_KINDS,
    AmbientLight,
    AreaLight,
    Camera,
    DirectionalLight,
    InvalidSceneError,
    Light,
    LightRig,
    Material,
    Mesh,
    PointLight,
    Scene,
)
from lightfit.sensor import NoiseModel, Sensor, linear_to_srgb_np, srgb_to_linear_np  # noqa: E402

FORMAT_VERSION = 1
SCENE_FILE = "scene.json"
TRUTH_FILE = "truth.json"
_SHADING_MODES = ("pixel", "vertex")
_SPECULAR_MODELS = ("phong", "blinn")
_COLOR_SPACES = ("srgb", "linear")
_BIT_DEPTHS = (8, 16, 32)
_DEFAULT_AREA_SAMPLES = 4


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
    samples_per_side: int = _DEFAULT_AREA_SAMPLES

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
        mesh: the object, world space (with its texture, if any).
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
    """

    root: Path
    mesh: Mesh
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

    @property
    def rig_kinds(self) -> tuple[str, ...]:
        """The kinds of the lights to fit, in order."""
        return tuple(spec.kind for spec in self.rig_spec)

    @property
    def initial_rig(self) -> LightRig | None:
        """The initial guess as a rig when *every* light has one (ambient defaults to zero), else ``None``."""
        if any(spec.init is None for spec in self.rig_spec):
            return None
        return LightRig([spec.init for spec in self.rig_spec], self.initial_ambient)

    @property
    def cameras(self) -> tuple[Camera, ...]:
        return tuple(view.camera for view in self.views)

    def scene(self, rig: LightRig) -> Scene:
        """The scene to render: this capture's mesh and material lit by ``rig``."""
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
        return Effects(light_kinds=self.rig_kinds, ambient=bool(self.ambient and np.any(ka > 0)),
                       specular=bool(self.fit_ks or np.any(ks > 0)), specular_model=self.specular_model,
                       shading=self.shading, albedo=self.mesh.albedo_source)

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


# --------------------------------------------------------------------------------------- JSON navigation


def _show(value: Any, limit: int = 60) -> str:
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


class _Node:
    """A JSON value with its file and JSON path, for error messages that say exactly where a problem is."""

    __slots__ = ("value", "path", "file")

    def __init__(self, value: Any, path: str, file: str):
        self.value, self.path, self.file = value, path, file

    def error(self, message: str) -> CaptureError:
        where = f"{self.file}: {self.path}" if self.path else self.file
        return CaptureError(f"{where}: {message}")

    def expected(self, what: str) -> CaptureError:
        return self.error(f"expected {what}, got {_show(self.value)}")

    def _child_path(self, key: str | int) -> str:
        if isinstance(key, int):
            return f"{self.path}[{key}]"
        return f"{self.path}.{key}" if self.path else key

    def obj(self) -> dict:
        if not isinstance(self.value, dict):
            raise self.expected("an object")
        return self.value

    def has(self, key: str) -> bool:
        return key in self.obj()

    def get(self, key: str) -> _Node | None:
        value = self.obj()
        return _Node(value[key], self._child_path(key), self.file) if key in value else None

    def __getitem__(self, key: str) -> _Node:
        node = self.get(key)
        if node is None:
            raise _Node(None, self._child_path(key), self.file).error("required field is missing")
        return node

    def items(self) -> list[_Node]:
        if not isinstance(self.value, list):
            raise self.expected("an array")
        return [_Node(v, self._child_path(i), self.file) for i, v in enumerate(self.value)]

    def check_keys(self, allowed: Sequence[str]) -> None:
        unknown = sorted(set(self.obj()) - set(allowed))
        if unknown:
            raise _Node(None, self._child_path(unknown[0]), self.file).error(
                f"unknown field; expected one of {sorted(allowed)}")

    def string(self) -> str:
        if not isinstance(self.value, str):
            raise self.expected("a string")
        return self.value

    def choice(self, options: Sequence[str]) -> str:
        if self.value not in options:
            raise self.expected("one of " + ", ".join(repr(o) for o in options))
        return self.value

    def boolean(self) -> bool:
        if not isinstance(self.value, bool):
            raise self.expected("true or false")
        return self.value

    def integer(self, minimum: int | None = None) -> int:
        value = self.value
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool) or (minimum is not None and value < minimum):
            raise self.expected("an integer" + (f" >= {minimum}" if minimum is not None else ""))
        return value

    def number(self, *, positive: bool = False, nonnegative: bool = False) -> float:
        value = self.value
        ok = _is_number(value) and math.isfinite(value)
        ok = ok and not (positive and value <= 0) and not (nonnegative and value < 0)
        if not ok:
            condition = " > 0" if positive else " >= 0" if nonnegative else ""
            raise self.expected(f"a finite number{condition}")
        return float(value)

    def array(self, shape: tuple[int, ...], *, nonnegative: bool = False) -> np.ndarray:
        what = ("a number" if not shape else f"an array of {shape[0]} numbers" if len(shape) == 1
                else "a " + "x".join(map(str, shape)) + " array of numbers")
        try:
            array = np.array(self.value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.expected(what) from None
        if array.shape != shape or not _all_numbers(self.value):
            raise self.expected(what)
        if not np.all(np.isfinite(array)):
            raise self.expected(what.replace("numbers", "finite numbers"))
        if nonnegative and np.any(array < 0):
            raise self.expected(what.replace("numbers", "numbers >= 0"))
        return array

    def rgb(self, *, nonnegative: bool = True) -> np.ndarray:
        """A number (gray) or an ``[r, g, b]`` triple."""
        if _is_number(self.value):
            return np.full(3, self.number(nonnegative=nonnegative))
        try:
            return self.array((3,), nonnegative=nonnegative)
        except CaptureError:
            condition = " >= 0" if nonnegative else ""
            raise self.expected(f"a number or an [r, g, b] array of finite numbers{condition}") from None

    def direction(self) -> np.ndarray:
        vector = self.array((3,))
        if np.linalg.norm(vector) == 0:
            raise self.expected("a non-zero 3-vector")
        return vector


def _all_numbers(value: Any) -> bool:
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return _is_number(value)


def _load_json(path: Path, label: str) -> Any:
    if not path.is_file():
        raise CaptureError(f"{label}: file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise CaptureError(f"{label}: cannot read the file ({error})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise CaptureError(
            f"{label}: invalid JSON at line {error.lineno}, column {error.colno}: {error.msg}") from None


# ----------------------------------------------------------------------------------------- JSON of lights


def _floats(x) -> list:
    """Plain floats, shape kept (nested lists). float32 values are written in their shortest form (``0.8``,
    not ``0.800000011920929``), which still parses back to the very same float32."""
    array = np.asarray(x)
    if array.dtype == np.float32:
        shortest = [float(str(value)) for value in array.reshape(-1)]  # str(np.float32): shortest round trip
        return np.array(shortest, dtype=np.float64).reshape(array.shape).tolist()
    return np.asarray(array, dtype=np.float64).tolist()


def light_to_json(light: Light | AmbientLight) -> dict:
    """A light as a JSON-compatible dict with its ``kind`` and parameters (plain floats; float32 values
    round-trip exactly). Ambient lights have kind ``"ambient"``."""
    if isinstance(light, AmbientLight):
        return {"kind": "ambient", "intensity": _floats(light.intensity)}
    if isinstance(light, DirectionalLight):
        return {"kind": "directional", "direction": _floats(light.direction),
                "intensity": _floats(light.intensity)}
    if isinstance(light, PointLight):
        return {"kind": "point", "position": _floats(light.position), "intensity": _floats(light.intensity),
                "attenuation": _floats(light.attenuation)}
    if isinstance(light, AreaLight):
        return {"kind": "area", "center": _floats(light.center), "normal": _floats(light.normal),
                "size": _floats(light.size), "intensity": _floats(light.intensity),
                "samples_per_side": int(light.samples_per_side)}
    raise TypeError(f"light_to_json: expected a lightfit light, got {type(light).__name__}")


_LIGHT_FIELDS = {
    "ambient": ("kind", "intensity"),
    "directional": ("kind", "direction", "intensity"),
    "point": ("kind", "position", "intensity", "attenuation"),
    "area": ("kind", "center", "normal", "size", "intensity", "samples_per_side"),
}


def _light_from_node(node: _Node, kind: str | None = None, *, samples_per_side: int | None = None
                     ) -> Light | AmbientLight:
    node.obj()
    if kind is None:
        kind = node["kind"].choice(tuple(_LIGHT_FIELDS))
    elif node.has("kind") and node["kind"].value != kind:
        raise node["kind"].expected(repr(kind))
    if kind not in _LIGHT_FIELDS:
        raise node.error(f"unknown light kind {kind!r}; expected one of {sorted(LIGHT_KINDS)}")
    node.check_keys(_LIGHT_FIELDS[kind])
    intensity = node["intensity"].rgb() if node.has("intensity") else np.ones(3)
    if kind == "ambient":
        return AmbientLight(intensity=intensity)
    if kind == "directional":
        return DirectionalLight(direction=node["direction"].direction(), intensity=intensity)
    if kind == "point":
        attenuation = np.array([0.0, 0.0, 1.0])
        if node.has("attenuation"):
            attenuation = node["attenuation"].array((3,), nonnegative=True)
            if not np.any(attenuation > 0):
                raise node["attenuation"].expected("(c, l, q) >= 0, not all zero")
        return PointLight(position=node["position"].array((3,)), intensity=intensity, attenuation=attenuation)
    size = node["size"].array((2,), nonnegative=True) if node.has("size") else np.ones(2)
    if np.any(size <= 0):
        raise node["size"].expected("two side lengths > 0")
    samples = node["samples_per_side"].integer(minimum=1) if node.has("samples_per_side") else None
    if samples is not None and samples_per_side is not None and samples != samples_per_side:
        raise node["samples_per_side"].error(
            f"the rig says samples_per_side {samples_per_side}, the init {samples}")
    samples = samples or samples_per_side or _DEFAULT_AREA_SAMPLES
    return AreaLight(center=node["center"].array((3,)), normal=node["normal"].direction(), size=size,
                     intensity=intensity, samples_per_side=samples)


def light_from_json(data: dict, *, kind: str | None = None, file: str = "<json>", path: str = "light"
                    ) -> Light | AmbientLight:
    """The inverse of `light_to_json`. ``kind`` (if given) is the expected kind and the ``"kind"`` key may be
    omitted. Missing ``intensity`` is 1, missing point ``attenuation`` is inverse-square ``(0, 0, 1)``,
    missing area ``size`` is ``(1, 1)``.

    Raises:
        CaptureError: naming ``file`` and the JSON path (``path`` is the path of ``data`` itself).
    """
    return _light_from_node(_Node(data, path, file), kind)


def rig_to_json(rig: LightRig) -> dict:
    """``{"ambient": {"intensity": [r, g, b]}, "lights": [light_to_json(light), ...]}``."""
    return {"ambient": {"intensity": _floats(rig.ambient.intensity)},
            "lights": [light_to_json(light) for light in rig.lights]}


def _rig_from_node(node: _Node) -> LightRig:
    node.check_keys(("ambient", "lights"))
    ambient = None
    if node.has("ambient"):
        ambient = _light_from_node(node["ambient"], "ambient")
    lights_node = node.get("lights")
    lights = []
    for item in [] if lights_node is None else lights_node.items():
        light = _light_from_node(item)
        if isinstance(light, AmbientLight):
            raise item["kind"].error("an ambient light belongs in rig.ambient, not in rig.lights")
        lights.append(light)
    return LightRig(lights, ambient)


def rig_from_json(data: dict, *, file: str = "<json>", path: str = "rig") -> LightRig:
    """The inverse of `rig_to_json`; raises `CaptureError` naming ``file`` and the JSON path."""
    return _rig_from_node(_Node(data, path, file))


def material_to_json(material: Material) -> dict:
    """``{"ka": [...], "kd": [...], "ks": [...], "shininess": n}``."""
    return {"ka": _floats(material.ka), "kd": _floats(material.kd), "ks": _floats(material.ks),
            "shininess": float(material.shininess)}


def _material_from_node(node: _Node) -> Material:
    node.check_keys(("ka", "kd", "ks", "shininess"))
    ka = node["ka"].rgb() if node.has("ka") else np.ones(3)
    kd = node["kd"].rgb()
    ks = node["ks"].rgb() if node.has("ks") else np.zeros(3)
    shininess = node["shininess"].number(positive=True) if node.has("shininess") else 1.0
    return Material(ka=ka, kd=kd, ks=ks, shininess=shininess)


def material_from_json(data: dict, *, file: str = "<json>", path: str = "material") -> Material:
    """The inverse of `material_to_json` (``ka`` defaults to 1, ``ks`` to 0, ``shininess`` to 1)."""
    return _material_from_node(_Node(data, path, file))


def camera_to_json(camera: Camera) -> dict:
    """``{"K": 3x3, "R": 3x3, "t": [x, y, z], "width": W, "height": H}`` (OpenCV convention)."""
    return {"K": _floats(camera.K), "R": _floats(camera.R), "t": _floats(camera.t),
            "width": int(camera.width), "height": int(camera.height)}


def _camera_from_node(node: _Node) -> Camera:
    node.check_keys(("K", "R", "t", "width", "height"))
    K = node["K"].array((3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise node["K"].expected("intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    R = node["R"].array((3, 3))
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise node["R"].expected("a rotation matrix (R R^T = I, det R = +1)")
    t = node["t"].array((3,))
    width, height = node["width"].integer(minimum=1), node["height"].integer(minimum=1)
    return Camera(K=K, R=R, t=t, width=width, height=height)


def camera_from_json(data: dict, *, file: str = "<json>", path: str = "camera") -> Camera:
    """The inverse of `camera_to_json`; checks ``K``'s form and that ``R`` is a rotation."""
    return _camera_from_node(_Node(data, path, file))


def camera_to_opengl(camera: Camera) -> np.ndarray:
    """The ``(4, 4)`` OpenGL/NeRF camera-to-world matrix of an OpenCV camera (inverse of
    ``Camera.from_opengl``'s pose)."""
    R = np.asarray(camera.R, np.float64)
    t = np.asarray(camera.t, np.float64)
    c2w = np.eye(4)
    c2w[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])
    c2w[:3, 3] = -R.T @ t
    return c2w


def dumps_json(data: Any, indent: int = 2) -> str:
    """JSON text with objects indented and arrays of numbers (vectors, matrices) kept on one line."""

    def flat(value) -> bool:
        return not isinstance(value, (dict, list)) or (
            isinstance(value, list) and all(not isinstance(v, dict) and flat(v) for v in value))

    def dump(value, level: int) -> str:
        if isinstance(value, dict) and value:
            pad = " " * (indent * (level + 1))
            items = [f"{pad}{json.dumps(str(k))}: {dump(v, level + 1)}" for k, v in value.items()]
            return "{\n" + ",\n".join(items) + "\n" + " " * (indent * level) + "}"
        if isinstance(value, list) and value and not flat(value):
            pad = " " * (indent * (level + 1))
            items = ",\n".join(pad + dump(v, level + 1) for v in value)
            return "[\n" + items + "\n" + " " * (indent * level) + "]"
        return json.dumps(value, separators=(", ", ": "), allow_nan=False)

    return dump(data, 0) + "\n"


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write JSON (`dumps_json`) atomically: to a temporary file in the same folder, renamed over ``path``."""
    path = Path(path)
    text = dumps_json(data)
    handle, temp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(text)
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise
    return path


# --------------------------------------------------------------------------------------------- file paths


def _inside(node: _Node, root: Path, base: Path | None = None) -> tuple[Path, str]:
    """Resolve a relative file path from ``node`` against ``base`` (default ``root``); refuse escapes.

    Returns the full path and the path relative to ``root`` (POSIX form).
    """
    text = node.string()
    if not text.strip():
        raise node.expected("a relative file path")
    posix = PurePosixPath(text.replace("\\", "/"))
    if posix.is_absolute() or PureWindowsPath(text).drive or ".." in posix.parts:
        raise node.error(f"refusing path {text!r}: file paths must be relative and stay inside the capture "
                         "folder (no '..', not absolute)")
    base = root if base is None else base
    full = base / Path(*posix.parts)
    try:
        relative = full.resolve().relative_to(root.resolve())
    except ValueError:
        raise node.error(f"refusing path {text!r}: it resolves outside the capture folder") from None
    return full, relative.as_posix()


# --------------------------------------------------------------------------------------------------- images


def float_image_suffix() -> str:
    """The suffix used for float32 (linear) images: ``.exr`` where OpenCV has OpenEXR, else ``.tiff``."""
    return ".exr" if cv2.haveImageWriter(".exr") else ".tiff"


def _decode(path: Path, label: str) -> np.ndarray:
    if not path.is_file():
        raise CaptureError(f"{label}: file not found")
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None or image.size == 0:
        hint = ""
        if path.suffix.lower() == ".exr" and not cv2.haveImageReader(str(path)):
            hint = " (this OpenCV build has no OpenEXR support; store float images as float32 TIFF)"
        raise CaptureError(f"{label}: cannot decode the image (unreadable, truncated or not an image){hint}")
    return image


def read_image(path: str | os.PathLike, *, bit_depth: int, width: int | None = None,
               height: int | None = None, label: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read an RGB photograph: ``(pixels (H, W, 3) float32, saturated (H, W) bool)``.

    ``pixels`` are stored values scaled to ``[0, 1]`` (code / max code; float files as stored). ``bit_depth``
    (8, 16, or 32 for float) must match the file. A 4th (alpha) channel is dropped.

    Raises:
        CaptureError: naming ``label`` (default: the path), for unreadable or truncated files, grayscale
            images, a bit depth other than ``bit_depth``, a size other than ``width x height``, NaN or Inf.
    """
    path = Path(path)
    label = str(path) if label is None else label
    image = _decode(path, label)
    if image.ndim == 2 or image.shape[2] == 1:
        raise CaptureError(f"{label}: expected an RGB image, got a single-channel (grayscale) image")
    if image.shape[2] not in (3, 4):
        raise CaptureError(f"{label}: expected an RGB image, got {image.shape[2]} channels")
    rgb = image[..., 2::-1]  # BGR(A) -> RGB
    found = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16, np.dtype(np.float32): 32,
             np.dtype(np.float64): 32, np.dtype(np.float16): 32}.get(rgb.dtype)
    if found is None:
        raise CaptureError(f"{label}: unsupported pixel type {rgb.dtype}; expected 8/16-bit or float32")
    if found != bit_depth:
        kind = {8: "an 8-bit", 16: "a 16-bit", 32: "a float"}
        raise CaptureError(f"{label}: {kind[found]} image, but sensor.bit_depth is {bit_depth} "
                           f"(expected {kind[bit_depth]} image)")
    h, w = rgb.shape[:2]
    if (width is not None and w != width) or (height is not None and h != height):
        raise CaptureError(
            f"{label}: the image is {w}x{h} (width x height) but its camera is {width}x{height}")
    if found == 32:
        pixels = rgb.astype(np.float32)
        bad = ~np.isfinite(pixels)
        if bad.any():
            raise CaptureError(f"{label}: {int(bad.any(axis=2).sum())} pixels are NaN or infinite")
        saturated = np.any(pixels >= 1.0, axis=2)
    else:
        top = 2 ** found - 1
        saturated = np.any(rgb == top, axis=2)
        pixels = (rgb.astype(np.float32) / np.float32(top))
    return np.ascontiguousarray(pixels), saturated


def read_mask(path: str | os.PathLike, *, width: int, height: int, label: str | None = None) -> np.ndarray:
    """Read an 8-bit mask (nonzero = use); ``(H, W)`` bool. Raises `CaptureError` if it is unreadable, of the
    wrong size or covers no pixel."""
    path = Path(path)
    label = str(path) if label is None else label
    image = _decode(path, label)
    if image.dtype != np.uint8:
        raise CaptureError(f"{label}: expected an 8-bit mask, got {image.dtype}")
    mask = image != 0 if image.ndim == 2 else np.any(image[..., :3] != 0, axis=2)
    if mask.shape != (height, width):
        raise CaptureError(f"{label}: the mask is {mask.shape[1]}x{mask.shape[0]} (width x height) "
                           f"but its camera is {width}x{height}")
    if not mask.any():
        raise CaptureError(f"{label}: the mask covers no pixels (all zero)")
    return mask


def encode_image(pixels: np.ndarray, bit_depth: int) -> np.ndarray:
    """Stored values in ``[0, 1]`` to the array written to disk: ``uint8``/``uint16`` codes (rounded) or
    float32. Integer arrays of the right dtype pass through."""
    pixels = np.asarray(pixels)
    if bit_depth == 32:
        return pixels.astype(np.float32)
    dtype = np.uint8 if bit_depth == 8 else np.uint16
    if pixels.dtype == dtype:
        return pixels
    if np.issubdtype(pixels.dtype, np.integer):
        raise CaptureError(f"image: {pixels.dtype} codes cannot be stored as {bit_depth}-bit")
    top = 2 ** bit_depth - 1
    return np.rint(np.clip(pixels, 0.0, 1.0) * top).astype(dtype)


def write_image(path: str | os.PathLike, pixels: np.ndarray, *, bit_depth: int) -> Path:
    """Write an RGB image (``(H, W, 3)``, RGB order) atomically; see `encode_image` for accepted values."""
    path = Path(path)
    data = encode_image(pixels, bit_depth)
    if data.ndim == 3:
        data = data[..., ::-1]  # RGB -> BGR
    temp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if not cv2.imwrite(str(temp), np.ascontiguousarray(data)):
        temp.unlink(missing_ok=True)
        raise CaptureError(f"{path}: OpenCV could not write this image format")
    os.replace(temp, path)
    return path


# ----------------------------------------------------------------------------------------------------- mesh


def load_mesh(path: str | os.PathLike, *, texture: np.ndarray | None = None,
              label: str | None = None) -> Mesh:
    """Read a mesh file with trimesh (``process=False``: vertices are kept as stored) into a validated `Mesh`.

    Vertex normals come from the file where it has them (else trimesh computes them); vertex colors are used
    when present. ``texture`` (linear ``(Ht, Wt, 3)``) needs UVs in the file; without it, a texture embedded
    in the mesh's material (OBJ+MTL, GLB) is used.

    Raises:
        CaptureError: naming the file, when it is missing or unreadable, has no faces, NaN vertices or face
            indices out of range.
    """
    import trimesh

    path = Path(path)
    label = str(path) if label is None else label
    if not path.is_file():
        raise CaptureError(f"{label}: file not found")
    try:
        loaded = trimesh.load(str(path), process=False, force="mesh")
    except Exception as error:  # trimesh raises many kinds  # noqa: BLE001
        raise CaptureError(f"{label}: cannot read the mesh ({type(error).__name__}: {error})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(getattr(loaded, "faces", ())) == 0:
        raise CaptureError(f"{label}: the mesh has no triangle faces")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces)
    normals = None
    with np.errstate(all="ignore"):
        try:
            normals = np.asarray(loaded.vertex_normals, dtype=np.float64)
        except Exception:  # noqa: BLE001 - broken meshes (bad indices); Mesh.from_arrays says what is wrong
            normals = None
    if normals is not None and (normals.shape != vertices.shape or not np.all(np.isfinite(normals))):
        normals = None
    visual = getattr(loaded, "visual", None)
    vertex_colors = uvs = None
    if getattr(visual, "kind", None) == "vertex":
        vertex_colors = srgb_to_linear_np(np.asarray(visual.vertex_colors)[:, :3] / 255.0)
    elif getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
        uvs = np.asarray(visual.uv, dtype=np.float64)
        if texture is None:
            image = getattr(getattr(visual, "material", None), "image", None)
            if image is not None:
                texture = srgb_to_linear_np(np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0)
    if texture is not None and uvs is None:
        raise CaptureError(f"{label}: a texture is given but the mesh has no UV coordinates")
    if texture is None:
        uvs = None
    try:
        return Mesh.from_arrays(vertices, faces, normals, vertex_colors=vertex_colors, uvs=uvs,
                                texture=texture, name=label)
    except InvalidSceneError as error:
        raise CaptureError(str(error)) from None


def _sees_mesh(mesh: Mesh, camera: Camera) -> bool:
    """Whether any of the mesh is in view: a vertex projects into the image, or (rarely needed) the rasterizer
    finds a covered pixel."""
    vertices = np.asarray(mesh.vertices, np.float64)
    cam = vertices @ np.asarray(camera.R, np.float64).T + np.asarray(camera.t, np.float64)
    z = cam[:, 2]
    front = z > 1e-6
    if not front.any():
        return False
    projected = cam[front] @ np.asarray(camera.K, np.float64).T
    uv = projected[:, :2] / projected[:, 2:3]
    inside = ((uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width - 0.5) & (uv[:, 1] >= -0.5)
              & (uv[:, 1] <= camera.height - 0.5))
    if inside.any():
        return True
    from lightfit.raster import rasterize

    return bool(np.asarray(rasterize(mesh, camera).mask).any())


# --------------------------------------------------------------------------------------------------- reader

_SCENE_KEYS = ("format_version", "name", "description", "mesh", "texture", "material", "rig", "fit",
               "shading", "specular_model", "sensor", "images", "cameras")
_TRANSFORMS_INTRINSICS = ("camera_angle_x", "camera_angle_y", "fl_x", "fl_y", "cx", "cy", "w", "h")
_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")


def _read_rig_spec(node: _Node) -> tuple[tuple[LightSpec, ...], bool, AmbientLight | None]:
    node.check_keys(("ambient", "lights"))
    ambient, initial_ambient = True, None
    if node.has("ambient"):
        ambient_node = node["ambient"]
        if isinstance(ambient_node.value, dict):
            ambient_node.check_keys(("init",))
            if ambient_node.has("init"):
                init = ambient_node["init"]
                initial_ambient = (AmbientLight(intensity=init.rgb()) if not isinstance(init.value, dict)
                                   else _light_from_node(init, "ambient"))
        else:
            ambient = ambient_node.boolean()
    specs = []
    for item in node["lights"].items():
        item.check_keys(("kind", "init", "samples_per_side"))
        kind_node = item["kind"]
        kind = kind_node.string()
        if kind not in LIGHT_KINDS:
            raise kind_node.error(f"unknown light kind {kind!r}; expected one of {sorted(LIGHT_KINDS)}")
        samples = None
        if item.has("samples_per_side"):
            if kind != "area":
                raise item["samples_per_side"].error("only area lights have samples_per_side")
            samples = item["samples_per_side"].integer(minimum=1)
        init = None
        if item.has("init"):
            init = _light_from_node(item["init"], kind, samples_per_side=samples)
            if kind == "area":
                samples = init.samples_per_side
        specs.append(LightSpec(kind, init, samples or _DEFAULT_AREA_SAMPLES))
    if not specs and not ambient:
        raise node.error("the rig has no lights and no ambient term: nothing to fit")
    return tuple(specs), ambient, initial_ambient


def _read_sensor(node: _Node | None) -> tuple[Sensor, NoiseModel]:
    if node is None:
        return Sensor(exposure=1.0, srgb=True), NoiseModel(bit_depth=8, srgb=True)
    node.check_keys(("color_space", "bit_depth", "exposure", "noise"))
    color_space = node["color_space"].choice(_COLOR_SPACES) if node.has("color_space") else "srgb"
    bit_depth = 8
    if node.has("bit_depth"):
        bit_depth = node["bit_depth"].integer()
        if bit_depth not in _BIT_DEPTHS:
            raise node["bit_depth"].expected("8, 16 or 32 (float)")
    if bit_depth == 32 and color_space == "srgb":
        raise node.error("float (bit_depth 32) images are linear; set color_space to \"linear\"")
    exposure = node["exposure"].number(positive=True) if node.has("exposure") else 1.0
    gain = read_sigma = 0.0
    if node.has("noise"):
        noise = node["noise"]
        noise.check_keys(("gain", "read_sigma"))
        gain = noise["gain"].number(nonnegative=True) if noise.has("gain") else 0.0
        read_sigma = noise["read_sigma"].number(nonnegative=True) if noise.has("read_sigma") else 0.0
    srgb = color_space == "srgb"
    return (Sensor(exposure=exposure, srgb=srgb),
            NoiseModel(gain=gain, read_sigma=read_sigma, bit_depth=bit_depth, srgb=srgb))


def _unique_name(stem: str, used: set[str], index: int) -> str:
    name = stem if stem not in used else f"{stem}_{index}"
    used.add(name)
    return name


def _read_views_from_scene(images: _Node, root: Path, noise: NoiseModel) -> list[View]:
    views, used = [], set()
    entries = images.items()
    if not entries:
        raise images.error("expected at least one image")
    for index, entry in enumerate(entries):
        entry.check_keys(("file", "mask", "camera"))
        camera = _camera_from_node(entry["camera"])
        views.append(_read_view(entry["file"], entry.get("mask"), camera, root, noise, used, index))
    return views


def _read_view(file_node: _Node, mask_node: _Node | None, camera: Camera, root: Path, noise: NoiseModel,
               used: set[str], index: int, base: Path | None = None) -> View:
    """One image (and mask); relative paths are taken from ``base`` (default: the capture folder)."""
    path, relative = _inside(file_node, root, base)
    if not path.suffix and not path.exists() and path.with_suffix(".png").is_file():
        path, relative = path.with_suffix(".png"), relative + ".png"  # NeRF's file_path often omits ".png"
    label = f"{path} ({file_node.file}: {file_node.path})"
    pixels, saturated = read_image(path, bit_depth=noise.bit_depth, width=camera.width, height=camera.height,
                                   label=label)
    mask = mask_relative = None
    if mask_node is not None:
        mask_path, mask_relative = _inside(mask_node, root, base)
        mask = read_mask(mask_path, width=camera.width, height=camera.height,
                         label=f"{mask_path} ({mask_node.file}: {mask_node.path})")
    name = _unique_name(PurePosixPath(relative).stem, used, index)
    return View(name=name, camera=camera, pixels=pixels, mask=mask, saturated=saturated, file=relative,
                mask_file=mask_relative)


def _intrinsic(frame: _Node, top: _Node, key: str) -> float | None:
    for node in (frame, top):
        if node.has(key):
            return node[key].number(positive=key not in ("cx", "cy"))
    return None


def _read_views_from_transforms(node: _Node, root: Path, noise: NoiseModel) -> list[View]:
    transforms_path, _ = _inside(node, root)
    label = str(transforms_path)
    if not transforms_path.is_file():
        raise CaptureError(f"{label} ({node.file}: {node.path}): file not found")
    top = _Node(_load_json(transforms_path, label), "", label)
    top.obj()
    for key in _DISTORTION:
        if top.has(key) and top[key].number() != 0:
            raise top[key].error("lens distortion is not supported; undistort the images first")
    base = transforms_path.parent
    views, used = [], set()
    frames = top["frames"].items()
    if not frames:
        raise top["frames"].error("expected at least one frame")
    for index, frame in enumerate(frames):
        file_node = frame["file_path"]
        path, _ = _inside(file_node, root, base)
        if not path.suffix and not path.exists() and path.with_suffix(".png").is_file():
            path = path.with_suffix(".png")
        matrix = frame["transform_matrix"].value
        shape = (4, 4) if isinstance(matrix, list) and len(matrix) == 4 else (3, 4)
        c2w = frame["transform_matrix"].array(shape)
        if not np.allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-4):
            raise frame["transform_matrix"].expected(
                "a rigid camera-to-world transform (rotation + translation)")
        width, height = _intrinsic(frame, top, "w"), _intrinsic(frame, top, "h")
        if width is None or height is None:
            image = _decode(path, f"{path} ({file_node.file}: {file_node.path})")
            height, width = image.shape[:2]
        width, height = int(width), int(height)
        fx, fy = _intrinsic(frame, top, "fl_x"), _intrinsic(frame, top, "fl_y")
        if fx is None:
            angle_x = _intrinsic(frame, top, "camera_angle_x")
            if angle_x is None:
                raise top.error("needs camera_angle_x or fl_x (at the top or in each frame)")
            fx = 0.5 * width / math.tan(0.5 * angle_x)
        if fy is None:
            angle_y = _intrinsic(frame, top, "camera_angle_y")
            fy = fx if angle_y is None else 0.5 * height / math.tan(0.5 * angle_y)
        # NeRF's rays through pixel (i, j) are ((i - cx) / fx, (j - cy) / fy) with cx = W / 2 by default; our
        # pixel centers sit at integer coordinates too, so cx carries over unchanged.
        cx, cy = _intrinsic(frame, top, "cx"), _intrinsic(frame, top, "cy")
        cx = width / 2.0 if cx is None else cx
        cy = height / 2.0 if cy is None else cy
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        camera = Camera.from_opengl(c2w, K, width=width, height=height)
        views.append(_read_view(file_node, frame.get("mask_path"), camera, root, noise, used, index, base))
    return views


def read_capture(path: str | os.PathLike) -> Capture:
    """Read and validate a capture folder (see the module docstring and README.md).

    Raises:
        CaptureError: for every problem, naming the file and the JSON field.
    """
    root = Path(path)
    if not root.is_dir():
        raise CaptureError(f"{root}: capture folder not found" if not root.exists()
                           else f"{root}: not a folder (a capture is a folder with a scene.json)")
    scene_path = root / SCENE_FILE
    label = str(scene_path)
    top = _Node(_load_json(scene_path, label), "", label)
    top.obj()
    top.check_keys(_SCENE_KEYS)
    version = top["format_version"]
    if version.value != FORMAT_VERSION or isinstance(version.value, bool):
        raise version.error(f"unsupported format_version {_show(version.value)}; this lightfit reads version "
                            f"{FORMAT_VERSION}")
    name = top["name"].string() if top.has("name") else None

    texture = None
    if top.has("texture"):
        texture_path, _ = _inside(top["texture"], root)
        texture_label = f"{texture_path} ({label}: texture)"
        pixels, _ = read_image(texture_path, bit_depth=8, label=texture_label)
        texture = srgb_to_linear_np(pixels)
    mesh_path, _ = _inside(top["mesh"], root)
    mesh = load_mesh(mesh_path, texture=texture, label=f"{mesh_path} ({label}: mesh)")

    material = _material_from_node(top["material"])
    rig_spec, ambient, initial_ambient = _read_rig_spec(top["rig"])
    fit = {"shininess": True, "ks": False, "albedo_scale": False}
    if top.has("fit"):
        fit_node = top["fit"]
        fit_node.check_keys(tuple(fit))
        for key in fit:
            if fit_node.has(key):
                fit[key] = fit_node[key].boolean()
    shading = top["shading"].choice(_SHADING_MODES) if top.has("shading") else "pixel"
    specular_model = top["specular_model"].choice(_SPECULAR_MODELS) if top.has("specular_model") else "phong"
    sensor, noise = _read_sensor(top.get("sensor"))

    if top.has("cameras") and top.has("images"):
        raise top["images"].error(
            "give either images (with cameras) or cameras (a transforms.json), not both")
    if top.has("cameras"):
        views = _read_views_from_transforms(top["cameras"], root, noise)
    else:
        views = _read_views_from_scene(top["images"], root, noise)
    for index, view in enumerate(views):
        if not _sees_mesh(mesh, view.camera):
            where = (f"{label}: images[{index}].camera" if top.has("images")
                     else f"{_inside(top['cameras'], root)[0]}: frames[{index}].transform_matrix")
            raise CaptureError(
                f"{where}: the camera sees none of the mesh (check the pose and its convention: "
                "world-to-camera OpenCV in scene.json, camera-to-world OpenGL in transforms.json)")
    return Capture(root=root, mesh=mesh, material=material, rig_spec=rig_spec, ambient=ambient,
                   initial_ambient=initial_ambient, fit_shininess=fit["shininess"], fit_ks=fit["ks"],
                   fit_albedo_scale=fit["albedo_scale"], shading=shading, specular_model=specular_model,
                   sensor=sensor, noise=noise, views=tuple(views), name=name)


def read_truth(path: str | os.PathLike) -> Truth:
    """Read a ``truth.json`` (a file, or a capture folder holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / TRUTH_FILE
    label = str(path)
    top = _Node(_load_json(path, label), "", label)
    top.check_keys(("format_version", "scene", "seed", "rig", "material", "noise", "extra"))
    if top["format_version"].value != FORMAT_VERSION:
        raise top["format_version"].expected(str(FORMAT_VERSION))
    noise_node = top["noise"]
    noise_node.check_keys(("gain", "read_sigma", "bit_depth", "color_space"))
    noise = NoiseModel(gain=noise_node["gain"].number(nonnegative=True),
                       read_sigma=noise_node["read_sigma"].number(nonnegative=True),
                       bit_depth=noise_node["bit_depth"].integer(),
                       srgb=noise_node["color_space"].choice(_COLOR_SPACES) == "srgb")
    seed = top["seed"].value if top.has("seed") else None
    if seed is not None:
        seed = top["seed"].integer()
    extra = top["extra"].obj() if top.has("extra") else {}
    return Truth(rig=_rig_from_node(top["rig"]), material=_material_from_node(top["material"]), noise=noise,
                 seed=seed, scene=top["scene"].string() if top.has("scene") else "", extra=dict(extra))


def truth_to_json(truth: Truth) -> dict:
    return {"format_version": FORMAT_VERSION, "scene": truth.scene, "seed": truth.seed,
            "rig": rig_to_json(truth.rig), "material": material_to_json(truth.material),
            "noise": _noise_to_json(truth.noise) | {"bit_depth": truth.noise.bit_depth,
                                                   "color_space": "srgb" if truth.noise.srgb else "linear"},
            "extra": truth.extra}


def write_truth(path: str | os.PathLike, truth: Truth) -> Path:
    """Write ``truth.json`` (a file path, or a folder to write it into) atomically."""
    path = Path(path)
    return write_json(path / TRUTH_FILE if path.is_dir() else path, truth_to_json(truth))


def _noise_to_json(noise: NoiseModel) -> dict:
    return {"gain": float(noise.gain), "read_sigma": float(noise.read_sigma)}


# --------------------------------------------------------------------------------------------------- writer


def _rig_spec_json(specs: Sequence[LightSpec], ambient: bool, initial_ambient: AmbientLight | None) -> dict:
    lights = []
    for spec in specs:
        entry: dict[str, Any] = {"kind": spec.kind}
        if spec.kind == "area":
            entry["samples_per_side"] = int(spec.init.samples_per_side if spec.init is not None
                                            else spec.samples_per_side)
        if spec.init is not None:
            init = light_to_json(spec.init)
            init.pop("kind")
            init.pop("samples_per_side", None)
            entry["init"] = init
        lights.append(entry)
    ambient_json: Any = bool(ambient)
    if ambient and initial_ambient is not None:
        ambient_json = {"init": {"intensity": _floats(initial_ambient.intensity)}}
    return {"ambient": ambient_json, "lights": lights}


def _rig_specs(rig_kinds, initial_rig: LightRig | None, rig_spec, area_samples: int) -> tuple[LightSpec, ...]:
    given = sum(x is not None for x in (rig_kinds, initial_rig, rig_spec))
    if rig_spec is not None:
        if given > 1:
            raise CaptureError("write_capture: give rig_spec alone, or rig_kinds and/or initial_rig")
        return tuple(rig_spec)
    if initial_rig is not None:
        if rig_kinds is not None and tuple(rig_kinds) != initial_rig.kinds:
            raise CaptureError(f"write_capture: rig_kinds {tuple(rig_kinds)} differ from the initial rig's "
                               f"{initial_rig.kinds}")
        return tuple(LightSpec(light.kind, light, getattr(light, "samples_per_side", area_samples))
                     for light in initial_rig.lights)
    if rig_kinds is None:
        raise CaptureError("write_capture: give rig_kinds, initial_rig or rig_spec")
    specs = []
    for index, kind in enumerate(rig_kinds):
        if kind not in LIGHT_KINDS:
            raise CaptureError(f"write_capture: rig_kinds[{index}]: unknown light kind {kind!r}; "
                               f"expected one of {sorted(LIGHT_KINDS)}")
        specs.append(LightSpec(kind, None, area_samples))
    return tuple(specs)


def _image_suffix(bit_depth: int, float_suffix: str | None) -> str:
    if bit_depth != 32:
        return ".png"
    return float_suffix or float_image_suffix()


def check_destination(path: str | os.PathLike, *, overwrite: bool = False) -> None:
    """Raise `CaptureError` unless `write_capture` may create ``path``: it must not exist, be an empty folder,
    or (with ``overwrite``) be a capture folder (never any other non-empty folder)."""
    root = Path(path)
    if not root.exists():
        return
    if not root.is_dir():
        raise CaptureError(f"{root}: exists and is not a folder")
    if any(root.iterdir()):
        if not overwrite:
            raise CaptureError(f"{root}: the folder exists and is not empty "
                               "(overwrite it with overwrite=True / --overwrite)")
        if not (root / SCENE_FILE).is_file():
            raise CaptureError(f"{root}: refusing to overwrite a non-empty folder that is not a capture")


def write_capture(path: str | os.PathLike, *, mesh, material: Material, cameras: Sequence[Camera],
                  images: Sequence[np.ndarray], masks: Sequence[np.ndarray | None] | None = None,
                  rig_kinds: Sequence[str] | None = None, initial_rig: LightRig | None = None,
                  rig_spec: Sequence[LightSpec] | None = None, ambient: bool = True,
                  initial_ambient: AmbientLight | None = None, area_samples: int = _DEFAULT_AREA_SAMPLES,
                  sensor: Sensor | None = None, noise: NoiseModel | None = None,
                  texture: np.ndarray | None = None, fit_shininess: bool = True, fit_ks: bool = False,
                  fit_albedo_scale: bool = False, shading: str = "pixel", specular_model: str = "phong",
                  cameras_format: str = "scene", mesh_file: str = "mesh.ply", name: str | None = None,
                  truth: Truth | None = None, float_suffix: str | None = None,
                  overwrite: bool = False) -> Path:
    """Write a capture folder (format_version 1); the whole folder appears at once (written to a temporary
    sibling folder, then renamed).

    Args:
        path: the folder to create. It must not exist, or be empty, or (with ``overwrite``) be a capture
            folder.
        mesh: a ``trimesh.Trimesh``, written to ``mesh_file`` (binary PLY by default, with vertex normals and
            UVs).
        material: the known material (``shininess`` is the fit's initial value when it is fitted).
        cameras: one OpenCV camera per image.
        images: ``(H, W, 3)`` RGB stored values: ``uint8``/``uint16`` codes, or floats in ``[0, 1]`` (encoded
            as the file: sRGB when ``sensor.srgb``) that are rounded to ``noise.bit_depth`` bits; float32 for
            ``bit_depth`` 32.
        masks: optional ``(H, W)`` bool masks per image (``None`` entries: no mask).
        rig_kinds, initial_rig, rig_spec: the rig to fit: its kinds, and optionally a full initial guess (its
            kinds are used when ``rig_kinds`` is omitted; its ambient becomes the ambient initial guess); or,
            most generally, one `LightSpec` per light.
        ambient: whether the rig to fit has an ambient term.
        initial_ambient: the ambient initial guess (default: ``initial_rig``'s ambient, if given).
        area_samples: ``samples_per_side`` of area lights given by kind only.
        sensor: exposure and color space (default: exposure 1, sRGB).
        noise: file bit depth and known noise calibration (default: 8-bit, no noise); ``noise.srgb`` must
            agree with ``sensor.srgb``.
        texture: optional linear ``(Ht, Wt, 3)`` albedo texture, written as sRGB 8-bit ``texture.png``; the
            mesh needs UVs (``mesh.visual.uv``).
        fit_shininess, fit_ks, fit_albedo_scale: the ``fit`` block.
        shading, specular_model: the shading model the photos follow.
        cameras_format: ``"scene"`` (cameras inside scene.json) or ``"transforms"`` (a NeRF-style
            ``transforms.json``, OpenGL convention, with explicit ``fl_x, fl_y, cx, cy, w, h``).
        mesh_file: the mesh's file name (its suffix picks the format).
        name: optional scene name.
        truth: optional `Truth`, written as ``truth.json``.
        float_suffix: suffix of float images (default `float_image_suffix`).
        overwrite: replace an existing capture folder.

    Returns:
        The folder's path.
    """
    root = Path(path)
    specs = _rig_specs(rig_kinds, initial_rig, rig_spec, area_samples)
    if initial_ambient is None and initial_rig is not None:
        initial_ambient = initial_rig.ambient
    if not specs and not ambient:
        raise CaptureError("write_capture: the rig has no lights and no ambient term: nothing to fit")
    sensor = Sensor(exposure=1.0, srgb=True) if sensor is None else sensor
    noise = NoiseModel(bit_depth=8, srgb=sensor.srgb) if noise is None else noise
    if noise.srgb != sensor.srgb:
        raise CaptureError(
            f"write_capture: sensor.srgb ({sensor.srgb}) and noise.srgb ({noise.srgb}) disagree")
    if noise.bit_depth == 32 and sensor.srgb:
        raise CaptureError("write_capture: float (bit_depth 32) images must be linear (sensor.srgb=False)")
    if len(cameras) != len(images) or not cameras:
        raise CaptureError(f"write_capture: need one camera per image and at least one, got {len(cameras)} "
                           f"cameras and {len(images)} images")
    masks = [None] * len(images) if masks is None else list(masks)
    if len(masks) != len(images):
        raise CaptureError(f"write_capture: got {len(masks)} masks for {len(images)} images")
    if shading not in _SHADING_MODES or specular_model not in _SPECULAR_MODELS:
        raise CaptureError(f"write_capture: shading must be one of {_SHADING_MODES} and specular_model one "
                           f"of {_SPECULAR_MODELS}, got {shading!r}, {specular_model!r}")
    if cameras_format not in ("scene", "transforms"):
        raise CaptureError(
            f"write_capture: cameras_format must be 'scene' or 'transforms', got {cameras_format!r}")
    for index, (camera, image) in enumerate(zip(cameras, images, strict=True)):
        if np.shape(image) != (camera.height, camera.width, 3):
            raise CaptureError(f"write_capture: images[{index}] has shape {np.shape(image)}, its camera "
                               f"needs ({camera.height}, {camera.width}, 3)")
    check_destination(root, overwrite=overwrite)
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".tmp", dir=root.parent))
    try:
        _write_capture_files(staging, mesh=mesh, material=material, cameras=cameras, images=images,
                             masks=masks,
                             rig=_rig_spec_json(specs, ambient, initial_ambient), sensor=sensor,
                             noise=noise, texture=texture,
                             fit={"shininess": bool(fit_shininess), "ks": bool(fit_ks),
                                  "albedo_scale": bool(fit_albedo_scale)},
                             shading=shading, specular_model=specular_model, cameras_format=cameras_format,
                             mesh_file=mesh_file, name=name, truth=truth,
                             suffix=_image_suffix(noise.bit_depth, float_suffix))
        replace_folder(staging, root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return root


def replace_folder(staging: Path, target: Path) -> None:
    """Put the completed folder ``staging`` at ``target`` by renames, replacing an existing ``target``: the old
    folder is moved aside first and deleted only once the new one is in place, so ``target`` is never partial."""
    if target.exists():
        trash = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
        os.replace(target, trash / target.name)
        os.replace(staging, target)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(staging, target)


def _write_capture_files(root: Path, *, mesh, material, cameras, images, masks, rig, sensor, noise,
                         texture, fit, shading, specular_model, cameras_format, mesh_file, name, truth,
                         suffix) -> None:
    import trimesh

    mesh_path, _ = _inside(_Node(mesh_file, "mesh", "write_capture"), root)
    if texture is not None:
        uv = getattr(getattr(mesh, "visual", None), "uv", None)
        if uv is None:
            raise CaptureError("write_capture: texture: the mesh has no UV coordinates (mesh.visual.uv)")
    if mesh_path.suffix.lower() == ".ply":
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True)
        mesh_path.write_bytes(data)
    else:
        mesh.export(str(mesh_path))
    scene: dict[str, Any] = {"format_version": FORMAT_VERSION}
    if name is not None:
        scene["name"] = name
    scene["mesh"] = mesh_file
    if texture is not None:
        write_image(root / "texture.png", linear_to_srgb_np(np.clip(texture, 0.0, 1.0)), bit_depth=8)
        scene["texture"] = "texture.png"
    scene.update({
        "material": material_to_json(material), "rig": rig, "fit": fit, "shading": shading,
        "specular_model": specular_model,
        "sensor": {"color_space": "srgb" if sensor.srgb else "linear", "bit_depth": noise.bit_depth,
                   "exposure": float(sensor.exposure), "noise": _noise_to_json(noise)},
    })
    (root / "images").mkdir()
    if any(mask is not None for mask in masks):
        (root / "masks").mkdir()
    entries, frames = [], []
    for index, (camera, image, mask) in enumerate(zip(cameras, images, masks, strict=True)):
        file = f"images/view_{index:03d}{suffix}"
        write_image(root / file, image, bit_depth=noise.bit_depth)
        entry: dict[str, Any] = {"file": file}
        frame: dict[str, Any] = {"file_path": file}
        if mask is not None:
            mask_file = f"masks/view_{index:03d}.png"
            mask = np.asarray(mask, bool)
            if mask.shape != (camera.height, camera.width):
                raise CaptureError(f"write_capture: masks[{index}] has shape {mask.shape}, expected "
                                   f"({camera.height}, {camera.width})")
            if not cv2.imwrite(str(root / mask_file), mask.astype(np.uint8) * 255):
                raise CaptureError(f"write_capture: could not write {mask_file}")
            entry["mask"] = mask_file
            frame["mask_path"] = mask_file
        entry["camera"] = camera_to_json(camera)
        entries.append(entry)
        K = np.asarray(camera.K, np.float64)
        if K[0, 1] != 0 and cameras_format == "transforms":
            raise CaptureError(
                f"write_capture: cameras[{index}] has skew, which transforms.json cannot express")
        frame.update({"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": int(camera.width),
                      "h": int(camera.height), "transform_matrix": camera_to_opengl(camera).tolist()})
        frames.append(frame)
    if cameras_format == "transforms":
        first = cameras[0]
        write_json(root / "transforms.json", {
            "camera_angle_x": 2.0 * math.atan(0.5 * first.width / float(np.asarray(first.K)[0, 0])),
            "frames": [{key: (float(v) if isinstance(v, np.floating) else v) for key, v in f.items()}
                       for f in frames]})
        scene["cameras"] = "transforms.json"
    else:
        scene["images"] = entries
    write_json(root / SCENE_FILE, scene)
    if truth is not None:
        write_truth(root / TRUTH_FILE, truth)
