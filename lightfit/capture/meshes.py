"""Meshes on disk, read with trimesh (imported when first needed), and whether a camera sees a mesh."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lightfit.capture.types import CaptureError
from lightfit.scene import Camera, InvalidSceneError, Mesh
from lightfit.sensor import srgb_to_linear_np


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


def sees_mesh(mesh: Mesh, camera: Camera) -> bool:
    """Whether any of the mesh is in view: a vertex projects into the image, or (rarely needed) the rasterizer
    finds a covered pixel."""
    vertices = np.asarray(mesh.vertices, np.float64)
    cam = vertices @ np.asarray(camera.R, np.float64).T + np.asarray(camera.t, np.float64)
    z = cam[:, 2]
    front = np.ones_like(z, bool) if camera.orthographic else z > 1e-6
    if not front.any():
        return False
    if camera.orthographic:
        cam[:, 2] = 1.0
    projected = cam[front] @ np.asarray(camera.K, np.float64).T
    uv = projected[:, :2] / projected[:, 2:3]
    inside = ((uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width - 0.5) & (uv[:, 1] >= -0.5)
              & (uv[:, 1] <= camera.height - 0.5))
    if inside.any():
        return True
    from lightfit.raster import rasterize

    return bool(np.asarray(rasterize(mesh, camera).mask).any())
