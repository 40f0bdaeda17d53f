"""JSON of lights, rigs, materials and cameras (to and from), and the JSON text format of capture files.

OpenCV- and trimesh-free on purpose: `lightfit.report` builds its JSON dict with these helpers.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from lightfit.capture.atomic import write_text
from lightfit.capture.nodes import Node
from lightfit.capture.types import DEFAULT_AREA_SAMPLES
from lightfit.scene import (
    CAMERA_MODELS,
    LIGHT_KINDS,
    AmbientLight,
    AreaLight,
    Camera,
    DirectionalLight,
    Light,
    LightRig,
    Material,
    PointLight,
    SHLight,
)
from lightfit.sensor import NoiseModel


def floats(x) -> list:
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
        return {"kind": "ambient", "intensity": floats(light.intensity)}
    if isinstance(light, DirectionalLight):
        return {"kind": "directional", "direction": floats(light.direction),
                "intensity": floats(light.intensity)}
    if isinstance(light, PointLight):
        return {"kind": "point", "position": floats(light.position), "intensity": floats(light.intensity),
                "attenuation": floats(light.attenuation)}
    if isinstance(light, AreaLight):
        return {"kind": "area", "center": floats(light.center), "normal": floats(light.normal),
                "size": floats(light.size), "intensity": floats(light.intensity),
                "samples_per_side": int(light.samples_per_side)}
    raise TypeError(f"light_to_json: expected a lightfit light, got {type(light).__name__}")


_LIGHT_FIELDS = {
    "ambient": ("kind", "intensity"),
    "directional": ("kind", "direction", "intensity"),
    "point": ("kind", "position", "intensity", "attenuation"),
    "area": ("kind", "center", "normal", "size", "intensity", "samples_per_side"),
}


def light_from_node(node: Node, kind: str | None = None, *, samples_per_side: int | None = None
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
    samples = samples or samples_per_side or DEFAULT_AREA_SAMPLES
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
    return light_from_node(Node(data, path, file), kind)


def environment_to_json(environment: SHLight) -> dict:
    """``{"order": k, "coefficients": [[r, g, b], ...]}``: ``(k + 1)^2`` rows of radiance coefficients in the
    real orthonormal SH basis of `lightfit.sh` (no Condon-Shortley phase, index ``l (l + 1) + m``, world
    frame, directions toward the light)."""
    return {"order": int(environment.order), "coefficients": floats(environment.coefficients)}


def environment_from_node(node: Node, order: int | None = None) -> SHLight:
    """An `SHLight` from ``{"order": k, "coefficients": [[r, g, b], ...]}`` (``order`` may be omitted, then
    the row count says it; ``order`` as an argument is what the rig expects)."""
    node.check_keys(("order", "coefficients"))
    if node.has("order"):
        given = node["order"].integer(minimum=0)
        if given not in (0, 1, 2):
            raise node["order"].expected("an SH order 0, 1 or 2")
        if order is not None and given != order:
            raise node["order"].error(f"the rig's environment has order {order}, this says {given}")
        order = given
    coefficients_node = node["coefficients"]
    rows = len(coefficients_node.value) if isinstance(coefficients_node.value, list) else None
    if order is None:
        if rows not in (1, 4, 9):
            raise coefficients_node.expected("1, 4 or 9 rows [r, g, b] (SH order 0, 1 or 2)")
        order = {1: 0, 4: 1, 9: 2}[rows]
    count = (order + 1) ** 2
    return SHLight(coefficients_node.array((count, 3)))


def environment_from_json(data: dict, *, order: int | None = None, file: str = "<json>",
                          path: str = "environment") -> SHLight:
    """The inverse of `environment_to_json`; raises `CaptureError` naming ``file`` and the JSON path."""
    return environment_from_node(Node(data, path, file), order)


def rig_to_json(rig: LightRig) -> dict:
    """``{"ambient": {"intensity": [r, g, b]}, "lights": [light_to_json(light), ...]}``, plus
    ``"environment": environment_to_json(...)`` when the rig has one."""
    out = {"ambient": {"intensity": floats(rig.ambient.intensity)},
           "lights": [light_to_json(light) for light in rig.lights]}
    if rig.environment is not None:
        out["environment"] = environment_to_json(rig.environment)
    return out


def rig_from_node(node: Node) -> LightRig:
    node.check_keys(("ambient", "lights", "environment"))
    ambient = None
    if node.has("ambient"):
        ambient = light_from_node(node["ambient"], "ambient")
    lights_node = node.get("lights")
    lights = []
    for item in [] if lights_node is None else lights_node.items():
        light = light_from_node(item)
        if isinstance(light, AmbientLight):
            raise item["kind"].error("an ambient light belongs in rig.ambient, not in rig.lights")
        lights.append(light)
    environment = environment_from_node(node["environment"]) if node.has("environment") else None
    return LightRig(lights, ambient, environment)


def rig_from_json(data: dict, *, file: str = "<json>", path: str = "rig") -> LightRig:
    """The inverse of `rig_to_json`; raises `CaptureError` naming ``file`` and the JSON path."""
    return rig_from_node(Node(data, path, file))


def material_to_json(material: Material) -> dict:
    """``{"ka": [...], "kd": [...], "ks": [...], "shininess": n}``."""
    return {"ka": floats(material.ka), "kd": floats(material.kd), "ks": floats(material.ks),
            "shininess": float(material.shininess)}


def material_from_node(node: Node) -> Material:
    node.check_keys(("ka", "kd", "ks", "shininess"))
    ka = node["ka"].rgb() if node.has("ka") else np.ones(3)
    kd = node["kd"].rgb()
    ks = node["ks"].rgb() if node.has("ks") else np.zeros(3)
    shininess = node["shininess"].number(positive=True) if node.has("shininess") else 1.0
    return Material(ka=ka, kd=kd, ks=ks, shininess=shininess)


def material_from_json(data: dict, *, file: str = "<json>", path: str = "material") -> Material:
    """The inverse of `material_to_json` (``ka`` defaults to 1, ``ks`` to 0, ``shininess`` to 1)."""
    return material_from_node(Node(data, path, file))


def camera_to_json(camera: Camera) -> dict:
    """``{"K": 3x3, "R": 3x3, "t": [x, y, z], "width": W, "height": H}`` (OpenCV convention), plus
    ``"model": "orthographic"`` for an orthographic camera (``"pinhole"`` is the default and not written)."""
    out = {"K": floats(camera.K), "R": floats(camera.R), "t": floats(camera.t),
           "width": int(camera.width), "height": int(camera.height)}
    if camera.model != "pinhole":
        out["model"] = camera.model
    return out


def camera_from_node(node: Node) -> Camera:
    node.check_keys(("K", "R", "t", "width", "height", "model"))
    model = node["model"].choice(CAMERA_MODELS) if node.has("model") else "pinhole"
    K = node["K"].array((3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise node["K"].expected("intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    R = node["R"].array((3, 3))
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise node["R"].expected("a rotation matrix (R R^T = I, det R = +1)")
    t = node["t"].array((3,))
    width, height = node["width"].integer(minimum=1), node["height"].integer(minimum=1)
    return Camera(K=K, R=R, t=t, width=width, height=height, model=model)


def camera_from_json(data: dict, *, file: str = "<json>", path: str = "camera") -> Camera:
    """The inverse of `camera_to_json`; checks ``K``'s form and that ``R`` is a rotation."""
    return camera_from_node(Node(data, path, file))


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
    """Write JSON (`dumps_json`) atomically (`lightfit.capture.atomic`), with the umask's file mode."""
    return write_text(path, dumps_json(data))


def noise_to_json(noise: NoiseModel) -> dict:
    return {"gain": float(noise.gain), "read_sigma": float(noise.read_sigma)}
