"""Rasterization: a triangle mesh and a pinhole or orthographic camera to a G-buffer, once per view.

**Orthographic cameras** reuse the pinhole machinery exactly: camera-space vertices are lifted to the plane
``z = 1``, so the pinhole test through pixel ``(u, v)`` becomes the 2D test of ``K^-1 (u, v, 1)`` against the
projected triangle and its barycentrics are the affine ones; the depth is those barycentrics applied to the
vertices' real ``z`` (one more table entry per face, ``sum_i z_i n_i``), with no near plane.

How it works, and why:

1. **Setup and binning (host, NumPy, float64, vectorized).** Vertices go to camera space and are projected
   once each. A triangle's screen bounding box is the min / max of its vertices' projections; a triangle
   crossing ``z = near`` is bounded by its in-front vertices and its edges' crossing points (so nothing wraps
   around), and so is any box with a side within 1e-7 px of a pixel center, so that every box's pixel range is
   exactly that of the reference clipping code (`_clipped_screen_bounds`). Boxes are intersected with the
   image; faces whose box holds no pixel center, degenerate faces and (optionally) back faces are dropped, and
   so are faces whose box spans at most 2 x 2 pixel centers that surely cover none of them (a float64 test
   with a margin ~100x the z-buffer's float32 round-off; half the work items at 1M faces on 512²).
   The coverage table (edge-plane normals) is computed only for the faces left. Each face goes to every
   ``tile_size x tile_size`` tile its box touches: a face in one tile (almost all, for dense meshes) directly,
   larger ones expanded; a counting sort groups the (face, tile) pairs by tile, face ids ascending, and each
   tile's list is cut into work items of ``triangles_per_item``. Faces are set up in chunks of 131,072, so
   host temporaries stay bounded (~50 MiB) whatever the mesh; besides them the step keeps ~60 bytes per
   face (the ``(F + 1, 10)`` table, 40 in float32); 1M faces peak at ~150 MiB with a float64 table (740
   MiB before this scheme). The work items hold ``P`` (face, tile) pairs in at most
   ``P / triangles_per_item + T`` items (``T`` tiles touched), and ``P <= 4 F`` when faces are smaller than a
   tile; batching pads the item count to ``2^k`` or ``3 * 2^k`` batches, at most ``1.5 (N + items_per_batch)``
   (a view of fewer items than a batch: one batch of the next power of two). The item count
   depends on the data, which is why this step is not inside ``jit``; rasterization is not differentiated.
2. **Coverage and z-buffer (jit).** For every work item, every pixel of its tile is tested against its
   triangles. The test is exact ray-triangle intersection in camera space: for the pixel ray ``d = K^-1 (u, v,
   1)``, the three numbers ``w_i = d . (v_j x v_k)`` are proportional to the perspective-correct barycentrics,
   the hit is inside when they share a sign, and the depth is ``z = v0 . (v1 x v2) / sum(w)``. In front of the
   camera ``sum(w)`` has the sign of ``det = v0 . (v1 x v2)``, so the host stores each plane times that sign,
   as the coefficients of ``w`` in pixel coordinates (``w = u A + v B + C``, float64 then the table's dtype),
   and ``|det|``: the test is three ``w >= 0`` and two multiply-adds per plane and pixel. Work items are
   processed in fixed-size batches with ``lax.map``, so peak memory is bounded by the batch, not the mesh.
   A scatter-min builds the z-buffer; exact depth ties (shared edges) go to the smaller triangle id,
   within a work item as across items, so the result does not depend on the binning.
3. **Attributes (jit).** For the winning triangle of each pixel: barycentrics, world position, interpolated
   (or flat) normal, albedo (vertex colors or a bilinear texture lookup), view direction.

Pixel centers are at integer ``(u, v)``; a pixel is covered when its center is inside (or on an edge of) a
triangle and in front of the near plane.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from lightfit.compiler import jit
from lightfit.numerics import safe_divide, safe_normalize
from lightfit.scene import Camera, InvalidSceneError, Mesh


class Surface(eqx.Module):
    """Points to shade, any leading shape ``...``; world space.

    Attributes:
        position: ``(..., 3)`` surface points.
        normal: ``(..., 3)`` unit normals (zero where there is no surface).
        albedo: ``(..., 3)`` albedo multiplier from vertex colors or texture (ones when the mesh has none).
        view_dir: ``(..., 3)`` unit vectors from the point toward the camera center.
        visibility: ``None``, or per light of the rig a ``(..., S_k)`` array in ``[0, 1]``: how much of each
            of its ``S_k`` samples (1 for directional and point lights, ``samples_per_side**2`` for area
            lights) the point sees (cast shadows; `lightfit.shadows`). Read only when ``Effects.shadows``.
    """

    position: Float[Array, "... 3"]
    normal: Float[Array, "... 3"]
    albedo: Float[Array, "... 3"]
    view_dir: Float[Array, "... 3"]
    visibility: tuple[Float[Array, "... S"], ...] | None = None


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

        return self.map_pixels(pick), pixel_index

    def per_pixel(self) -> tuple:
        """The per-pixel fields, in constructor order (all but ``vertex_surface``): the one list of them."""
        return (self.mask, self.depth, self.triangle_id, self.barycentrics, self.vertex_ids,
                self.front_facing, self.surface)

    def map_pixels(self, fn) -> GBuffer:
        """A G-buffer whose per-pixel arrays are ``fn`` of these (``vertex_surface`` kept)."""
        return GBuffer(*jax.tree_util.tree_map(fn, self.per_pixel()), vertex_surface=self.vertex_surface)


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


def _rows_matmul(a: np.ndarray, b: np.ndarray, rows: int = 8192) -> np.ndarray:
    """``a @ b`` for a tall ``a`` ``(N, 3)``, in blocks of ``rows``: each block is below OpenBLAS's threading
    threshold, so a loaded machine does not stall on its threads (one tall product took 0.3 s instead of
    0.01 s at load 9 on 2 cores); the result is the same, bit for bit."""
    out = np.empty((a.shape[0], b.shape[1]))
    for start in range(0, a.shape[0], rows):
        np.matmul(a[start:start + rows], b, out=out[start:start + rows])
    return out


def _cross(a, b):
    """``a x b`` for vectors given as three coordinate arrays: the operations (and bits) of ``np.cross``."""
    ax, ay, az = a
    bx, by, bz = b
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


# A screen bound closer than this (pixels) to an integer is recomputed by `_clipped_screen_bounds`, so
# that the pixel range of every box does not depend on the rounding of the fast per-vertex projection
# (which differs from it by ~1e-13 px).
_BOUND_EXACT_BAND = 1e-7


def _screen_bounds(xyz, corners, K: np.ndarray, near: float):
    """`_clipped_screen_bounds` of every face, from per-vertex projections: ``(umin, umax, vmin, vmax)``
    (each ``(F,)``) and the any-in-front mask. ``xyz``: camera-space vertex coordinates ``(x, y, z)``,
    each ``(V,)``; ``corners``: the faces' vertex indices ``(i0, i1, i2)``, each ``(F,)``.

    Faces with every vertex in front of the near plane (almost all) take the min / max of their vertices'
    projections; faces crossing the plane, and boxes with a side within `_BOUND_EXACT_BAND` of a pixel center,
    are recomputed by `_clipped_screen_bounds` itself, so the pixel ranges are exactly the ones it gives.
    """
    x, y, z = xyz
    front = z >= near
    depth = np.where(front, z, 1.0)
    u = (K[0, 0] * x + K[0, 1] * y + K[0, 2] * z) / depth
    v = (K[1, 0] * x + K[1, 1] * y + K[1, 2] * z) / depth
    i0, i1, i2 = corners
    f0, f1, f2 = front[i0], front[i1], front[i2]
    all_front = f0 & f1 & f2
    any_front = f0 | f1 | f2
    u0, u1, u2 = u[i0], u[i1], u[i2]
    v0, v1, v2 = v[i0], v[i1], v[i2]
    bounds = [np.minimum(np.minimum(u0, u1), u2), np.maximum(np.maximum(u0, u1), u2),
              np.minimum(np.minimum(v0, v1), v2), np.maximum(np.maximum(v0, v1), v2)]
    redo = any_front & ~all_front
    for b in bounds:
        redo |= np.abs(b - np.rint(b)) <= _BOUND_EXACT_BAND
    redo = np.flatnonzero(redo & any_front)
    if redo.size:
        tri = np.stack([np.stack([c[i[redo]] for c in xyz], axis=1) for i in corners], axis=1)  # (R, 3, 3)
        exact, _ = _clipped_screen_bounds(tri, K, near)
        for k, b in enumerate(bounds):
            b[redo] = exact[:, k]
    for b, outside in zip(bounds, (np.inf, -np.inf, np.inf, -np.inf), strict=True):
        b[~any_front] = outside
    return bounds, any_front


def _pixel_coefficients(planes, K_inv: np.ndarray) -> list:
    """Each plane ``n`` (three coordinate arrays per plane, planes laid end to end) as the coefficients
    ``(A, B, C)`` of ``w = d . n = c A + r B + C`` at pixel ``(c, r)`` (``d = K^-1 (c, r, 1)``): ``A = K^-1[:,
    0] . n``, ``B = K^-1[:, 1] . n``, ``C = K^-1[:, 2] . n``, laid out the same way."""
    out = []
    for j in range(len(planes) // 3):
        n = planes[3 * j:3 * j + 3]
        out += [K_inv[0, i] * n[0] + K_inv[1, i] * n[1] + K_inv[2, i] * n[2] for i in range(3)]
    return out


# Margin of the "surely outside" test, relative to the scale of each edge function (see
# `_may_cover_a_center`): ~100x the float32 round-off of the z-buffer's own test, ~0.01 px at f ~ 500 px.
_OUTSIDE_MARGIN = 1e-5


def _may_cover_a_center(planes, col0, col1, row0, row1, K_inv: np.ndarray, coefficients) -> np.ndarray:
    """False for faces whose box spans at most 2 x 2 pixel centers and which surely cover none of them.

    ``planes``: the edge-plane normals ``n_j`` of the faces (nine coordinate arrays), ``coefficients`` their
    `_pixel_coefficients` with ``K_inv`` (the camera's inverse intrinsics). At a pixel with ray
    ``d``, the z-buffer's test needs the three ``w_j = d . n_j`` of one sign; a face is surely outside when
    one ``w_j`` is below ``-m_j`` and another above ``m_j``, with ``m_j = _OUTSIDE_MARGIN * sum_k a_k
    |n_jk|`` and ``a`` the magnitude of the ray's terms (``|u K^-1[:, 0]| + |v K^-1[:, 1]| + |K^-1[:, 2]|``):
    far above the float32 round-off of the z-buffer's rays, table and dot products, so its test rejects
    every such pixel too and dropping the face changes nothing. Larger boxes are kept.
    """
    # w_j at pixel (c, r) is c A_j + r B_j + C_j; a_k grows with c, r >= 0, so the margin at the box's far
    # corner bounds the margins at all its centers.
    a = [col1 * abs(K_inv[k, 0]) + row1 * abs(K_inv[k, 1]) + abs(K_inv[k, 2]) for k in range(3)]
    edges = []
    for j in range(3):
        n = planes[3 * j:3 * j + 3]
        margin = _OUTSIDE_MARGIN * (a[0] * np.abs(n[0]) + a[1] * np.abs(n[1]) + a[2] * np.abs(n[2]))
        edges.append((*coefficients[3 * j:3 * j + 3], margin))
    maybe = (col1 - col0 > 1) | (row1 - row0 > 1)
    for cols in (col0, col1):
        for rows in (row0, row1):
            below = np.zeros(col0.shape, bool)
            above = np.zeros(col0.shape, bool)
            for A, B, C, margin in edges:
                w = cols * A + rows * B + C
                below |= w < -margin
                above |= w > margin
            maybe |= ~(below & above)
    return maybe


# Faces set up per chunk: host temporaries stay at about 400 bytes x this, whatever the mesh size.
_FACE_CHUNK = 1 << 17


def _setup_faces(xyz, corners, K: np.ndarray, near: float, cull_backfaces: bool, width: int, height: int):
    """Binned faces of one chunk: ``(index, (col0, col1, row0, row1), table rows (n, 10) float64)``."""
    (umin, umax, vmin, vmax), any_in_front = _screen_bounds(xyz, corners, K, near)
    col0 = np.clip(np.ceil(umin), 0, width)
    col1 = np.clip(np.floor(umax), -1, width - 1)
    row0 = np.clip(np.ceil(vmin), 0, height)
    row1 = np.clip(np.floor(vmax), -1, height - 1)
    ids = np.flatnonzero(any_in_front & (col0 <= col1) & (row0 <= row1))
    col0, col1, row0, row1 = col0[ids], col1[ids], row0[ids], row1[ids]

    # The coverage table, only for faces whose box holds a pixel center.
    p0, p1, p2 = (tuple(c[i[ids]] for c in xyz) for i in corners)
    n12 = _cross(p1, p2)
    det = np.einsum("fi,fi->f", np.stack(p0, axis=1), np.stack(n12, axis=1))  # the old rounding, bit for bit
    keep = det != 0
    if cull_backfaces:
        keep &= det < 0  # front-facing iff the outward normal points at the camera (see module docstring)
    planes = (*n12, *_cross(p2, p0), *_cross(p0, p1))
    K_inv = np.linalg.inv(K)
    coefficients = _pixel_coefficients(planes, K_inv)
    # Faces smaller than a pixel mostly cover no pixel center: drop those that surely cover none of the (at
    # most 2 x 2) centers in their box, so that the z-buffer does not test them.
    keep &= _may_cover_a_center(planes, col0, col1, row0, row1, K_inv, coefficients)
    # The table: each plane as its coefficients in pixel coordinates, times the sign of det, and |det|. In
    # front of the camera sum(w) has the sign of det, so the z-buffer's test is three w >= 0 (module
    # docstring); a shared edge's coefficients stay exact negatives of each other (watertight).
    sign = np.sign(det[keep])
    columns = [sign * c[keep] for c in coefficients] + [np.abs(det[keep])]
    rows = np.empty((int(keep.sum()), 10))
    for k, column in enumerate(columns):
        rows[:, k] = column
    return ids[keep], tuple(x[keep].astype(np.int64) for x in (col0, col1, row0, row1)), rows


def _bin_triangles(mesh: Mesh, camera: Camera, near: float, cull_backfaces: bool, tile_size: int,
                   triangles_per_item: int, table_dtype=np.float64):
    """Work items ``(tile_of_item (N,), triangles_of_item (N, C))`` with -1 padding, and the camera-space
    triangle table ``(F + 1, 10)`` in ``table_dtype`` (rows of binned faces: the three edge-plane normals
    ``v1 x v2, v2 x v0, v0 x v1`` and ``v0.(v1 x v2)``, computed in float64; other rows and the last
    are 0). Orthographic cameras: the vertices are lifted to ``z = 1`` and the table has 13 columns, the
    last three ``sum_i z_i n_i`` (the depth plane)."""
    K = np.asarray(camera.K, dtype=np.float64)
    R = np.asarray(camera.R, dtype=np.float64)
    t = np.asarray(camera.t, dtype=np.float64)
    vertices = _rows_matmul(np.asarray(mesh.vertices, dtype=np.float64), R.T) + t
    depth = None
    if camera.orthographic:  # lifted to the plane z = 1 (module docstring); the depth goes in the table
        depth = vertices[:, 2].copy()
        vertices[:, 2] = 1.0
        near = 0.5
    xyz = tuple(np.ascontiguousarray(vertices[:, k]) for k in range(3))
    faces = np.asarray(mesh.faces)
    n_faces = faces.shape[0]
    width, height = camera.width, camera.height
    table = np.zeros((n_faces + 1, 10 if depth is None else 13), dtype=table_dtype)
    parts = []
    for start in range(0, n_faces, _FACE_CHUNK):
        chunk = faces[start:start + _FACE_CHUNK]
        corners = tuple(np.ascontiguousarray(chunk[:, k]) for k in range(3))
        ids, box, rows = _setup_faces(xyz, corners, K, near, cull_backfaces, width, height)
        ids += start
        table[ids, :10] = rows
        if depth is not None:  # m = sum_i z_i n_i (pixel coefficients, signed like the rows): the depth
            # interpolated with the barycentrics is d.m / sum(w)
            z = depth[chunk[ids - start]]  # (n, 3)
            table[ids, 10:13] = sum(z[:, [i]] * rows[:, 3 * i:3 * i + 3] for i in range(3))
        parts.append((ids, *box))
    ids, col0, col1, row0, row1 = (np.concatenate(x) for x in zip(*parts, strict=True))
    if ids.size == 0:
        return np.zeros(0, np.int64), np.zeros((0, triangles_per_item), np.int64), table

    # (triangle, tile) pairs, grouped by tile with a counting sort; ids ascend within every tile.
    tiles_x = -(-width // tile_size)
    n_tiles = tiles_x * -(-height // tile_size)
    tx0, tx1, ty0, ty1 = col0 // tile_size, col1 // tile_size, row0 // tile_size, row1 // tile_size
    nx, ny = tx1 - tx0 + 1, ty1 - ty0 + 1
    counts = nx * ny
    tile = ty0 * tiles_x + tx0
    tri_of_pair = ids
    multi = np.flatnonzero(counts > 1)
    if multi.size:  # boxes over several tiles (few for dense meshes): expand those alone
        m_counts = counts[multi]
        offset = np.arange(int(m_counts.sum())) - np.repeat(np.cumsum(m_counts) - m_counts, m_counts)
        m_nx = np.repeat(nx[multi], m_counts)
        m_tile = np.repeat(tile[multi], m_counts) + (offset // m_nx) * tiles_x + offset % m_nx
        single = counts == 1
        tile = np.concatenate([tile[single], m_tile])
        tri_of_pair = np.concatenate([ids[single], np.repeat(ids[multi], m_counts)])
        order = np.lexsort((tri_of_pair, tile))
    else:
        order = np.argsort(tile, kind="stable")
    tile, tri_of_pair = tile[order], tri_of_pair[order]
    total = tile.size

    # Cut each tile's list into items of `triangles_per_item`.
    per_tile = np.bincount(tile, minlength=n_tiles)
    first = np.cumsum(per_tile) - per_tile
    rank = np.arange(total) - first[tile]
    items_per_tile = -(-per_tile // triangles_per_item)
    item_base = np.cumsum(items_per_tile) - items_per_tile
    item = item_base[tile] + rank // triangles_per_item
    item_tris = np.full((int(items_per_tile.sum()), triangles_per_item), -1, dtype=np.int64)
    item_tris[item, rank % triangles_per_item] = tri_of_pair
    item_tile = np.repeat(np.arange(n_tiles), items_per_tile)
    return item_tile, item_tris, table


def _bucket(count: int) -> int:
    """The smallest of 1, 2, 3, 4, 6, 8, 12, ... (``2^k``, ``3 * 2^k``) at least ``count``: at most 1.5x."""
    power = 1 << max(0, int(np.ceil(np.log2(count))))
    return 3 * power // 4 if power >= 4 and 3 * power // 4 >= count else power


def _batched_items(item_tile: np.ndarray, item_tris: np.ndarray, n_faces: int, items_per_batch: int):
    """Work items as int32 batches ``(NB, B)`` and ``(NB, B, C)``: ``B`` is ``items_per_batch``, or the power
    of two at least the item count when that is smaller (a small view tests no empty batch), and ``NB`` is
    padded to `_bucket` (so that similar views reuse one compilation); padding and empty slots point at the
    zero row ``n_faces``."""
    per_batch = min(items_per_batch, 1 << max(4, int(np.ceil(np.log2(len(item_tile))))))
    n_batches = _bucket(-(-len(item_tile) // per_batch))
    padded = n_batches * per_batch
    tiles = np.zeros(padded, np.int32)
    tiles[:len(item_tile)] = item_tile
    tris = np.full((padded, item_tris.shape[1]), n_faces, np.int32)
    tris[:len(item_tris)] = np.where(item_tris < 0, n_faces, item_tris)
    return tiles.reshape(n_batches, per_batch), tris.reshape(n_batches, per_batch, -1)


# ------------------------------------------------------------------------------------------------ kernels


def _pixel_rays(K_inv: Array, rows: Array, cols: Array) -> Array:
    """Camera-space ray directions with ``z = 1`` through pixel centers ``(cols, rows)``."""
    return (cols[..., None] * K_inv[:, 0] + rows[..., None] * K_inv[:, 1] + K_inv[:, 2])


@jit(static_argnames=("width", "height", "tile_size", "near", "orthographic"))
def _zbuffer(item_tile: Int[Array, "NB B"], item_tris: Int[Array, "NB B C"], table: Float[Array, "F1 T"], *,
             width: int, height: int, tile_size: int, near: float, orthographic: bool = False):
    """Visible triangle per pixel, ``(H * W,)``, -1 where none. ``table``: per face the pixel coefficients
    ``(A_j, B_j, C_j)`` of its three planes and ``|det|`` (`_setup_faces`), its last row an all-zero pad.
    Orthographic: the depth is the lifted triangle's depth plane (table columns 10-12), no near plane."""
    tiles_x = -(-width // tile_size)
    local = jnp.arange(tile_size * tile_size)
    local_row, local_col = local // tile_size, local % tile_size
    n_pixels = width * height
    no_id = jnp.iinfo(jnp.int32).max
    dtype = table.dtype
    # Pixel coordinates within the tile: w = c A + r B + C is evaluated as (c - c0) A + (r - r0) B + C' with
    # C' = C + c0 A + r0 B per item and face, two multiply-adds per plane and pixel.
    local_c, local_r = local_col.astype(dtype)[None, :, None], local_row.astype(dtype)[None, :, None]

    def batch(args):
        tile_ids, tris = args  # (B,), (B, C)
        row0, col0 = (tile_ids // tiles_x) * tile_size, (tile_ids % tiles_x) * tile_size
        rows, cols = row0[:, None] + local_row, col0[:, None] + local_col  # (B, P)
        on_image = (rows < height) & (cols < width)
        data = table[tris]  # (B, C, T); the pad row for empty slots
        origin_c, origin_r = col0.astype(dtype)[:, None], row0.astype(dtype)[:, None]  # (B, 1)

        def plane(k):  # (B, P, C): w of coefficients k, k + 1, k + 2 at every pixel of the tile
            a, b, c = data[..., k], data[..., k + 1], data[..., k + 2]
            return local_c * a[:, None] + local_r * b[:, None] + (c + origin_c * a + origin_r * b)[:, None]

        w0, w1, w2 = plane(0), plane(3), plane(6)
        w_sum = w0 + w1 + w2
        if orthographic:
            depth = safe_divide(plane(10), w_sum)
            in_front = True
        else:
            depth = safe_divide(data[:, None, :, 9], w_sum)
            in_front = depth > near
        inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0) & (w_sum > 0) & in_front
        depth = jnp.where(inside & on_image[..., None], depth, jnp.inf)
        best_depth = jnp.min(depth, axis=-1)
        # Exact ties go to the smaller id, within an item as across items: the result does not depend on how
        # the triangles were binned and cut into items.
        best_tri = jnp.min(jnp.where(depth == best_depth[..., None], tris[:, None, :], no_id), axis=-1)
        pixel = jnp.where(on_image, rows * width + cols, n_pixels)  # off-image pixels go to a dump slot
        return pixel, best_depth, jnp.where(jnp.isfinite(best_depth), best_tri, -1)

    pixel, depth, tri = jax.lax.map(batch, (item_tile, item_tris))
    pixel, depth, tri = pixel.reshape(-1), depth.reshape(-1), tri.reshape(-1)
    zbuffer = jnp.full(n_pixels + 1, jnp.inf, depth.dtype).at[pixel].min(depth)
    winner = jnp.where((depth == zbuffer[pixel]) & (tri >= 0), tri, no_id).astype(jnp.int32)
    visible = jnp.full(n_pixels + 1, no_id, jnp.int32).at[pixel].min(winner)[:n_pixels]
    return jnp.where(visible == no_id, -1, visible)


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


@jit(static_argnames=("smooth_normals",))
def _attributes(mesh: Mesh, camera: Camera, visible: Int[Array, " N"], *, smooth_normals: bool) -> GBuffer:
    height, width = camera.height, camera.width
    rows, cols = jnp.divmod(jnp.arange(height * width), width)
    dtype = mesh.vertices.dtype
    mask = visible >= 0
    face = mesh.faces[jnp.where(mask, visible, 0)]  # (N, 3)
    cam_vertices = camera.world_to_camera(mesh.vertices)
    if camera.orthographic:  # lifted to z = 1: the same coverage test and (affine) barycentrics
        vertex_depth = cam_vertices[:, 2]
        cam_vertices = cam_vertices.at[:, 2].set(1.0)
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
    if camera.orthographic:
        depth = jnp.einsum("nk,nk->n", bary, vertex_depth[face])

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
    view_dir = camera.toward_camera(position)

    def on_mask(x):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, jnp.zeros_like(x))

    surface = Surface(*(on_mask(x).reshape(height, width, 3) for x in (position, normal, albedo, view_dir)))
    vertex_surface = Surface(position=mesh.vertices, normal=mesh.vertex_normals, albedo=_vertex_albedo(mesh),
                             view_dir=camera.toward_camera(mesh.vertices))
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
        camera: OpenCV pinhole or orthographic camera (orthographic: no near-plane clipping, every face along
            the axis is seen and the nearest ``z`` wins).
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
    dtype = mesh.vertices.dtype
    item_tile, item_tris, table = _bin_triangles(mesh, camera, near, cull_backfaces, tile_size,
                                                 triangles_per_item, table_dtype=np.dtype(dtype))
    if len(item_tile) == 0:
        visible = jnp.full(camera.width * camera.height, -1, jnp.int32)
    else:
        tiles, tris = _batched_items(item_tile, item_tris, table.shape[0] - 1, items_per_batch)
        visible = _zbuffer(
            jnp.asarray(tiles), jnp.asarray(tris), jnp.asarray(table), width=camera.width,
            height=camera.height, tile_size=tile_size, near=float(near), orthographic=camera.orthographic)
    return _attributes(mesh, camera, visible, smooth_normals=smooth_normals)


def gbuffer_from_normal_map(camera: Camera, normals, mask, *, depth=None, position=None,
                            albedo=None) -> GBuffer:
    """A `GBuffer` ``(H, W)`` read straight from a per-pixel normal map: geometry without a mesh.

    Args:
        camera: the camera whose pixel grid the maps are on (``H, W = camera.height, camera.width``).
        normals: ``(H, W, 3)`` world-space normals toward the outside (normalized here; zero-length or
            non-finite normals leave their pixel out of the mask).
        mask: ``(H, W)`` bool, True on the object.
        depth: optional ``(H, W)`` camera-space ``z`` of the surface; pinhole cameras place the point at
            ``depth * K^-1 (u, v, 1)``, orthographic ones at ``(K^-1 (u, v, 1) x, y, depth)``.
        position: optional ``(H, W, 3)`` world positions (wins over ``depth``).
        albedo: optional ``(H, W, 3)`` albedo multiplier (default ones).

    Without ``depth`` and ``position`` an orthographic camera puts the points on its ``z = 0`` plane
    (directional lights and the view direction do not depend on where they are); a pinhole camera needs one
    of them (its view direction does).

    Raises:
        InvalidSceneError: arrays of the wrong shape, or a pinhole camera without depth or position.

    The G-buffer has no triangles (``triangle_id`` -1, zero barycentrics, one dummy vertex), so it is
    shaded per pixel only.
    """
    height, width = camera.height, camera.width
    normals = np.asarray(normals, np.float64)
    mask = np.asarray(mask, bool)
    if normals.shape != (height, width, 3):
        raise InvalidSceneError(f"normal map: expected shape ({height}, {width}, 3), got {normals.shape}")
    if mask.shape != (height, width):
        raise InvalidSceneError(f"normal map mask: expected shape ({height}, {width}), got {mask.shape}")
    length = np.linalg.norm(normals, axis=-1)
    good = np.isfinite(length) & (length > 1e-6)
    mask = mask & good
    unit = np.where(good[..., None], normals / np.where(good, length, 1.0)[..., None], 0.0)
    rows, cols = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([cols, rows, np.ones_like(rows)], axis=-1) @ np.linalg.inv(np.asarray(camera.K,
                                                                                          np.float64)).T
    R, t = np.asarray(camera.R, np.float64), np.asarray(camera.t, np.float64)
    if position is not None:
        position = np.asarray(position, np.float64)
        if position.shape != (height, width, 3):
            raise InvalidSceneError(f"normal map position: expected shape ({height}, {width}, 3), "
                                    f"got {position.shape}")
        cam_z = (position @ R.T + t)[..., 2]
    else:
        if depth is None:
            if not camera.orthographic:
                raise InvalidSceneError("normal map: a pinhole camera needs a depth or position map (the "
                                        "view direction depends on where the surface is)")
            depth = np.zeros((height, width))
        depth = np.asarray(depth, np.float64)
        if depth.shape != (height, width):
            raise InvalidSceneError(f"normal map depth: expected shape ({height}, {width}), "
                                    f"got {depth.shape}")
        cam = rays * depth[..., None] if not camera.orthographic else np.concatenate(
            [rays[..., :2], depth[..., None]], axis=-1)
        position = (cam - t) @ R  # x_world = R^T (x_cam - t)
        cam_z = depth
    finite = np.all(np.isfinite(position), axis=-1)
    mask = mask & finite
    albedo = np.ones((height, width, 3)) if albedo is None else np.asarray(albedo, np.float64)
    if albedo.shape != (height, width, 3):
        raise InvalidSceneError(f"normal map albedo: expected shape ({height}, {width}, 3), "
                                f"got {albedo.shape}")
    dtype = jnp.result_type(float)
    on = mask[..., None]

    def as_array(x):
        return jnp.asarray(np.where(on if x.ndim == 3 else mask, x, 0.0), dtype)

    position = np.where(on, position, 0.0)
    view_dir = camera.toward_camera(jnp.asarray(position, dtype))
    surface = Surface(as_array(position), as_array(unit), as_array(albedo), as_array(np.asarray(view_dir)))
    one = jnp.zeros((1, 3), dtype)
    return GBuffer(
        mask=jnp.asarray(mask),
        depth=as_array(np.where(np.isfinite(cam_z), cam_z, 0.0)),
        triangle_id=jnp.full((height, width), -1, jnp.int32),
        barycentrics=jnp.zeros((height, width, 3), dtype),
        vertex_ids=jnp.zeros((height, width, 3), jnp.int32),
        front_facing=jnp.asarray(mask),
        surface=surface,
        vertex_surface=Surface(one, one, jnp.ones((1, 3), dtype), one),
    )


def silhouette_band(mask, width: int) -> np.ndarray:
    """``(H, W)`` bool: pixels of ``mask`` (the G-buffer's coverage) within ``width`` pixels (Chebyshev
    distance) of an uncovered pixel: the silhouette band, whose photographed values mix object and background
    (a lens, a pixel filter or a mask drawn on the photo). The image border is not a silhouette. Host arrays
    (`silhouette_band_of` on the device); ``width = 0`` gives an empty band."""
    mask = np.asarray(mask, bool)
    if width <= 0:
        return np.zeros_like(mask)
    return np.asarray(silhouette_band_of(jnp.asarray(mask), width))


def silhouette_band_of(mask: Bool[Array, "H W"], width: int) -> Bool[Array, "H W"]:
    """`silhouette_band` as device code (jit-able; ``width`` static): an uncovered pixel's max over the
    ``(2 width + 1)^2`` window, the border padded as covered."""
    if width <= 0:
        return jnp.zeros_like(mask)
    outside = (~mask).astype(jnp.int8)
    near = jax.lax.reduce_window(outside, jnp.int8(0), jax.lax.max, (2 * width + 1, 2 * width + 1), (1, 1),
                                 ((width, width), (width, width)))
    return mask & (near > 0)
