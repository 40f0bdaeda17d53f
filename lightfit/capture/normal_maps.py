"""Normal-map geometry in a capture folder: ``scene.json``'s ``normal_map`` block, read and written.

Arrays are NumPy ``.npy`` files (float, no pickles): ``normals`` ``(H, W, 3)``, optional ``depth`` ``(H, W)``
and ``position`` ``(H, W, 3)``; the mask is an 8-bit PNG (nonzero = object). ``frame`` says whether the
normals are in world space (default) or in the camera's OpenCV frame (x right, y down, z forward; converted
once with ``R^T``). The maps are on the pixel grid of the capture's camera: every image must share it.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from lightfit.capture.atomic import write_bytes
from lightfit.capture.images import read_mask, write_mask
from lightfit.capture.nodes import Node, resolve_inside
from lightfit.capture.types import CaptureError, NormalMap
from lightfit.scene import Camera

NORMAL_MAP_KEYS = ("normals", "mask", "depth", "position", "frame")
NORMAL_FRAMES = ("world", "camera")
# Normals on the mask must have a length within this of 1 (a map of unit vectors, not of encoded colors).
UNIT_TOLERANCE = 0.05


def _read_array(node: Node, root: Path, shape: tuple[int, ...]) -> tuple[np.ndarray, str]:
    path, relative = resolve_inside(node, root)
    label = f"{path} ({node.file}: {node.path})"
    if not path.is_file():
        raise CaptureError(f"{label}: file not found")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise CaptureError(f"{label}: not a NumPy .npy array ({error})") from None
    if not np.issubdtype(array.dtype, np.floating) or array.shape != shape:
        raise CaptureError(f"{label}: expected a float array of shape {shape}, got {array.dtype} "
                           f"{array.shape}")
    return array.astype(np.float64), relative


def read_normal_map(node: Node, root: Path, camera: Camera) -> NormalMap:
    """Read and validate ``scene.json``'s ``normal_map`` block for ``camera``'s pixel grid.

    Raises:
        CaptureError: naming the file and field: missing or unreadable arrays, wrong shapes, an empty mask,
            non-finite or non-unit normals (or non-finite depth/position) on the mask.
    """
    node.obj()
    node.check_keys(NORMAL_MAP_KEYS)
    height, width = camera.height, camera.width
    normals, normals_file = _read_array(node["normals"], root, (height, width, 3))
    files = {"normals": normals_file}
    if node.has("mask"):
        mask_path, files["mask"] = resolve_inside(node["mask"], root)
        mask = read_mask(mask_path, width=width, height=height,
                         label=f"{mask_path} ({node.file}: {node.path}.mask)")
    else:
        mask = np.linalg.norm(np.nan_to_num(normals), axis=-1) > 0
    label = f"{root / files['normals']} ({node.file}: {node.path}.normals)"
    if not mask.any():
        raise CaptureError(f"{label}: no pixel has a normal (all zero) and no mask is given")
    on = normals[mask]
    if not np.all(np.isfinite(on)):
        raise CaptureError(f"{label}: {int(np.sum(~np.isfinite(on).all(axis=1)))} normals on the mask are "
                           "NaN or infinite")
    length = np.linalg.norm(on, axis=1)
    if np.any(np.abs(length - 1.0) > UNIT_TOLERANCE):
        worst = float(length[np.argmax(np.abs(length - 1.0))])
        raise CaptureError(f"{label}: expected unit normals on the mask (length 1 +- {UNIT_TOLERANCE}), "
                           f"found length {worst:.3g}")
    frame = node["frame"].choice(NORMAL_FRAMES) if node.has("frame") else "world"
    if frame == "camera":  # n_world = R^T n_cam
        normals = normals @ np.asarray(camera.R, np.float64)
    depth = position = None
    if node.has("depth"):
        depth, files["depth"] = _read_array(node["depth"], root, (height, width))
        if not np.all(np.isfinite(depth[mask])):
            raise node["depth"].error("depth is NaN or infinite on the mask")
    if node.has("position"):
        position, files["position"] = _read_array(node["position"], root, (height, width, 3))
        if not np.all(np.isfinite(position[mask])):
            raise node["position"].error("position is NaN or infinite on the mask")
    if depth is None and position is None and not camera.orthographic:
        raise node.error("a pinhole camera needs a depth or position map (the view direction depends on "
                         "where the surface is); give one, or use an orthographic camera")
    return NormalMap(camera=camera, normals=normals, mask=mask, depth=depth, position=position, files=files)


def _write_array(path: Path, array: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array, np.float32), allow_pickle=False)
    write_bytes(path, buffer.getvalue())


def write_normal_map(root: Path, normal_map: NormalMap, folder: str = "geometry") -> dict:
    """Write the maps under ``root / folder`` (world-space normals) and return the ``normal_map`` block."""
    (root / folder).mkdir(exist_ok=True)
    block = {"normals": f"{folder}/normals.npy", "mask": f"{folder}/mask.png"}
    normals = np.where(normal_map.mask[..., None], normal_map.normals, 0.0)
    _write_array(root / block["normals"], normals)
    write_mask(root / block["mask"], normal_map.mask)
    for key in ("depth", "position"):
        value = getattr(normal_map, key)
        if value is not None:
            block[key] = f"{folder}/{key}.npy"
            _write_array(root / block[key], value)
    return block
