"""The DiLiGenT photometric-stereo layout, read and converted once into a lightfit capture folder.

DiLiGenT (Shi et al., CVPR 2016) keeps one object per folder: ``filenames.txt`` (one image per line),
``light_directions.txt`` and ``light_intensities.txt`` (one row per image: a unit vector toward the light,
and its RGB intensity on a relative scale), ``mask.png``, ``Normal_gt.mat`` (MATLAB, variable ``Normal_gt``,
``(H, W, 3)`` unit normals) and 16-bit linear RGB PNGs. Its frame: camera coordinates, x right, y **up**, z
**toward the camera**, orthographic view direction ``(0, 0, 1)``.

**Conversion.** lightfit's world here is the OpenCV frame of an orthographic camera (x right, y down, z
forward, away from the viewer): ``v_lightfit = diag(1, -1, -1) v_diligent`` for every normal and light
direction (a rotation by 180 degrees about x, so handedness is kept). The camera is orthographic with
``R = I``, ``t = 0`` and ``K = [[1, 0, (W - 1) / 2], [0, 1, (H - 1) / 2], [0, 0, 1]]`` (one world unit per
pixel, origin at the image center); its view direction toward the camera is ``(0, 0, -1)``, DiLiGenT's
``(0, 0, 1)``. Images are read with OpenCV (BGR) and stored as RGB.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from lightfit.capture.types import CaptureError, LightSpec, NormalMap, Truth
from lightfit.scene import AmbientLight, Camera, DirectionalLight, LightRig, Material, intrinsics
from lightfit.sensor import NoiseModel, Sensor

# DiLiGenT camera frame (x right, y up, z toward the camera) to OpenCV (x right, y down, z forward).
DILIGENT_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
PER_IMAGE_TRUTH_KEY = "per_image_lights"


@dataclasses.dataclass(frozen=True, eq=False)
class DiligentObject:
    """One DiLiGenT object, converted to lightfit's frame (module docstring).

    Attributes:
        names: image file names, in ``filenames.txt`` order.
        images: ``(N, H, W, 3)`` uint16 RGB codes.
        mask: ``(H, W)`` bool.
        normals: ``(H, W, 3)`` unit normals, lightfit/OpenCV frame (zero off the mask).
        directions: ``(N, 3)`` unit vectors toward each image's light, lightfit/OpenCV frame.
        intensities: ``(N, 3)`` calibrated RGB intensities (relative scale).
        camera: the orthographic camera.
    """

    names: tuple[str, ...]
    images: np.ndarray
    mask: np.ndarray
    normals: np.ndarray
    directions: np.ndarray
    intensities: np.ndarray
    camera: Camera


def _rows(path: Path, count: int) -> np.ndarray:
    if not path.is_file():
        raise CaptureError(f"{path}: file not found (a DiLiGenT folder has filenames.txt, "
                           "light_directions.txt, light_intensities.txt, mask.png, Normal_gt.mat)")
    try:
        rows = np.atleast_2d(np.loadtxt(path, dtype=np.float64))
    except ValueError as error:
        raise CaptureError(f"{path}: expected rows of 3 numbers ({error})") from None
    if rows.shape != (count, 3) or not np.all(np.isfinite(rows)):
        raise CaptureError(f"{path}: expected {count} rows of 3 finite numbers (one per image in "
                           f"filenames.txt), got shape {rows.shape}")
    return rows


def read_diligent(path: str | os.PathLike) -> DiligentObject:
    """Read a DiLiGenT object folder and convert it to lightfit's frame.

    Raises:
        CaptureError: naming the file: a missing file, rows that do not match ``filenames.txt``, images of
            another size or bit depth than 16-bit RGB, a mask that covers nothing, normals that are not unit.
    """
    import cv2
    import scipy.io

    from lightfit.capture.images import decode_image, read_mask

    root = Path(path)
    if not root.is_dir():
        raise CaptureError(f"{root}: DiLiGenT folder not found")
    names_file = root / "filenames.txt"
    if not names_file.is_file():
        raise CaptureError(f"{names_file}: file not found (is {root} a DiLiGenT object folder?)")
    names = tuple(line.strip() for line in names_file.read_text().splitlines() if line.strip())
    if not names:
        raise CaptureError(f"{names_file}: lists no image")
    directions = _rows(root / "light_directions.txt", len(names))
    intensities = _rows(root / "light_intensities.txt", len(names))
    norms = np.linalg.norm(directions, axis=1)
    if np.any(np.abs(norms - 1.0) > 0.02):
        raise CaptureError(f"{root / 'light_directions.txt'}: expected unit vectors, found a length of "
                           f"{norms[np.argmax(np.abs(norms - 1))]:.3g}")
    normal_file = root / "Normal_gt.mat"
    if not normal_file.is_file():
        raise CaptureError(f"{normal_file}: file not found")
    try:
        normals = np.asarray(scipy.io.loadmat(str(normal_file))["Normal_gt"], np.float64)
    except (KeyError, ValueError, OSError) as error:
        raise CaptureError(f"{normal_file}: cannot read the variable Normal_gt ({error})") from None
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise CaptureError(f"{normal_file}: Normal_gt: expected (H, W, 3), got {normals.shape}")
    height, width = normals.shape[:2]
    mask = read_mask(root / "mask.png", width=width, height=height)
    length = np.linalg.norm(normals, axis=2)
    mask &= np.isfinite(length) & (np.abs(length - 1.0) < 0.05)
    if not mask.any():
        raise CaptureError(f"{normal_file}: no unit normal inside mask.png")
    images = []
    for name in names:
        image_path = root / name
        image = decode_image(image_path, str(image_path))
        if image.dtype != np.uint16 or image.ndim != 3 or image.shape[2] < 3:
            raise CaptureError(f"{image_path}: expected a 16-bit RGB PNG, got {image.dtype} {image.shape}")
        if image.shape[:2] != (height, width):
            raise CaptureError(f"{image_path}: image is {image.shape[1]}x{image.shape[0]}, Normal_gt is "
                               f"{width}x{height}")
        images.append(cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_BGR2RGB))
    camera = Camera(K=intrinsics(1.0, 1.0, (width - 1) / 2.0, (height - 1) / 2.0), R=np.eye(3), t=np.zeros(3),
                    width=int(width), height=int(height), model="orthographic")
    converted = np.where(mask[..., None], normals @ DILIGENT_TO_OPENCV.T, 0.0)
    return DiligentObject(names=names, images=np.stack(images), mask=mask, normals=converted,
                          directions=directions @ DILIGENT_TO_OPENCV.T, intensities=intensities,
                          camera=camera)


def per_image_truth(truth: Truth) -> list[DirectionalLight]:
    """The per-image true lights of an imported photometric-stereo capture (``truth.json`` ``extra``)."""
    entries = truth.extra.get(PER_IMAGE_TRUTH_KEY)
    if not entries:
        raise CaptureError(f"truth.json: extra.{PER_IMAGE_TRUTH_KEY}: not present (not a per-image capture)")
    return [DirectionalLight(np.asarray(e["direction"], np.float64), np.asarray(e["intensity"], np.float64))
            for e in entries]


def import_diligent(source: str | os.PathLike, out: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Convert a DiLiGenT object folder into a lightfit capture folder at ``out``.

    The capture: a ``normal_map`` (the ground-truth normals and mask, world = the orthographic camera's
    OpenCV frame), one 16-bit linear image per light, ``rig.per_image`` with one directional light per image
    and no ambient, a material with ``kd = 1`` (the albedo scale is the gauge: intensities come out as
    albedo x intensity), ``ks = 0.1`` and Blinn-Phong ``n = 50`` as initial guesses with both fitted, and a
    ``truth.json`` holding the calibrated lights (``extra.per_image_lights``, lightfit frame).
    """
    from lightfit.capture.writer import write_capture

    obj = read_diligent(source)
    normal_map = NormalMap(camera=obj.camera, normals=obj.normals, mask=obj.mask)
    lights = [{"direction": [float(x) for x in d], "intensity": [float(x) for x in i]}
              for d, i in zip(obj.directions, obj.intensities, strict=True)]
    material = Material(ka=0.0, kd=1.0, ks=0.1, shininess=50.0)
    truth = Truth(rig=LightRig([DirectionalLight(obj.directions[0], obj.intensities[0])], AmbientLight(0.0)),
                  material=material, noise=NoiseModel(bit_depth=16, srgb=False), scene="diligent",
                  extra={PER_IMAGE_TRUTH_KEY: lights, "source": str(Path(source)),
                         "images": list(obj.names),
                         "frame": "lightfit/OpenCV: v = diag(1, -1, -1) v_diligent"})
    return write_capture(out, mesh=None, normal_map=normal_map, material=material,
                         cameras=[obj.camera] * len(obj.names), images=list(obj.images),
                         rig_spec=[LightSpec("directional")], ambient=False,
                         sensor=Sensor(exposure=1.0, srgb=False), noise=NoiseModel(bit_depth=16, srgb=False),
                         fit_shininess=True, fit_ks=True, specular_model="blinn",
                         name=f"diligent {Path(source).name}", truth=truth, per_image_lights=True,
                         overwrite=overwrite)
