"""`write_capture`: write a capture folder (format_version 1) that appears all at once."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lightfit.capture.atomic import atomic_folder
from lightfit.capture.images import float_image_suffix, write_image, write_mask
from lightfit.capture.nodes import Node, resolve_inside
from lightfit.capture.normal_maps import write_normal_map
from lightfit.capture.serialize import (
    camera_to_json,
    camera_to_opengl,
    floats,
    light_to_json,
    material_to_json,
    noise_to_json,
    write_json,
)
from lightfit.capture.truth import write_truth
from lightfit.capture.types import (
    DEFAULT_AREA_SAMPLES,
    FORMAT_VERSION,
    SCENE_FILE,
    SHADING_MODES,
    SPECULAR_MODELS,
    TRUTH_FILE,
    CaptureError,
    LightSpec,
    NormalMap,
    Truth,
)
from lightfit.scene import LIGHT_KINDS, AmbientLight, Camera, LightRig, Material
from lightfit.sensor import NoiseModel, Sensor, linear_to_srgb_np


def _rig_spec_json(specs: Sequence[LightSpec], ambient: bool, initial_ambient: AmbientLight | None,
                   environment: int | None = None, initial_environment=None, per_image: bool = False) -> dict:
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
        ambient_json = {"init": {"intensity": floats(initial_ambient.intensity)}}
    out = {"ambient": ambient_json, "lights": lights}
    if environment is not None:
        out["environment"] = {"order": int(environment)}
        if initial_environment is not None:
            out["environment"]["init"] = {"coefficients": floats(initial_environment.coefficients)}
    if per_image:
        out["per_image"] = True
    return out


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
                  initial_ambient: AmbientLight | None = None, area_samples: int = DEFAULT_AREA_SAMPLES,
                  sensor: Sensor | None = None, noise: NoiseModel | None = None,
                  texture: np.ndarray | None = None, fit_shininess: bool = True, fit_ks: bool = False,
                  fit_albedo_scale: bool = False, shading: str = "pixel", specular_model: str = "phong",
                  cameras_format: str = "scene", mesh_file: str = "mesh.ply", name: str | None = None,
                  truth: Truth | None = None, float_suffix: str | None = None,
                  overwrite: bool = False, shadows: bool | None = None, environment: int | None = None,
                  initial_environment=None, normal_map: NormalMap | None = None,
                  per_image_lights: bool = False) -> Path:
    """Write a capture folder (format_version 1); the whole folder appears at once (written to a temporary
    sibling folder, then renamed).

    Args:
        path: the folder to create. It must not exist, or be empty, or (with ``overwrite``) be a capture
            folder.
        mesh: a ``trimesh.Trimesh``, written to ``mesh_file`` (binary PLY by default, with vertex normals and
            UVs); ``None`` with ``normal_map``.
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
        shadows: write ``"shadows": true/false`` (force cast shadows on/off in the fit); ``None`` writes
            nothing (derived from the mesh).
        cameras_format: ``"scene"`` (cameras inside scene.json) or ``"transforms"`` (a NeRF-style
            ``transforms.json``, OpenGL convention, with explicit ``fl_x, fl_y, cx, cy, w, h``).
        mesh_file: the mesh's file name (its suffix picks the format).
        name: optional scene name.
        truth: optional `Truth`, written as ``truth.json``.
        float_suffix: suffix of float images (default `float_image_suffix`).
        overwrite: replace an existing capture folder.
        environment: SH order (0, 1, 2) of an environment to fit (``rig.environment``; default
            ``initial_rig``'s, if it has one), or ``None``.
        initial_environment: its initial `lightfit.scene.SHLight` (default ``initial_rig``'s).
        normal_map: the geometry as a `NormalMap` instead of a mesh (written under ``geometry/``); every
            camera must be the normal map's.
        per_image_lights: each image has its own rig of this spec (``rig.per_image``: photometric stereo).

    Returns:
        The folder's path.
    """
    root = Path(path)
    specs = _rig_specs(rig_kinds, initial_rig, rig_spec, area_samples)
    if initial_ambient is None and initial_rig is not None:
        initial_ambient = initial_rig.ambient
    if initial_rig is not None and initial_rig.environment is not None:
        environment = initial_rig.environment_order if environment is None else environment
        initial_environment = initial_rig.environment if initial_environment is None else initial_environment
    if environment is not None and environment not in (0, 1, 2):
        raise CaptureError(f"write_capture: environment must be an SH order 0, 1 or 2, got {environment!r}")
    if initial_environment is not None and initial_environment.order != environment:
        raise CaptureError(f"write_capture: initial_environment has order {initial_environment.order}, "
                           f"environment is {environment}")
    if not specs and not ambient and environment is None:
        raise CaptureError("write_capture: the rig has no lights and no ambient term (and no environment): "
                           "nothing to fit")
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
    if shading not in SHADING_MODES or specular_model not in SPECULAR_MODELS:
        raise CaptureError(f"write_capture: shading must be one of {SHADING_MODES} and specular_model one "
                           f"of {SPECULAR_MODELS}, got {shading!r}, {specular_model!r}")
    if cameras_format not in ("scene", "transforms"):
        raise CaptureError(
            f"write_capture: cameras_format must be 'scene' or 'transforms', got {cameras_format!r}")
    for index, (camera, image) in enumerate(zip(cameras, images, strict=True)):
        if np.shape(image) != (camera.height, camera.width, 3):
            raise CaptureError(f"write_capture: images[{index}] has shape {np.shape(image)}, its camera "
                               f"needs ({camera.height}, {camera.width}, 3)")
    if (mesh is None) == (normal_map is None):
        raise CaptureError("write_capture: give the geometry as a mesh or a normal_map (one of the two)")
    if normal_map is not None:
        if texture is not None or shading != "pixel":
            raise CaptureError("write_capture: a normal_map capture has no texture and is shaded per pixel")
        if cameras_format != "scene":
            raise CaptureError("write_capture: a normal_map capture keeps its camera in scene.json")
        if not all(camera.same_as(normal_map.camera, atol=1e-6) for camera in cameras):
            raise CaptureError("write_capture: every camera of a normal_map capture must be its camera")
    check_destination(root, overwrite=overwrite)
    with atomic_folder(root) as staging:
        _write_capture_files(staging, mesh=mesh, material=material, cameras=cameras, images=images,
                             masks=masks,
                             rig=_rig_spec_json(specs, ambient, initial_ambient, environment,
                                                initial_environment, per_image_lights), sensor=sensor,
                             noise=noise, texture=texture,
                             fit={"shininess": bool(fit_shininess), "ks": bool(fit_ks),
                                  "albedo_scale": bool(fit_albedo_scale)},
                             shading=shading, specular_model=specular_model, cameras_format=cameras_format,
                             mesh_file=mesh_file, name=name, truth=truth,
                             suffix=_image_suffix(noise.bit_depth, float_suffix), shadows=shadows,
                             normal_map=normal_map)
    return root




def _write_mesh(root: Path, mesh, mesh_file: str, texture) -> None:
    import trimesh

    mesh_path, _ = resolve_inside(Node(mesh_file, "mesh", "write_capture"), root)
    if texture is not None:
        uv = getattr(getattr(mesh, "visual", None), "uv", None)
        if uv is None:
            raise CaptureError("write_capture: texture: the mesh has no UV coordinates (mesh.visual.uv)")
    if mesh_path.suffix.lower() == ".ply":
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True)
        mesh_path.write_bytes(data)
    else:
        mesh.export(str(mesh_path))


def _write_capture_files(root: Path, *, mesh, material, cameras, images, masks, rig, sensor, noise,
                         texture, fit, shading, specular_model, cameras_format, mesh_file, name, truth,
                         suffix, shadows=None, normal_map=None) -> None:
    scene: dict[str, Any] = {"format_version": FORMAT_VERSION}
    if name is not None:
        scene["name"] = name
    if normal_map is not None:
        scene["normal_map"] = write_normal_map(root, normal_map)
    else:
        _write_mesh(root, mesh, mesh_file, texture)
        scene["mesh"] = mesh_file
    if texture is not None:
        write_image(root / "texture.png", linear_to_srgb_np(np.clip(texture, 0.0, 1.0)), bit_depth=8)
        scene["texture"] = "texture.png"
    scene.update({
        "material": material_to_json(material), "rig": rig, "fit": fit, "shading": shading,
        "specular_model": specular_model,
        **({} if shadows is None else {"shadows": bool(shadows)}),
        "sensor": {"color_space": "srgb" if sensor.srgb else "linear", "bit_depth": noise.bit_depth,
                   "exposure": float(sensor.exposure), "noise": noise_to_json(noise)},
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
            write_mask(root / mask_file, mask)
            entry["mask"] = mask_file
            frame["mask_path"] = mask_file
        entry["camera"] = camera_to_json(camera)
        entries.append(entry)
        K = np.asarray(camera.K, np.float64)
        if camera.orthographic and cameras_format == "transforms":
            raise CaptureError(f"write_capture: cameras[{index}] is orthographic, which transforms.json "
                               "cannot express (use cameras_format='scene')")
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
