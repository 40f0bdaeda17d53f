"""Rasterization: a triangle mesh and a pinhole camera to a G-buffer, once per view.

How it works, and why:

1. **Setup and binning (host, NumPy, float64).** Vertices go to camera space. Each triangle's screen bounding
   box is computed from its vertices *clipped against the near plane* (a triangle crossing ``z = near`` is
   bounded by its in-front vertices and its edges' crossing points, so nothing wraps around), intersected with
   the image, and the triangle is binned into every ``tile_size x tile_size`` screen tile its box touches.
   Each tile's list is cut into work items of ``triangles_per_item`` triangles. The number of items depends on
   the data, which is why this step is not inside ``jit``; rasterization is not differentiated anyway.
2. **Coverage and z-buffer (jit).** For every work item, every pixel of its tile is tested against its
   triangles. The test is exact ray-triangle intersection in camera space: for the pixel ray ``d = K^-1 (u, v,
   1)``, the three numbers ``w_i = d . (v_j x v_k)`` are proportional to the perspective-correct barycentrics,
   the hit is inside when they share a sign, and the depth is ``z = v0 . (v1 x v2) / sum(w)``. Work items are
   processed in fixed-size batches with ``lax.map``, so peak memory is bounded by the batch, not the mesh.
   A scatter-min builds the z-buffer; ties (shared edges) go to the larger triangle id, deterministically.
3. **Attributes (jit).** For the winning triangle of each pixel: barycentrics, world position, interpolated
   (or flat) normal, albedo (vertex colors or a bilinear texture lookup), view direction.

Pixel centers are at integer ``(u, v)``; a pixel is covered when its center is inside (or on an edge of) a
triangle and in front of the near plane.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from lightfit.numerics import safe_divide, safe_normalize
from lightfit.scene import Camera, Mesh


class Surface(eqx.Module):
    """Points to shade, any leading shape ``...``; world space.

    Attributes:
        position: ``(..., 3)`` surface points.
        normal: ``(..., 3)`` unit normals (zero where there is no surface).
        albedo: ``(..., 3)`` albedo multiplier from vertex colors or texture (ones when the mesh has none).
        view_dir: ``(..., 3)`` unit vectors from the point toward the camera center.
    """

    position: Float[Array, "... 3"]
    normal: Float[Array, "... 3"]
    albedo: Float[Array, "... 3"]
    view_dir: Float[Array, "... 3"]


class GBuffer(eqx.Module):
    """Geometry seen by one view, per pixel (``(H, W)``) or compacted to foreground pixels (``(P,)``).

    Attributes:
        mask: ``(...)`` True where a triangle covers the pixel center.
        depth: ``(...)`` camera-space ``z`` of the hit (0 on background).
        triangle_id: ``(...)`` index of the visible face, -1 on background.
        barycentrics: ``(...,3)`` perspective-correct barycentrics of the hit in its face (0 on background).
        vertex_ids: ``(..., 3)`` the visible face's vertex indices into ``vertex_surface`` (0 on background).
        front_facing: ``(...)`` True where the visible face's winding faces the camera.
        surface: per-pixel `Surface` (zeros on background).
        vertex_surface: per-vertex `Surface` ``(V,)`` for per-vertex (Gouraud) shading.
    """

    mask: Bool[Array, "..."]
    depth: Float[Array, "..."]
    triangle_id: Int[Array, "..."]
    barycentrics: Float[Array, "... 3"]
    vertex_ids: Int[Array, "... 3"]
    front_facing: Bool[Array, "..."]
    surface: Surface
    vertex_surface: Surface

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.mask.shape)

    def compact(self, pixel_index: Int[np.ndarray, " P"] | None = None) -> tuple[GBuffer, np.ndarray]:
        """Keep only some pixels (default: the foreground), flattened to ``(P,)``.

        Returns the compacted G-buffer and the flat pixel indices (into ``H * W``) it keeps, in raster order.
        """
        if pixel_index is None:
            pixel_index = np.flatnonzero(np.asarray(self.mask))
        pixel_index = np.asarray(pixel_index, dtype=np.int64)
        take = jnp.asarray(pixel_index)

        def pick(x):
            return x.reshape((-1,) + x.shape[len(self.shape):])[take]

        per_pixel = (self.mask, self.depth, self.triangle_id, self.barycentrics, self.vertex_ids,
                     self.front_facing, self.surface)
        picked = jax.tree_util.tree_map(pick, per_pixel)
        return GBuffer(*picked, vertex_surface=self.vertex_surface), pixel_index


def concatenate_gbuffers(gbuffers: list[GBuffer]) -> GBuffer:
    """Join compacted G-buffers of several views along the pixel axis (``vertex_ids`` re-indexed)."""
    offset = 0
    shifted = []
    for gbuffer in gbuffers:
        shifted.append(eqx.tree_at(lambda g: g.vertex_ids, gbuffer, gbuffer.vertex_ids + offset))
        offset += gbuffer.vertex_surface.position.shape[0]
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *shifted)


# ------------------------------------------------------------------------------------------------ binning


def _clipped_screen_bounds(tri_cam: np.ndarray, K: np.ndarray, near: float):
    """Screen bounding boxes ``(F, 4) = (umin, umax, vmin, vmax)`` of triangles clipped to ``z >= near``,
    and a mask of triangles with any part in front of the near plane. ``tri_cam``: ``(F, 3, 3)``."""
    z = tri_cam[:, :, 2]
    in_front = z >= near
    points = [tri_cam]
    valid = [in_front]
    for a, b in ((0, 1), (1, 2), (2, 0)):
        za, zb = z[:, a], z[:, b]
        crosses = (za - near) * (zb - near) < 0
        s = np.where(crosses, (near - za) / np.where(crosses, zb - za, 1.0), 0.0)
        points.append((tri_cam[:, a] + s[:, None] * (tri_cam[:, b] - tri_cam[:, a]))[:, None, :])
        valid.append(crosses[:, None])
    points = np.concatenate(points, axis=1)  # (F, 6, 3)
    valid = np.concatenate(valid, axis=1)  # (F, 6)
    depth = np.where(valid, points[..., 2], 1.0)
    projected = points @ K.T
    uv = projected[..., :2] / depth[..., None]
    big = np.inf
    umin = np.where(valid, uv[..., 0], big).min(axis=1)
    umax = np.where(valid, uv[..., 0], -big).max(axis=1)
    vmin = np.where(valid, uv[..., 1], big).min(axis=1)
    vmax = np.where(valid, uv[..., 1], -big).max(axis=1)
    return np.stack([umin, umax, vmin, vmax], axis=1), valid.any(axis=1)


def _bin_triangles(mesh: Mesh, camera: Camera, near: float, cull_backfaces: bool, tile_size: int,
                   triangles_per_item: int):
    """Work items ``(tile_of_item (N,), triangles_of_item (N, C))`` with -1 padding, and the camera-space
    triangle table ``(F, 10)``: the three edge-plane normals ``v1 x v2, v2 x v0, v0 x v1`` and
    ``v0.(v1 x v2)``."""
    K = np.asarray(camera.K, dtype=np.float64)
    R = np.asarray(camera.R, dtype=np.float64)
    t = np.asarray(camera.t, dtype=np.float64)
    vertices = np.asarray(mesh.vertices, dtype=np.float64) @ R.T + t
    faces = np.asarray(mesh.faces)
    tri = vertices[faces]  # (F, 3, 3)
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    n12, n20, n01 = np.cross(v1, v2), np.cross(v2, v0), np.cross(v0, v1)
    det = np.einsum("fi,fi->f", v0, n12)
    table = np.concatenate([n12, n20, n01, det[:, None]], axis=1)

    bounds, any_in_front = _clipped_screen_bounds(tri, K, near)
    width, height = camera.width, camera.height
    col0 = np.clip(np.ceil(bounds[:, 0]), 0, width)
    col1 = np.clip(np.floor(bounds[:, 1]), -1, width - 1)
    row0 = np.clip(np.ceil(bounds[:, 2]), 0, height)
    row1 = np.clip(np.floor(bounds[:, 3]), -1, height - 1)
    keep = any_in_front & (col0 <= col1) & (row0 <= row1) & (det != 0)
    if cull_backfaces:
        keep &= det < 0  # front-facing iff the outward normal points at the camera (see module docstring)
    ids = np.flatnonzero(keep)
    tiles_x = -(-width // tile_size)
    tx0, tx1 = (col0[ids] // tile_size).astype(np.int64), (col1[ids] // tile_size).astype(np.int64)
    ty0, ty1 = (row0[ids] // tile_size).astype(np.int64), (row1[ids] // tile_size).astype(np.int64)
    nx, ny = tx1 - tx0 + 1, ty1 - ty0 + 1
    counts = nx * ny
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros((0, triangles_per_item), np.int64), table

    # Expand every triangle into the tiles its box touches.
    starts = np.repeat(np.cumsum(counts) - counts, counts)
    offset = np.arange(total) - starts
    rep_nx = np.repeat(nx, counts)
    tile = (np.repeat(ty0, counts) + offset // rep_nx) * tiles_x + np.repeat(tx0, counts) + offset % rep_nx
    tri_of_pair = np.repeat(ids, counts)
    order = np.argsort(tile, kind="stable")
    tile, tri_of_pair = tile[order], tri_of_pair[order]

    # Cut each tile's list into items of `triangles_per_item`.
    unique_tiles, first, per_tile = np.unique(tile, return_index=True, return_counts=True)
    rank = np.arange(total) - np.repeat(first, per_tile)
    items_per_tile = -(-per_tile // triangles_per_item)
    item_base = np.cumsum(items_per_tile) - items_per_tile
    item = np.repeat(item_base, per_tile) + rank // triangles_per_item
    item_tris = np.full((int(items_per_tile.sum()), triangles_per_item), -1, dtype=np.int64)
    item_tris[item, rank % triangles_per_item] = tri_of_pair
    item_tile = np.repeat(unique_tiles, items_per_tile)
    return item_tile, item_tris, table


# ------------------------------------------------------------------------------------------------ kernels


def _pixel_rays(K_inv: Array, rows: Array, cols: Array) -> Array:
    """Camera-space ray directions with ``z = 1`` through pixel centers ``(cols, rows)``."""
    return (cols[..., None] * K_inv[:, 0] + rows[..., None] * K_inv[:, 1] + K_inv[:, 2])


@functools.partial(jax.jit, static_argnames=("width", "height", "tile_size", "near"))
def _zbuffer(item_tile: Int[Array, "NB B"], item_tris: Int[Array, "NB B C"], table: Float[Array, "F1 10"],
             K_inv: Float[Array, "3 3"], *, width: int, height: int, tile_size: int, near: float):
    """Visible triangle per pixel, ``(H * W,)``, -1 where none. ``table``'s last row is an all-zero pad."""
    tiles_x = -(-width // tile_size)
    local = jnp.arange(tile_size * tile_size)
    local_row, local_col = local // tile_size, local % tile_size
    n_pixels = width * height

    def batch(args):
        tile_ids, tris = args  # (B,), (B, C)
        rows = (tile_ids // tiles_x)[:, None] * tile_size + local_row  # (B, P)
        cols = (tile_ids % tiles_x)[:, None] * tile_size + local_col
        on_image = (rows < height) & (cols < width)
        rays = _pixel_rays(K_inv, rows.astype(K_inv.dtype), cols.astype(K_inv.dtype))  # (B, P, 3)
        data = table[tris]  # (B, C, 10); index -1 picks the pad row
        planes = data[..., :9].reshape(data.shape[:2] + (3, 3))
        w = jnp.einsum("bpk,bcjk->bpcj", rays, planes)  # (B, P, C, 3)
        w_sum = jnp.sum(w, axis=-1)
        depth = safe_divide(data[:, None, :, 9], w_sum)
        inside = jnp.all(w * jnp.sign(w_sum)[..., None] >= 0, axis=-1) & (w_sum != 0) & (depth > near)
        depth = jnp.where(inside & on_image[..., None], depth, jnp.inf)
        best = jnp.argmin(depth, axis=-1)
        best_depth = jnp.take_along_axis(depth, best[..., None], axis=-1)[..., 0]
        best_tri = jnp.take_along_axis(jnp.broadcast_to(tris[:, None, :], depth.shape), best[..., None],
                                       axis=-1)[..., 0]
        pixel = jnp.where(on_image, rows * width + cols, n_pixels)  # off-image pixels go to a dump slot
        return pixel, best_depth, jnp.where(jnp.isfinite(best_depth), best_tri, -1)

    pixel, depth, tri = jax.lax.map(batch, (item_tile, item_tris))
    pixel, depth, tri = pixel.reshape(-1), depth.reshape(-1), tri.reshape(-1)
    zbuffer = jnp.full(n_pixels + 1, jnp.inf, depth.dtype).at[pixel].min(depth)
    winner = jnp.where((depth == zbuffer[pixel]) & (tri >= 0), tri, -1)
    visible = jnp.full(n_pixels + 1, -1, jnp.int32).at[pixel].max(winner.astype(jnp.int32))
    return visible[:n_pixels]


def _sample_texture(texture: Float[Array, "Ht Wt 3"], uv: Float[Array, "... 2"]) -> Float[Array, "... 3"]:
    """Bilinear lookup, clamped at the border; ``v = 0`` is the bottom row of the image."""
    tex_h, tex_w = texture.shape[:2]
    x = jnp.clip(uv[..., 0], 0.0, 1.0) * (tex_w - 1)
    y = (1.0 - jnp.clip(uv[..., 1], 0.0, 1.0)) * (tex_h - 1)
    x0 = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, tex_w - 1)
    y0 = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, tex_h - 1)
    x1, y1 = jnp.minimum(x0 + 1, tex_w - 1), jnp.minimum(y0 + 1, tex_h - 1)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    top = texture[y0, x0] * (1 - fx) + texture[y0, x1] * fx
    bottom = texture[y1, x0] * (1 - fx) + texture[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _vertex_albedo(mesh: Mesh) -> Float[Array, "V 3"]:
    if mesh.texture is not None:
        return _sample_texture(mesh.texture, mesh.uvs)
    if mesh.vertex_colors is not None:
        return mesh.vertex_colors
    return jnp.ones_like(mesh.vertices)


@functools.partial(jax.jit, static_argnames=("smooth_normals",))
def _attributes(mesh: Mesh, camera: Camera, visible: Int[Array, " N"], *, smooth_normals: bool) -> GBuffer:
    height, width = camera.height, camera.width
    rows, cols = jnp.divmod(jnp.arange(height * width), width)
    dtype = mesh.vertices.dtype
    mask = visible >= 0
    face = mesh.faces[jnp.where(mask, visible, 0)]  # (N, 3)
    cam_vertices = camera.world_to_camera(mesh.vertices)
    v0, v1, v2 = (cam_vertices[face[:, i]] for i in range(3))
    rays = _pixel_rays(jnp.linalg.inv(camera.K), rows.astype(dtype), cols.astype(dtype))
    w = jnp.stack([jnp.sum(rays * jnp.cross(v1, v2), -1), jnp.sum(rays * jnp.cross(v2, v0), -1),
                   jnp.sum(rays * jnp.cross(v0, v1), -1)], axis=-1)
    w_sum = jnp.sum(w, axis=-1)
    det = jnp.sum(v0 * jnp.cross(v1, v2), -1)
    mask = mask & (w_sum != 0)
    # Clip tiny negative barycentrics from float32 round-off on edges.
    bary = jnp.clip(safe_divide(w, w_sum[:, None]), 0.0, 1.0)
    bary = safe_divide(bary, jnp.sum(bary, -1, keepdims=True))
    depth = safe_divide(det, w_sum)

    def interpolate(values):
        return jnp.einsum("nk,nkc->nc", bary, values[face])

    position = interpolate(mesh.vertices)
    if smooth_normals:
        normal = safe_normalize(interpolate(mesh.vertex_normals))
    else:
        world = mesh.vertices[face]
        normal = safe_normalize(jnp.cross(world[:, 1] - world[:, 0], world[:, 2] - world[:, 0]))
    if mesh.texture is not None:
        albedo = _sample_texture(mesh.texture, interpolate(mesh.uvs))
    elif mesh.vertex_colors is not None:
        albedo = interpolate(mesh.vertex_colors)
    else:
        albedo = jnp.ones_like(position)
    view_dir = safe_normalize(camera.center - position)

    def on_mask(x):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, jnp.zeros_like(x))

    surface = Surface(*(on_mask(x).reshape(height, width, 3) for x in (position, normal, albedo, view_dir)))
    vertex_surface = Surface(position=mesh.vertices, normal=mesh.vertex_normals, albedo=_vertex_albedo(mesh),
                             view_dir=safe_normalize(camera.center - mesh.vertices))
    image = (height, width)
    return GBuffer(
        mask=mask.reshape(image),
        depth=on_mask(depth).reshape(image),
        triangle_id=jnp.where(mask, visible, -1).astype(jnp.int32).reshape(image),
        barycentrics=on_mask(bary).reshape(image + (3,)),
        vertex_ids=on_mask(face).astype(jnp.int32).reshape(image + (3,)),
        front_facing=(mask & (det < 0)).reshape(image),
        surface=surface,
        vertex_surface=vertex_surface,
    )


# ------------------------------------------------------------------------------------------------- public


def rasterize(mesh: Mesh, camera: Camera, *, smooth_normals: bool = True, cull_backfaces: bool = False,
              near: float = 1e-3, tile_size: int = 8, triangles_per_item: int = 32,
              items_per_batch: int = 256) -> GBuffer:
    """Rasterize ``mesh`` seen by ``camera`` into an ``(H, W)`` `GBuffer` (``H, W = camera.height, width``).

    Args:
        mesh: the triangle mesh, world space.
        camera: OpenCV pinhole camera.
        smooth_normals: interpolate vertex normals (default) or use flat face normals.
        cull_backfaces: drop faces whose winding faces away from the camera (fine for closed meshes; keep them
            for open surfaces seen from behind).
        near: near-plane depth in world units; geometry closer than this is clipped.
        tile_size: screen tile side in pixels for binning.
        triangles_per_item: triangles tested per tile and work item (static; lists are split into items).
        items_per_batch: work items processed together; with the two above it bounds peak memory to about
            ``items_per_batch * tile_size**2 * triangles_per_item * 16`` bytes.

    Returns:
        A `GBuffer` of shape ``(H, W)``; an object outside the view gives an all-background buffer.
    """
    item_tile, item_tris, table = _bin_triangles(mesh, camera, near, cull_backfaces, tile_size,
                                                 triangles_per_item)
    dtype = mesh.vertices.dtype
    n_faces = table.shape[0]
    if len(item_tile) == 0:
        visible = jnp.full(camera.width * camera.height, -1, jnp.int32)
    else:
        # Pad the item count to a power-of-two number of batches so that similar views reuse one compilation.
        n_batches = 1 << int(np.ceil(np.log2(-(-len(item_tile) // items_per_batch))))
        padded = n_batches * items_per_batch
        item_tile = np.concatenate([item_tile, np.zeros(padded - len(item_tile), np.int64)])
        item_tris = np.concatenate([item_tris, np.full((padded - len(item_tris), item_tris.shape[1]), -1)])
        item_tris = np.where(item_tris < 0, n_faces, item_tris)  # -1 -> the all-zero pad row
        table = np.concatenate([table, np.zeros((1, table.shape[1]))])
        visible = _zbuffer(
            jnp.asarray(item_tile.reshape(n_batches, items_per_batch), jnp.int32),
            jnp.asarray(item_tris.reshape(n_batches, items_per_batch, -1), jnp.int32),
            jnp.asarray(table, dtype), jnp.linalg.inv(camera.K).astype(dtype),
            width=camera.width, height=camera.height, tile_size=tile_size, near=float(near))
    return _attributes(mesh, camera, visible, smooth_normals=smooth_normals)
