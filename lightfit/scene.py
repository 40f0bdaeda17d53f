"""Scene types: mesh, pinhole camera, Phong material and lights, as small ``eqx.Module`` pytrees.

Conventions (see the README):

* World units are arbitrary but consistent; scenes in this project are O(1) in size.
* Camera: OpenCV pinhole. ``x_cam = R @ x_world + t``; camera axes x right, y down, z forward; a pixel's
  center sits at integer coordinates ``(u, v) = (column, row)`` of ``K``'s image plane. An orthographic camera
  (``model="orthographic"``) shares the frame: view direction +z in camera space, ``(u, v, 1) = K (x, y, 1)``
  (``fx``, ``fy``: pixels per world unit).
* Light directions point *from the surface toward the light* and are unit vectors in world space.
* Colors and intensities are linear RGB, shape ``(3,)``.

Arrays are the only pytree leaves; structure (image size, area-light sample count) is static.
Value checks (finite vertices, face indices in range, ...) happen where data enters: ``Mesh.from_arrays``,
``Mesh.from_trimesh`` and the capture reader. Constructors only check shapes, so they also work under ``jit``.
"""

from __future__ import annotations

from typing import Union

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from lightfit.numerics import safe_normalize


def _float_array(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _rgb(x: ArrayLike) -> Array:
    """A scalar or an RGB triple as a ``(3,)`` float array."""
    x = _float_array(x)
    return x if x.ndim and x.shape[-1] == 3 else jnp.broadcast_to(x, (3,))


def _vec3(x: ArrayLike) -> Array:
    return _float_array(x)


class InvalidSceneError(ValueError):
    """A scene, mesh or camera that cannot be rendered; the message names the field and what was expected."""


# --------------------------------------------------------------------------------------------------- mesh


class Mesh(eqx.Module):
    """A triangle mesh with per-vertex normals and optional per-vertex colors or a UV-mapped albedo texture.

    Attributes:
        vertices: ``(V, 3)`` world-space positions.
        faces: ``(F, 3)`` vertex indices, counter-clockwise seen from outside (trimesh's winding).
        vertex_normals: ``(V, 3)`` unit normals, pointing outward.
        vertex_colors: ``(V, 3)`` linear RGB albedo multipliers in ``[0, 1]``, or ``None``.
        uvs: ``(V, 2)`` texture coordinates in ``[0, 1]`` (v = 0 at the bottom of the texture image),
            or ``None``.
        texture: ``(Ht, Wt, 3)`` linear RGB albedo image (row 0 at the top), or ``None``; needs ``uvs``.
    """

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    vertex_normals: Float[Array, "V 3"]
    vertex_colors: Float[Array, "V 3"] | None = None
    uvs: Float[Array, "V 2"] | None = None
    texture: Float[Array, "Ht Wt 3"] | None = None

    def __check_init__(self):
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise InvalidSceneError(f"mesh.vertices: expected shape (V, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise InvalidSceneError(f"mesh.faces: expected shape (F, 3), got {self.faces.shape}")
        if self.vertex_normals.shape != self.vertices.shape:
            raise InvalidSceneError(
                f"mesh.vertex_normals: expected shape {self.vertices.shape}, got {self.vertex_normals.shape}")
        if self.vertex_colors is not None and self.vertex_colors.shape != self.vertices.shape:
            raise InvalidSceneError(
                f"mesh.vertex_colors: expected shape {self.vertices.shape}, got {self.vertex_colors.shape}")
        if (self.texture is None) != (self.uvs is None):
            raise InvalidSceneError("mesh.texture and mesh.uvs must be given together")
        if self.uvs is not None and self.uvs.shape != (self.vertices.shape[0], 2):
            raise InvalidSceneError(
                f"mesh.uvs: expected shape ({self.vertices.shape[0]}, 2), got {self.uvs.shape}"
            )
        if self.texture is not None and (self.texture.ndim != 3 or self.texture.shape[2] != 3):
            raise InvalidSceneError(f"mesh.texture: expected shape (Ht, Wt, 3), got {self.texture.shape}")

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def albedo_source(self) -> str:
        """``"texture"``, ``"vertex"`` or ``"constant"``: where the per-point albedo multiplier comes from."""
        if self.texture is not None:
            return "texture"
        if self.vertex_colors is not None:
            return "vertex"
        return "constant"

    @classmethod
    def from_arrays(cls, vertices: ArrayLike, faces: ArrayLike, vertex_normals: ArrayLike | None = None,
                    vertex_colors: ArrayLike | None = None, uvs: ArrayLike | None = None,
                    texture: ArrayLike | None = None, *, name: str = "mesh") -> Mesh:
        """Validate host arrays and build a mesh; missing normals are computed (area-weighted face normals).

        Raises:
            InvalidSceneError: naming ``name`` and the field, for non-finite vertices, no faces, face indices
                out of range, or arrays of the wrong shape.
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
            raise InvalidSceneError(
                f"{name}: vertices must have shape (V, 3) with V > 0, got {vertices.shape}"
            )
        if not np.all(np.isfinite(vertices)):
            bad = int(np.count_nonzero(~np.isfinite(vertices).all(axis=1)))
            raise InvalidSceneError(f"{name}: {bad} vertices are NaN or infinite")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise InvalidSceneError(f"{name}: the mesh has no triangle faces (faces shape {faces.shape})")
        if not np.issubdtype(faces.dtype, np.integer):
            raise InvalidSceneError(f"{name}: face indices must be integers, got {faces.dtype}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise InvalidSceneError(
                f"{name}: face indices must lie in [0, {len(vertices) - 1}], "
                f"found [{faces.min()}, {faces.max()}]"
            )
        if vertex_normals is None:
            vertex_normals = area_weighted_vertex_normals(vertices, faces)
        vertex_normals = np.asarray(vertex_normals, dtype=np.float64)
        if vertex_normals.shape != vertices.shape or not np.all(np.isfinite(vertex_normals)):
            raise InvalidSceneError(f"{name}: vertex normals must be finite with shape {vertices.shape}")
        norms = np.linalg.norm(vertex_normals, axis=1, keepdims=True)
        vertex_normals = np.where(norms > 0, vertex_normals / np.where(norms > 0, norms, 1.0), 0.0)
        if vertex_colors is not None:
            vertex_colors = np.asarray(vertex_colors, dtype=np.float64)
            if vertex_colors.shape != vertices.shape or not np.all(np.isfinite(vertex_colors)):
                raise InvalidSceneError(f"{name}: vertex colors must be finite with shape {vertices.shape}")
        if (texture is None) != (uvs is None):
            raise InvalidSceneError(f"{name}: a texture needs per-vertex UVs and UVs need a texture")
        if texture is not None:
            uvs = np.asarray(uvs, dtype=np.float64)
            texture = np.asarray(texture, dtype=np.float64)
            if uvs.shape != (len(vertices), 2) or not np.all(np.isfinite(uvs)):
                raise InvalidSceneError(f"{name}: UVs must be finite with shape ({len(vertices)}, 2)")
            if texture.ndim != 3 or texture.shape[2] != 3 or not np.all(np.isfinite(texture)):
                raise InvalidSceneError(
                    f"{name}: texture must be a finite (H, W, 3) image, got {texture.shape}"
                )
        as_float = _float_array
        return cls(
            vertices=as_float(vertices),
            faces=jnp.asarray(faces, dtype=jnp.int32),
            vertex_normals=as_float(vertex_normals),
            vertex_colors=None if vertex_colors is None else as_float(vertex_colors),
            uvs=None if uvs is None else as_float(uvs),
            texture=None if texture is None else as_float(texture),
        )

    @classmethod
    def from_trimesh(cls, mesh, *, texture: ArrayLike | None = None, name: str = "mesh") -> Mesh:
        """Build from a ``trimesh.Trimesh``, keeping its ``vertex_normals`` and, where present, vertex colors
        (sRGB 8-bit in trimesh, converted to linear) or a UV texture (``visual.uv`` + ``material.image``).

        ``texture`` overrides the material image with a linear ``(Ht, Wt, 3)`` float array.
        """
        from lightfit.sensor import srgb_to_linear_np  # local: keeps the import graph acyclic

        vertex_colors = uvs = None
        visual = getattr(mesh, "visual", None)
        kind = getattr(visual, "kind", None)
        if kind == "vertex":
            rgb = np.asarray(visual.vertex_colors)[:, :3].astype(np.float64) / 255.0
            vertex_colors = srgb_to_linear_np(rgb)
        elif kind == "texture" and getattr(visual, "uv", None) is not None:
            uvs = np.asarray(visual.uv, dtype=np.float64)
            if texture is None:
                image = getattr(getattr(visual, "material", None), "image", None)
                if image is not None:
                    texture = srgb_to_linear_np(np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0)
            if texture is None:
                uvs = None
        elif texture is not None:
            raise InvalidSceneError(f"{name}: a texture was given but the mesh has no UV coordinates")
        return cls.from_arrays(
            np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.vertex_normals),
            vertex_colors=vertex_colors, uvs=uvs, texture=texture, name=name)


def area_weighted_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals as the area-weighted sum of adjacent face normals (host NumPy)."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    face_normals = np.cross(v1 - v0, v2 - v0)  # length = 2 * area: the area weighting for free
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], face_normals)
    norms = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.where(norms > 0, normals / np.where(norms > 0, norms, 1.0), 0.0)


# ------------------------------------------------------------------------------------------------- camera


CAMERA_MODELS = ("pinhole", "orthographic")


class Camera(eqx.Module):
    """OpenCV pinhole camera, or an orthographic camera in the same frame.

    Attributes:
        K: ``(3, 3)`` intrinsics in pixels, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``; pixel centers at
            integer ``(u, v)``, so the image center of a ``W x H`` image is ``((W - 1) / 2, (H - 1) / 2)``.
            Pinhole: ``(u, v, 1) ~ K x_cam``. Orthographic: ``(u, v, 1) = K (x_cam, y_cam, 1)``, so ``fx``,
            ``fy`` are pixels per world unit and ``cx``, ``cy`` the pixel of the camera's axis.
        R: ``(3, 3)`` world-to-camera rotation.
        t: ``(3,)`` world-to-camera translation: ``x_cam = R @ x_world + t``.
        width: image width in pixels (static).
        height: image height in pixels (static).
        model: ``"pinhole"`` (default) or ``"orthographic"`` (static). Both look along camera +z (x right, y
            down); an orthographic camera sees every point along the axis (no near plane) and its view
            direction is the same everywhere (`view_direction`).
    """

    K: Float[Array, "3 3"] = eqx.field(converter=_float_array)
    R: Float[Array, "3 3"] = eqx.field(converter=_float_array)
    t: Float[Array, "3"] = eqx.field(converter=_float_array)
    width: int = eqx.field(static=True, default=64)
    height: int = eqx.field(static=True, default=64)
    model: str = eqx.field(static=True, default="pinhole")

    def __check_init__(self):
        if self.K.shape[-2:] != (3, 3) or self.R.shape[-2:] != (3, 3) or self.t.shape[-1:] != (3,):
            raise InvalidSceneError(
                f"camera: expected K (3, 3), R (3, 3), t (3,), "
                f"got {self.K.shape}, {self.R.shape}, {self.t.shape}"
            )
        if not (isinstance(self.width, int) and isinstance(self.height, int) and self.width > 0
                and self.height > 0):
            raise InvalidSceneError(
                f"camera: width and height must be positive ints, got {self.width}x{self.height}"
            )
        if self.model not in CAMERA_MODELS:
            raise InvalidSceneError(f"camera: model must be one of {CAMERA_MODELS}, got {self.model!r}")

    def same_as(self, other: Camera, atol: float = 1e-9) -> bool:
        """Whether ``other`` is the same camera (model, size, ``K``, ``R``, ``t`` within ``atol``; host)."""
        return (self.model == other.model and self.width == other.width and self.height == other.height
                and all(np.allclose(np.asarray(getattr(self, k)), np.asarray(getattr(other, k)), rtol=0,
                                    atol=atol) for k in ("K", "R", "t")))

    @property
    def orthographic(self) -> bool:
        return self.model == "orthographic"

    @property
    def view_direction(self) -> Float[Array, "3"]:
        """Orthographic cameras: the unit world direction from the scene toward the camera, ``-R^T e_z``."""
        return -self.R[..., 2, :]

    def toward_camera(self, points: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3"]:
        """Unit vectors ``(..., 3)`` from world ``points`` toward the camera: toward its center (pinhole) or
        the constant `view_direction` (orthographic)."""
        points = jnp.asarray(points)
        if self.orthographic:
            return jnp.broadcast_to(self.view_direction, points.shape).astype(points.dtype)
        return safe_normalize(self.center - points)

    @property
    def center(self) -> Float[Array, "3"]:
        """Camera center in world coordinates, ``-R^T t`` (for an orthographic camera: the point of its axis
        at ``z_cam = 0``)."""
        return -self.R.T @ self.t

    def world_to_camera(self, points: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3"]:
        return jnp.asarray(points) @ self.R.T + self.t

    def project(self, points: Float[ArrayLike, "... 3"]) -> tuple[Float[Array, "... 2"], Float[Array, "..."]]:
        """World points to pixel coordinates ``(u, v)`` and camera-space depth ``z``."""
        cam = self.world_to_camera(points)
        z = cam[..., 2]
        if self.orthographic:
            return cam[..., :2] @ self.K[:2, :2].T + self.K[:2, 2], z
        homogeneous = cam @ self.K.T
        return homogeneous[..., :2] / z[..., None], z

    @classmethod
    def look_at(cls, eye: ArrayLike, target: ArrayLike = (0.0, 0.0, 0.0), up: ArrayLike = (0.0, 1.0, 0.0), *,
                fov_y_degrees: float = 40.0, width: int = 64, height: int = 64) -> Camera:
        """A camera at ``eye`` looking at ``target`` with world ``up`` pointing up in the image.

        ``fov_y_degrees`` is the full vertical field of view; pixels are square and the principal point is the
        image center.
        """
        eye = np.asarray(eye, dtype=np.float64)
        forward = np.asarray(target, dtype=np.float64) - eye
        if np.linalg.norm(forward) == 0:
            raise InvalidSceneError("camera.look_at: eye and target coincide")
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, np.asarray(up, dtype=np.float64))  # OpenCV x = y_cam x z_cam = (-up) x fwd
        if np.linalg.norm(right) < 1e-9:
            raise InvalidSceneError("camera.look_at: up is parallel to the viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])
        t = -R @ eye
        focal = 0.5 * height / np.tan(0.5 * np.deg2rad(fov_y_degrees))
        K = intrinsics(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0)
        return cls(K=K, R=R, t=t, width=int(width), height=int(height))

    @classmethod
    def orthographic_look_at(cls, direction: ArrayLike, target: ArrayLike = (0.0, 0.0, 0.0),
                             up: ArrayLike = (0.0, 1.0, 0.0), *, scale: float, width: int = 64,
                             height: int = 64, distance: float = 10.0) -> Camera:
        """An orthographic camera looking at ``target`` from ``direction`` (unit vector from the target toward
        the camera), world ``up`` up in the image, ``scale`` pixels per world unit, ``target`` at the image
        center; the camera's ``z = 0`` plane is ``distance`` in front of the target."""
        eye = np.asarray(target, np.float64) + distance * np.asarray(direction, np.float64) / max(
            float(np.linalg.norm(direction)), 1e-300)
        pose = cls.look_at(eye, target, up, width=width, height=height)
        K = intrinsics(scale, scale, (width - 1) / 2.0, (height - 1) / 2.0)
        return cls(K=K, R=pose.R, t=pose.t, width=int(width), height=int(height), model="orthographic")

    @classmethod
    def from_opengl(cls, camera_to_world: ArrayLike, K: ArrayLike, *, width: int, height: int) -> Camera:
        """From an OpenGL/NeRF camera-to-world matrix (x right, y up, z backward) and OpenCV intrinsics."""
        c2w = np.asarray(camera_to_world, dtype=np.float64)
        if c2w.shape not in ((4, 4), (3, 4)):
            raise InvalidSceneError(f"camera: transform_matrix must be 4x4 or 3x4, got {c2w.shape}")
        rotation = c2w[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # flip y and z: OpenGL -> OpenCV camera axes
        R = rotation.T
        t = -R @ c2w[:3, 3]
        return cls(K=np.asarray(K, dtype=np.float64), R=R, t=t, width=int(width), height=int(height))


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """``K`` for focal lengths and principal point, all in pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------- material


class Material(eqx.Module):
    """Phong material. RGB coefficients, linear.

    Attributes:
        ka: ``(3,)`` ambient reflectance (multiplies the ambient light).
        kd: ``(3,)`` diffuse albedo; multiplied per point by the mesh's vertex colors or texture, if any.
        ks: ``(3,)`` specular reflectance; all zero means no specular term is traced.
        shininess: ``()`` Phong exponent ``n >= 1``.
    """

    ka: Float[Array, "3"] = eqx.field(converter=_rgb, default=1.0)
    kd: Float[Array, "3"] = eqx.field(converter=_rgb, default=0.8)
    ks: Float[Array, "3"] = eqx.field(converter=_rgb, default=0.0)
    shininess: Float[Array, ""] = eqx.field(converter=_float_array, default=1.0)


# ------------------------------------------------------------------------------------------------- lights


class AmbientLight(eqx.Module):
    """Uniform ambient light; contributes ``ka * intensity`` everywhere.

    ``intensity``: ``(3,)`` linear RGB."""

    intensity: Float[Array, "3"] = eqx.field(converter=_rgb, default=0.0)


class DirectionalLight(eqx.Module):
    """A light at infinity (parallel rays).

    Attributes:
        direction: ``(3,)`` unit vector from the surface toward the light, world space (normalized on use).
        intensity: ``(3,)`` linear RGB irradiance scale ``Ip``.
    """

    direction: Float[Array, "3"] = eqx.field(converter=_vec3)
    intensity: Float[Array, "3"] = eqx.field(converter=_rgb, default=1.0)

    kind = "directional"


class PointLight(eqx.Module):
    """An isotropic point light with distance fall-off ``1 / (c + l d + q d^2)``.

    Attributes:
        position: ``(3,)`` world position.
        intensity: ``(3,)`` linear RGB ``Ip`` (the radiance scale at unit attenuation).
        attenuation: ``(3,)`` coefficients ``(c, l, q)``; the default ``(0, 0, 1)`` is inverse-square.
    """

    position: Float[Array, "3"] = eqx.field(converter=_vec3)
    intensity: Float[Array, "3"] = eqx.field(converter=_rgb, default=1.0)
    attenuation: Float[Array, "3"] = eqx.field(converter=_vec3, default=(0.0, 0.0, 1.0))

    kind = "point"


# Area lights' integration grid per side when nothing else says (the model, the capture format and the fit).
DEFAULT_AREA_SAMPLES = 4


class AreaLight(eqx.Module):
    """A one-sided emitting rectangle, integrated on a fixed stratified grid of sample points.

    Each of the ``samples_per_side**2`` cell centers acts as a point light of intensity
    ``radiance * cell_area * max(cos_emit, 0)`` with inverse-square fall-off, where ``cos_emit`` is the cosine
    between the rectangle's normal and the direction to the shaded point: the midpoint rule for the irradiance
    integral of a Lambertian emitter.

    Attributes:
        center: ``(3,)`` world position of the rectangle's center.
        normal: ``(3,)`` emitting side's normal (normalized on use).
        size: ``(2,)`` side lengths along the rectangle's ``u`` and ``v`` axes (see `area_light_axes`).
        intensity: ``(3,)`` linear RGB radiance of the emitting side.
        samples_per_side: grid resolution (static); the shader traces ``samples_per_side**2`` samples.
    """

    center: Float[Array, "3"] = eqx.field(converter=_vec3)
    normal: Float[Array, "3"] = eqx.field(converter=_vec3)
    size: Float[Array, "2"] = eqx.field(converter=_float_array, default=(1.0, 1.0))
    intensity: Float[Array, "3"] = eqx.field(converter=_rgb, default=1.0)
    samples_per_side: int = eqx.field(static=True, default=DEFAULT_AREA_SAMPLES)

    kind = "area"

    def __check_init__(self):
        if not isinstance(self.samples_per_side, int) or self.samples_per_side < 1:
            raise InvalidSceneError(
                f"area light: samples_per_side must be a positive int, got {self.samples_per_side}"
            )


# The midpoint rule's accuracy (see `area_samples_for`).
AREA_ERROR_CONSTANT = 0.75
DEFAULT_AREA_TOLERANCE = 0.005
MAX_AREA_SAMPLES = 32


def area_samples_for(light: AreaLight, points: ArrayLike, *, tolerance: float = DEFAULT_AREA_TOLERANCE,
                     max_per_side: int = MAX_AREA_SAMPLES) -> int:
    """The ``samples_per_side`` that keeps the midpoint rule's irradiance error below ``tolerance``
    (relative) at every one of ``points`` ``(N, 3)`` (world space: the mesh's vertices), host NumPy.

    The rule: ``n = ceil(s / d * sqrt(C / tolerance))`` with ``s`` the rectangle's longer side, ``d`` the
    smallest distance from ``points`` to the rectangle, ``C`` = `AREA_ERROR_CONSTANT` = 0.75. The midpoint
    rule on an ``n x n`` grid has a relative error at most ``C (s / (n d))^2`` for a receiver that sees the
    whole rectangle above its horizon: measured against the analytic (Lambert polygon) irradiance on 4000
    random configurations, the largest ``error / (s / (n d))^2`` was 0.72 (``tests/test_area_lights.py``
    checks the bound against an independent reference). For 0.5% that is ``n ~ 12.2 s / d``: 4 for the
    data_synth lights (side 0.8, 3 radii from the surface), 23 for a light 0.56 radii away. Receivers whose
    tangent plane cuts the rectangle (it straddles their horizon) are outside the bound: there the
    per-sample ``max(N.L, 0)`` clips coarsely while the irradiance itself is small. Capped at
    ``max_per_side`` (``samples**2`` samples are traced per point).
    """
    if not tolerance > 0:
        raise InvalidSceneError(f"area_samples_for: tolerance must be > 0, got {tolerance}")
    points = np.asarray(points, np.float64).reshape(-1, 3)
    center = np.asarray(light.center, np.float64)
    u, v = (np.asarray(a, np.float64) for a in area_light_axes(light.normal))
    size = np.asarray(light.size, np.float64)
    q = points - center
    x = np.clip(q @ u, -size[0] / 2, size[0] / 2)
    y = np.clip(q @ v, -size[1] / 2, size[1] / 2)
    distance = float(np.min(np.linalg.norm(q - x[:, None] * u - y[:, None] * v, axis=1)))
    if distance <= 0:
        return int(max_per_side)
    n = int(np.ceil(float(size.max()) / distance * np.sqrt(AREA_ERROR_CONSTANT / tolerance)))
    return int(min(max(n, 1), max_per_side))


def with_area_samples(rig: LightRig, points: ArrayLike, *, tolerance: float = DEFAULT_AREA_TOLERANCE,
                      max_per_side: int = MAX_AREA_SAMPLES) -> LightRig:
    """``rig`` with every area light's ``samples_per_side`` from `area_samples_for` (other lights kept)."""
    lights = []
    for light in rig.lights:
        if isinstance(light, AreaLight):
            n = area_samples_for(light, points, tolerance=tolerance, max_per_side=max_per_side)
            light = AreaLight(light.center, light.normal, light.size, light.intensity, samples_per_side=n)
        lights.append(light)
    return LightRig(lights, rig.ambient, rig.environment)
class SHLight(eqx.Module):
    """An environment: incoming radiance from every direction as real spherical harmonics of order 0, 1 or 2
    per RGB channel (`lightfit.sh` states the basis, its normalization and the frame: world space, ``w``
    the unit direction toward where the light comes from).

    Diffuse reflection is ``kd * albedo * E(N)`` with the irradiance ``E`` by the SH convolution
    (Ramamoorthi & Hanrahan 2001), in the same units as a `DirectionalLight`'s (a directional light is an
    environment that is a delta in its direction). With a specular term the Phong lobe is convolved with the
    environment at the view's mirror direction (see `lightfit.shading`). Order 0 with coefficient ``L00``
    gives the image of an `AmbientLight` ``Ia`` with ``ka * Ia = kd * pi * 0.282095 * L00`` (diffuse part).

    Attributes:
        coefficients: ``((order + 1)^2, 3)`` radiance coefficients, linear RGB; the row count is the order
            (static structure: 1, 4 or 9 rows).
    """

    coefficients: Float[Array, "n 3"] = eqx.field(converter=_float_array)

    kind = "environment"

    def __check_init__(self):
        shape = self.coefficients.shape
        if len(shape) != 2 or shape[1] != 3 or shape[0] not in (1, 4, 9):
            raise InvalidSceneError(
                f"environment.coefficients: expected shape (1|4|9, 3) (order 0, 1 or 2), got {shape}")

    @property
    def order(self) -> int:
        """The SH order (static: from the coefficient count)."""
        return {1: 0, 4: 1, 9: 2}[int(self.coefficients.shape[0])]

    @classmethod
    def zeros(cls, order: int) -> SHLight:
        """An environment of ``order`` with all coefficients zero."""
        if order not in (0, 1, 2):
            raise InvalidSceneError(f"environment.order: expected 0, 1 or 2, got {order!r}")
        return cls(np.zeros(((order + 1) ** 2, 3)))


Light = Union[DirectionalLight, PointLight, AreaLight]
LIGHT_KINDS: dict[str, type] = {"directional": DirectionalLight, "point": PointLight, "area": AreaLight}


def area_light_axes(normal: Float[ArrayLike, "3"]) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """The rectangle's in-plane unit axes ``(u, v)`` for an area light with this ``normal``: ``u`` is
    horizontal (perpendicular to world ``y``) unless the normal is nearly vertical, then perpendicular to
    ``x``.
    A zero ``normal`` gives zero axes (finite values and gradients, like `safe_normalize`)."""
    n = safe_normalize(jnp.asarray(normal))
    helper = jnp.where(
        jnp.abs(n[1]) > 0.9, jnp.array([1.0, 0.0, 0.0], n.dtype), jnp.array([0.0, 1.0, 0.0], n.dtype)
    )
    u = safe_normalize(jnp.cross(helper, n))
    return u, jnp.cross(n, u)


class LightRig(eqx.Module):
    """All the light in a scene: one ambient term, any number of directional, point and area lights and at
    most one SH environment (`SHLight`), summed.

    The kinds and their order (and the environment's order, or its absence) are the rig's static structure;
    their parameters are arrays. This is what a fit recovers.
    """

    ambient: AmbientLight
    lights: tuple[Light, ...]
    environment: SHLight | None = None

    def __init__(self, lights=(), ambient: AmbientLight | None = None, environment: SHLight | None = None):
        self.ambient = AmbientLight() if ambient is None else ambient
        self.lights = tuple(lights)
        for index, light in enumerate(self.lights):
            if not isinstance(light, (DirectionalLight, PointLight, AreaLight)):
                raise InvalidSceneError(f"rig.lights[{index}]: expected a light, got {type(light).__name__}")
        if environment is not None and not isinstance(environment, SHLight):
            raise InvalidSceneError(f"rig.environment: expected an SHLight, got {type(environment).__name__}")
        self.environment = environment

    @property
    def environment_order(self) -> int | None:
        """The environment's SH order, or ``None`` without one (static)."""
        return None if self.environment is None else self.environment.order

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(light.kind for light in self.lights)


class Scene(eqx.Module):
    """What is rendered: one mesh, its material and the light rig."""

    mesh: Mesh
    material: Material
    rig: LightRig

    def __init__(self, mesh: Mesh, material: Material, lights=(), ambient: AmbientLight | None = None, *,
                 rig: LightRig | None = None, environment: SHLight | None = None):
        self.mesh = mesh
        self.material = material
        if rig is not None and (lights or ambient is not None or environment is not None):
            raise InvalidSceneError("scene: give either rig or lights/ambient/environment, not both")
        self.rig = LightRig(lights, ambient, environment) if rig is None else rig

    @property
    def lights(self) -> tuple[Light, ...]:
        return self.rig.lights

    @property
    def ambient(self) -> AmbientLight:
        return self.rig.ambient

    @property
    def environment(self) -> SHLight | None:
        return self.rig.environment
