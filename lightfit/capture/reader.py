"""`read_capture`: read and validate a capture folder (``scene.json``, mesh or normal map, texture, photos,
masks, and cameras from ``scene.json`` or a NeRF-style ``transforms.json``)."""

from __future__ import annotations

import math
import os
from pathlib import Path, PurePosixPath

import numpy as np

from lightfit.capture.images import decode_image, read_image, read_mask
from lightfit.capture.meshes import load_mesh, sees_mesh
from lightfit.capture.nodes import Node, load_json, resolve_inside, show
from lightfit.capture.normal_maps import read_normal_map
from lightfit.capture.serialize import (
    camera_from_node,
    environment_from_node,
    light_from_node,
    material_from_node,
)
from lightfit.capture.types import (
    BIT_DEPTHS,
    COLOR_SPACES,
    DEFAULT_AREA_SAMPLES,
    FORMAT_VERSION,
    SCENE_FILE,
    SHADING_MODES,
    SPECULAR_MODELS,
    Capture,
    CaptureError,
    LightSpec,
    View,
)
from lightfit.scene import LIGHT_KINDS, AmbientLight, Camera, SHLight
from lightfit.sensor import NoiseModel, Sensor, srgb_to_linear_np

_SCENE_KEYS = ("format_version", "name", "description", "mesh", "normal_map", "texture", "material", "rig",
               "fit", "shading", "specular_model", "sensor", "images", "cameras", "shadows")
_TRANSFORMS_INTRINSICS = ("camera_angle_x", "camera_angle_y", "fl_x", "fl_y", "cx", "cy", "w", "h")
MIN_SIGNAL_PIXELS = 16  # a photo needs this many usable pixels above the noise floor (`require_signal`)
_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")


def _read_environment_spec(node: Node) -> tuple[int | None, SHLight | None]:
    """``rig.environment``: absent or ``false`` (none), or ``{"order": 0|1|2, "init": {"coefficients":
    [[r, g, b], ...]}}`` (``init`` optional; its ``(order + 1)^2`` rows in `lightfit.sh`'s basis)."""
    env = node.get("environment")
    if env is None or env.value is False:
        return None, None
    if not isinstance(env.value, dict):
        raise env.expected('false or an object {"order": 0|1|2, "init": {"coefficients": [...]}}')
    env.check_keys(("order", "init"))
    order = env["order"].integer(minimum=0)
    if order not in (0, 1, 2):
        raise env["order"].expected("an SH order 0, 1 or 2")
    init = environment_from_node(env["init"], order) if env.has("init") else None
    return order, init


def _read_rig_spec(node: Node) -> tuple[tuple[LightSpec, ...], bool, AmbientLight | None]:
    node.check_keys(("ambient", "lights", "environment", "per_image"))
    ambient, initial_ambient = True, None
    if node.has("ambient"):
        ambient_node = node["ambient"]
        if isinstance(ambient_node.value, dict):
            ambient_node.check_keys(("init",))
            if ambient_node.has("init"):
                init = ambient_node["init"]
                initial_ambient = (AmbientLight(intensity=init.rgb()) if not isinstance(init.value, dict)
                                   else light_from_node(init, "ambient"))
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
            init = light_from_node(item["init"], kind, samples_per_side=samples)
            if kind == "area":
                samples = init.samples_per_side
        specs.append(LightSpec(kind, init, samples or DEFAULT_AREA_SAMPLES))
    if not specs and not ambient and _read_environment_spec(node)[0] is None:
        raise node.error("the rig has no lights and no ambient term (and no environment): nothing to fit")
    return tuple(specs), ambient, initial_ambient


def _read_sensor(node: Node | None) -> tuple[Sensor, NoiseModel]:
    if node is None:
        return Sensor(exposure=1.0, srgb=True), NoiseModel(bit_depth=8, srgb=True)
    node.check_keys(("color_space", "bit_depth", "exposure", "noise"))
    color_space = node["color_space"].choice(COLOR_SPACES) if node.has("color_space") else "srgb"
    bit_depth = 8
    if node.has("bit_depth"):
        bit_depth = node["bit_depth"].integer()
        if bit_depth not in BIT_DEPTHS:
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


def _read_views_from_scene(images: Node, root: Path, noise: NoiseModel) -> list[View]:
    views, used = [], set()
    entries = images.items()
    if not entries:
        raise images.error("expected at least one image")
    for index, entry in enumerate(entries):
        entry.check_keys(("file", "mask", "camera"))
        camera = camera_from_node(entry["camera"])
        views.append(_read_view(entry["file"], entry.get("mask"), camera, root, noise, used, index))
    return views


def _read_view(file_node: Node, mask_node: Node | None, camera: Camera, root: Path, noise: NoiseModel,
               used: set[str], index: int, base: Path | None = None) -> View:
    """One image (and mask); relative paths are taken from ``base`` (default: the capture folder)."""
    path, relative = resolve_inside(file_node, root, base)
    if not path.suffix and not path.exists() and path.with_suffix(".png").is_file():
        path, relative = path.with_suffix(".png"), relative + ".png"  # NeRF's file_path often omits ".png"
    label = f"{path} ({file_node.file}: {file_node.path})"
    pixels, saturated = read_image(path, bit_depth=noise.bit_depth, width=camera.width, height=camera.height,
                                   label=label)
    mask = mask_relative = None
    if mask_node is not None:
        mask_path, mask_relative = resolve_inside(mask_node, root, base)
        mask = read_mask(mask_path, width=camera.width, height=camera.height,
                         label=f"{mask_path} ({mask_node.file}: {mask_node.path})")
    require_signal(pixels, mask, saturated, noise, label)
    name = _unique_name(PurePosixPath(relative).stem, used, index)
    return View(name=name, camera=camera, pixels=pixels, mask=mask, saturated=saturated, file=relative,
                mask_file=mask_relative)


def require_signal(pixels: np.ndarray, mask: np.ndarray | None, saturated: np.ndarray, noise: NoiseModel,
                   label: str) -> None:
    """Refuse a photo with no signal: fewer than `MIN_SIGNAL_PIXELS` usable pixels (inside the mask, not
    saturated) with a channel above the noise floor, ``3 * read_sigma`` in linear units (above zero without
    a read-noise calibration). An all-black photo, or one below the noise floor everywhere, carries nothing
    about the lights: a fit of it would "converge" to noise.

    Args:
        pixels: ``(H, W, 3)`` stored values in ``[0, 1]`` (sRGB-encoded when ``noise.srgb``).
        mask: ``(H, W)`` bool or ``None``; saturated: ``(H, W)`` bool.
    """
    linear = srgb_to_linear_np(pixels) if noise.srgb else pixels
    usable = ~saturated if mask is None else mask & ~saturated
    floor = 3.0 * float(noise.read_sigma)
    count = int(np.count_nonzero(usable & (np.max(linear, axis=2) > floor)))
    if count < MIN_SIGNAL_PIXELS:
        where = (f"above the noise floor (linear 3 x read_sigma = {floor:.3g})" if floor > 0
                 else "above zero")
        total = int(np.count_nonzero(usable))
        raise CaptureError(f"{label}: no signal: {count} of {total} usable pixels are {where}; a fit "
                           f"needs at least {MIN_SIGNAL_PIXELS}")


def _intrinsic(frame: Node, top: Node, key: str) -> float | None:
    for node in (frame, top):
        if node.has(key):
            return node[key].number(positive=key not in ("cx", "cy"))
    return None


def _read_views_from_transforms(node: Node, root: Path, noise: NoiseModel) -> list[View]:
    transforms_path, _ = resolve_inside(node, root)
    label = str(transforms_path)
    if not transforms_path.is_file():
        raise CaptureError(f"{label} ({node.file}: {node.path}): file not found")
    top = Node(load_json(transforms_path, label), "", label)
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
        path, _ = resolve_inside(file_node, root, base)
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
            image = decode_image(path, f"{path} ({file_node.file}: {file_node.path})")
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
    top = Node(load_json(scene_path, label), "", label)
    top.obj()
    top.check_keys(_SCENE_KEYS)
    version = top["format_version"]
    if version.value != FORMAT_VERSION or isinstance(version.value, bool):
        raise version.error(f"unsupported format_version {show(version.value)}; this lightfit reads version "
                            f"{FORMAT_VERSION}")
    name = top["name"].string() if top.has("name") else None

    if top.has("mesh") and top.has("normal_map"):
        raise top.error("give the geometry as either mesh (a mesh file) or normal_map (per-pixel normals), "
                        "not both")
    if not top.has("normal_map"):
        top["mesh"]  # noqa: B018 -- raises "mesh: required field is missing"
    texture = None
    if top.has("texture") and top.has("normal_map"):
        raise top["texture"].error("a texture needs a mesh with UVs; a normal_map capture has none")
    if top.has("texture"):
        texture_path, _ = resolve_inside(top["texture"], root)
        texture_label = f"{texture_path} ({label}: texture)"
        pixels, _ = read_image(texture_path, bit_depth=8, label=texture_label, allow_lossy=True)
        texture = srgb_to_linear_np(pixels)
    mesh = None
    if top.has("mesh"):
        mesh_path, _ = resolve_inside(top["mesh"], root)
        mesh = load_mesh(mesh_path, texture=texture, label=f"{mesh_path} ({label}: mesh)")

    material = material_from_node(top["material"])
    rig_spec, ambient, initial_ambient = _read_rig_spec(top["rig"])
    environment, initial_environment = _read_environment_spec(top["rig"])
    per_image = top["rig"]["per_image"].boolean() if top["rig"].has("per_image") else False
    if per_image and (tuple(spec.kind for spec in rig_spec) != ("directional",) or ambient
                      or environment is not None):
        kinds = ", ".join(spec.kind for spec in rig_spec) or "none"
        raise top["rig"]["per_image"].error(
            "one light per image with a shared material (photometric stereo, lightfit.photometric) needs "
            "rig.lights = [one directional light], rig.ambient false and no rig.environment; got lights ["
            f"{kinds}], ambient {str(ambient).lower()}, environment "
            f"{'none' if environment is None else environment}")
    fit = {"shininess": True, "ks": False, "albedo_scale": False}
    if top.has("fit"):
        fit_node = top["fit"]
        fit_node.check_keys(tuple(fit))
        for key in fit:
            if fit_node.has(key):
                fit[key] = fit_node[key].boolean()
    shading = top["shading"].choice(SHADING_MODES) if top.has("shading") else "pixel"
    if shading == "vertex" and mesh is None:
        raise top["shading"].error("per-vertex shading needs a mesh; a normal_map capture is shaded per "
                                   "pixel")
    specular_model = top["specular_model"].choice(SPECULAR_MODELS) if top.has("specular_model") else "phong"
    shadows = top["shadows"].boolean() if top.has("shadows") else None
    sensor, noise = _read_sensor(top.get("sensor"))

    if top.has("cameras") and top.has("images"):
        raise top["images"].error(
            "give either images (with cameras) or cameras (a transforms.json), not both")
    if top.has("cameras"):
        views = _read_views_from_transforms(top["cameras"], root, noise)
    else:
        views = _read_views_from_scene(top["images"], root, noise)
    if per_image and mesh is not None:
        for index, view in enumerate(views[1:], start=1):
            if not view.camera.same_as(views[0].camera, atol=1e-6):
                where = (f"{label}: images[{index}].camera" if top.has("images")
                         else f"{resolve_inside(top['cameras'], root)[0]}: frames[{index}]")
                raise CaptureError(f"{where}: rig.per_image (one light per image, shared material) needs "
                                   "every image taken by one camera (one G-buffer); this camera differs "
                                   "from the first")
    normal_map = None
    if mesh is None:
        if top.has("cameras"):
            raise top["normal_map"].error("a normal_map capture gives its camera in images[i].camera (the "
                                          "maps' pixel grid), not in a transforms.json")
        first = views[0].camera
        for index, view in enumerate(views[1:], start=1):
            if not view.camera.same_as(first, atol=1e-6):
                raise top["images"].items()[index]["camera"].error(
                    "every image of a normal_map capture must be taken by one camera (the normal map's "
                    "pixel grid): this camera differs from images[0].camera")
        normal_map = read_normal_map(top["normal_map"], root, first)
    for index, view in enumerate(views):
        if mesh is None:
            continue
        if not sees_mesh(mesh, view.camera):
            where = (f"{label}: images[{index}].camera" if top.has("images")
                     else f"{resolve_inside(top['cameras'], root)[0]}: frames[{index}].transform_matrix")
            raise CaptureError(
                f"{where}: the camera sees none of the mesh (check the pose and its convention: "
                "world-to-camera OpenCV in scene.json, camera-to-world OpenGL in transforms.json)")
    return Capture(root=root, mesh=mesh, material=material, rig_spec=rig_spec, ambient=ambient,
                   initial_ambient=initial_ambient, fit_shininess=fit["shininess"], fit_ks=fit["ks"],
                   fit_albedo_scale=fit["albedo_scale"], shading=shading, specular_model=specular_model,
                   sensor=sensor, noise=noise, views=tuple(views), name=name, shadows=shadows,
                   environment=environment, initial_environment=initial_environment, normal_map=normal_map,
                   per_image_lights=per_image)
