"""Test objects built with trimesh, every one deterministic, centered at the origin and about unit size.

`SCENES` maps a name to a builder; `make_scene(name)` returns a `SceneGeometry`. All meshes are closed, wound
counter-clockwise seen from outside (trimesh's convention), with outward vertex normals.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import trimesh

from lightfit.sensor import srgb_to_linear_np


@dataclasses.dataclass(frozen=True, eq=False)
class SceneGeometry:
    """An object to photograph.

    Attributes:
        name: the scene's name (a key of `SCENES`).
        mesh: the ``trimesh.Trimesh`` (UVs in ``mesh.visual.uv`` when textured).
        texture: linear RGB ``(Ht, Wt, 3)`` albedo texture in ``[0, 1]``, or ``None``.
        part_faces: number of faces of each object, in order (one entry for single objects); the faces of
            object ``k`` are the ``part_faces[k]`` faces after those of objects ``0..k-1``.
    """

    name: str
    mesh: trimesh.Trimesh
    texture: np.ndarray | None = None
    part_faces: tuple[int, ...] = ()

    @property
    def radius(self) -> float:
        """Radius of the bounding sphere about the origin."""
        return float(np.max(np.linalg.norm(np.asarray(self.mesh.vertices), axis=1)))

    def part_of_face(self, face_ids: np.ndarray) -> np.ndarray:
        """The object index of each face id (-1 stays -1, background)."""
        bounds = np.cumsum(self.part_faces)
        face_ids = np.asarray(face_ids)
        return np.where(face_ids < 0, -1, np.searchsorted(bounds, face_ids, side="right"))


def _rotation(axis: str, degrees: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.deg2rad(degrees), {"x": [1, 0, 0], "y": [0, 1, 0],
                                                                         "z": [0, 0, 1]}[axis])


def _single(name: str, mesh: trimesh.Trimesh, texture: np.ndarray | None = None) -> SceneGeometry:
    return SceneGeometry(name=name, mesh=mesh, texture=texture, part_faces=(len(mesh.faces),))


def sphere(subdivisions: int = 4) -> SceneGeometry:
    """Unit icosphere (``subdivisions=4``: 2562 vertices, 5120 faces)."""
    return _single("sphere", trimesh.creation.icosphere(subdivisions=subdivisions))


def torus() -> SceneGeometry:
    """Torus of outer radius 1 (major 0.7, minor 0.3), tilted 50 degrees about x so that the hole shows."""
    mesh = trimesh.creation.torus(0.7, 0.3, major_sections=64, minor_sections=32)
    mesh.apply_transform(_rotation("x", -50.0))
    return _single("torus", mesh)


def ellipsoid(subdivisions: int = 4) -> SceneGeometry:
    """A convex ellipsoid with semi-axes 1.0 x 0.75 x 0.55, turned 30 degrees about y and 20 about x (normals
    not the sphere's: every normal direction is seen once, but unevenly)."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    mesh.apply_transform(np.diag([1.0, 0.75, 0.55, 1.0]))
    mesh.apply_transform(_rotation("x", 20.0) @ _rotation("y", 30.0))
    return _single("ellipsoid", trimesh.Trimesh(mesh.vertices, mesh.faces))


def box() -> SceneGeometry:
    """A 1.2 x 0.9 x 0.7 box with split vertices, so that each face has its own flat normal."""
    mesh = trimesh.creation.box(extents=(1.2, 0.9, 0.7))
    mesh.apply_transform(_rotation("y", 25.0))
    mesh.unmerge_vertices()
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)  # normals from the now-flat faces
    return _single("box", mesh)


def capsule() -> SceneGeometry:
    """A capsule of radius 0.4 and total length 1.8, its axis along y tilted 20 degrees toward x."""
    mesh = trimesh.creation.capsule(height=1.0, radius=0.4, count=[32, 32])
    mesh.apply_transform(_rotation("z", -20.0) @ _rotation("x", -90.0))
    return _single("capsule", mesh)


def blob(subdivisions: int = 4) -> SceneGeometry:
    """A non-convex organic shape: an icosphere displaced radially by a fixed sum of sinusoids (radius
    ``0.65 .. 1.0``), with dents deep enough to shadow and to hide parts of itself from some views."""
    base = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(base.vertices)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    bump = (0.55 * np.sin(3.0 * x + 0.5) * np.sin(2.0 * y + 1.3) * np.sin(2.5 * z + 0.7)
            + 0.30 * np.sin(4.0 * x - 2.0 * z + 0.3) + 0.25 * np.cos(5.0 * y + 1.1 * x))
    bump = (bump - bump.min()) / (bump.max() - bump.min())
    radius = 0.65 + 0.35 * bump
    mesh = trimesh.Trimesh(v * radius[:, None], np.asarray(base.faces), process=False)
    return _single("blob", mesh)


def _uv_sphere(n_lat: int = 32, n_lon: int = 64) -> trimesh.Trimesh:
    """A latitude-longitude sphere with a duplicated seam column, so that UVs from spherical coordinates
    interpolate correctly across every triangle: ``u = longitude / 2 pi``, ``v = 1 - colatitude / pi``."""
    colat = np.linspace(0.0, np.pi, n_lat + 1)
    lon = np.linspace(0.0, 2.0 * np.pi, n_lon + 1)
    th, ph = np.meshgrid(colat, lon, indexing="ij")  # (n_lat + 1, n_lon + 1)
    vertices = np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], axis=-1)
    vertices = vertices.reshape(-1, 3)
    uv = np.stack([ph / (2 * np.pi), 1.0 - th / np.pi], axis=-1).reshape(-1, 2)
    index = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    # Counter-clockwise seen from outside; skip the degenerate halves of the pole quads.
    upper = np.stack([a, c, d], axis=-1)[:-1].reshape(-1, 3)  # degenerate in the last row (south pole)
    lower = np.stack([a, d, b], axis=-1)[1:].reshape(-1, 3)  # degenerate in the first row (north pole)
    faces = np.concatenate([upper, lower])
    visual = trimesh.visual.TextureVisuals(uv=uv)
    mesh = trimesh.Trimesh(vertices, faces, visual=visual, process=False)
    # The exact sphere normals (trimesh's face averaging would bend them at the seam and poles).
    mesh.vertex_normals = vertices
    return mesh


def checker_texture(width: int = 256, height: int = 128, squares: tuple[int, int] = (16, 8)) -> np.ndarray:
    """A procedural linear albedo map: a checkerboard (albedo 1.0 / 0.35) under a warm-to-cool gradient."""
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    uu, vv = np.meshgrid(u, v)
    check = ((np.floor(uu * squares[0]) + np.floor(vv * squares[1])) % 2 == 0)
    base = np.where(check, 1.0, 0.35)[..., None]
    gradient = np.stack([0.9 + 0.1 * uu, 0.75 + 0.25 * vv, 1.0 - 0.3 * uu], axis=-1)
    srgb = np.clip(base * gradient, 0.0, 1.0)
    return srgb_to_linear_np(np.round(srgb * 255) / 255)  # exactly representable in an 8-bit PNG


def textured_sphere() -> SceneGeometry:
    """A unit UV sphere with a procedural checker texture (UVs from spherical coordinates)."""
    return _single("textured_sphere", _uv_sphere(), checker_texture())


def two_objects() -> SceneGeometry:
    """Two objects in one mesh: a sphere (radius 0.45) upper left and a box lower right, both in view from
    every camera of `data_synth.rigs.ring` (they never line up along a viewing ray)."""
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.45)
    ball.apply_translation((-0.5, 0.3, 0.0))
    cube = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    cube.apply_transform(_rotation("y", 30.0) @ _rotation("x", 20.0))
    cube.apply_translation((0.5, -0.35, 0.0))
    cube.unmerge_vertices()
    cube = trimesh.Trimesh(cube.vertices, cube.faces, process=False)
    vertices = np.concatenate([ball.vertices, cube.vertices])
    faces = np.concatenate([ball.faces, cube.faces + len(ball.vertices)])
    normals = np.concatenate([ball.vertex_normals, cube.vertex_normals])
    mesh = trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False)
    return SceneGeometry(name="two_objects", mesh=mesh, part_faces=(len(ball.faces), len(cube.faces)))


SCENES: dict[str, Callable[[], SceneGeometry]] = {
    "sphere": sphere, "ellipsoid": ellipsoid, "torus": torus, "box": box, "capsule": capsule, "blob": blob,
    "textured_sphere": textured_sphere, "two_objects": two_objects,
}


def make_scene(name: str) -> SceneGeometry:
    """Build the scene called ``name`` (a key of `SCENES`)."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; expected one of {', '.join(SCENES)}")
    return SCENES[name]()
