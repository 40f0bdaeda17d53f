"""Cast shadows: which scenes need them, and per-pixel visibility of every light (sample) by ray casting.

**When.** `needs_shadows` decides at the edge (host NumPy, never in ``jit``): a mesh casts shadows on itself
when it is not convex or holds several objects. The test: vertices merged by position (so split-vertex
meshes such as the box count as one object), connected components by shared vertices (more than one means
several objects: on), and for a single closed object (every edge shared by two faces) whether every vertex
lies on the boundary of its convex hull (``scipy.spatial.ConvexHull``), within `CONVEXITY_TOLERANCE`
(1e-4) of the mesh's diameter: a closed surface whose vertices are all on its hull is that hull (up to
faceting), which cannot shadow itself. Zero-area faces are ignored and windings do not matter. An open
surface (a bowl can shadow its inside) is taken as non-convex unless it is planar. Convex objects never
shadow themselves: the shading's ``max(N.L, 0)`` already is their visibility, and their programs stay free of
any shadow term.

**How: ray casting, not shadow maps.** For every shaded point and light sample a ray goes from the point
(offset by `SHADOW_BIAS` scene radii along its normal, to leave its own surface) toward the light: along
``direction`` for a directional light, to the position for a point light, to each of the
``samples_per_side**2`` sample points for an area light (so area lights get soft edges from their samples).
A ray is blocked when it hits any triangle strictly between its origin and the light (Moeller-Trumbore
in float64). This is exact up to the bias: a shadow map quantizes the occluder depth to its texels and needs
a slope-dependent bias, while here the outline of the sphere-above-plane test is within the mesh's own
faceting error of the analytic ellipse. It is also cheap: like the rasterizer's binning, the rays and
triangles are projected along the rays (orthographically for a directional light, centrally from a point
light or area-light sample) and binned on a grid, and only the triangles whose projected box covers a
ray's cell are tested (`cast_shadow_rays`), so the cost is about ``rays x depth complexity`` instead of
``rays x faces``; pair tests run in chunks of `PAIR_CHUNK`, so memory stays bounded whatever the mesh or
image. It runs on the host, outside ``jit``, like the binning: visibility is not differentiated (it is
piecewise constant in the lights), is computed outside the solve and is carried with the pixels
(`lightfit.raster.Surface.visibility`).

**Bias.** `SHADOW_BIAS` = 1e-3 scene radii: well above float32 round-off of positions (~1e-7 radii) so a
point never shadows itself, and well below the size of any shadowing feature of the test objects (dents of
~0.1 radii). Points near the terminator of a smooth-shaded mesh may still be shadowed by the neighbouring
facets (the "shadow terminator" of flat facets with interpolated normals); there ``N.L`` is near zero, and
data and model see the same facets.

**Boundaries.** `boundary_mask` marks the pixels whose visibility flips when a light moves by a small step
(``margin_deg`` degrees of its direction seen from the object, in both tangent directions, and for point and
area lights also along the radius): the fit excludes those pixels, where the fixed visibility is not to be
trusted.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from lightfit.numerics import safe_normalize
from lightfit.scene import AreaLight, DirectionalLight, LightRig, Mesh, PointLight, area_light_axes

#: A closed mesh with a vertex farther than this (in diameters) inside its convex hull is non-convex.
CONVEXITY_TOLERANCE = 1e-4
#: Ray origins are offset this many scene radii along the surface normal.
SHADOW_BIAS = 1e-3
#: Ray-triangle pairs tested per chunk (host memory ~100 bytes each: ~25 MiB).
PAIR_CHUNK = 1 << 18


# ------------------------------------------------------------------------------------------- when


# The answers of `needs_shadows` for the meshes seen last (a digest of their vertices and faces -> the
# answer): a batch or a series of fits of one object tests it once (the test is ~60 ms on a 5k-face sphere,
# seconds on a million faces; the digest ~1% of that).
_VERDICTS: OrderedDict[bytes, tuple[bool, str]] = OrderedDict()
_VERDICTS_KEPT = 32


def needs_shadows(mesh: Mesh) -> tuple[bool, str]:
    """Whether ``mesh`` can shadow itself, and why (plain words). Host NumPy: call it outside ``jit``.

    Zero-area faces are ignored and windings do not matter (so degenerate or flipped faces of a sphere do not
    turn shadows on); see the module docstring for the test. The answer for a mesh of the same vertices and
    faces as one of the last few is remembered, not computed again.
    """
    vertices = np.ascontiguousarray(mesh.vertices)
    faces = np.ascontiguousarray(mesh.faces)
    digest = hashlib.blake2b(digest_size=20)
    for array in (vertices, faces):
        digest.update(f"{array.dtype.str}{array.shape}".encode())
        digest.update(array.tobytes())
    key = digest.digest()
    if key in _VERDICTS:
        _VERDICTS.move_to_end(key)
        return _VERDICTS[key]
    answer = _self_shadowing(vertices, faces)
    _VERDICTS[key] = answer
    if len(_VERDICTS) > _VERDICTS_KEPT:
        _VERDICTS.popitem(last=False)
    return answer


def _self_shadowing(vertices: np.ndarray, faces: np.ndarray) -> tuple[bool, str]:
    """`needs_shadows` of a mesh's host vertices ``(V, 3)`` and faces ``(F, 3)``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import ConvexHull, QhullError

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    scale = max(float(np.ptp(vertices, axis=0).max()), 1e-30)
    _, inverse = np.unique(np.round(vertices / (1e-7 * scale)).astype(np.int64), axis=0, return_inverse=True)
    merged = inverse.reshape(-1)[faces]  # (F, 3) merged vertex ids
    points = vertices[faces]
    area2 = np.linalg.norm(np.cross(points[:, 1] - points[:, 0], points[:, 2] - points[:, 0]), axis=1)
    longest2 = np.max(np.sum((points - np.roll(points, 1, axis=1)) ** 2, axis=-1), axis=1)
    real = (area2 > 1e-6 * longest2) & (merged[:, 0] != merged[:, 1]) & (merged[:, 1] != merged[:, 2]) \
        & (merged[:, 2] != merged[:, 0])  # slivers (height < 1e-6 of the longest edge) have no area
    merged, points, faces = merged[real], points[real], faces[real]
    if len(merged) == 0:
        return False, "the mesh has no face of positive area"
    used, compact = np.unique(merged, return_inverse=True)
    compact = compact.reshape(-1, 3)
    n = len(used)
    rows = np.concatenate([compact[:, 0], compact[:, 1], compact[:, 2]])
    cols = np.concatenate([compact[:, 1], compact[:, 2], compact[:, 0]])
    components, _ = connected_components(coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)),
                                         directed=False)
    if components > 1:
        return True, f"the mesh holds {components} separate objects"
    _, counts = np.unique(np.sort(np.stack([rows, cols], axis=1), axis=1), axis=0, return_counts=True)
    corners = vertices[np.unique(faces)]
    if not np.all(counts == 2):
        normals = np.cross(points[:, 1] - points[:, 0], points[:, 2] - points[:, 0])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        if np.all(np.abs(normals @ normals[0]) > 1 - 1e-9):
            return False, "the mesh is one open planar surface"
        return True, "the mesh is an open (not closed), curved surface"
    try:
        hull = ConvexHull(corners)
    except QhullError:
        return False, "the mesh is flat (no volume)"
    depth = 0.0
    inside = np.setdiff1d(np.arange(len(corners)), hull.vertices)  # hull vertices are on it by definition
    for start in range(0, len(inside), 1024):  # distance inside the hull's boundary, chunked
        signed = corners[inside[start:start + 1024]] @ hull.equations[:, :3].T + hull.equations[:, 3]
        depth = max(depth, float(-signed.max(axis=1).min()))
        if depth > CONVEXITY_TOLERANCE * scale:
            break
    if depth > CONVEXITY_TOLERANCE * scale:
        return True, f"the mesh is not convex (a vertex {depth / scale:.3g} diameters inside its convex hull)"
    return False, "the mesh is convex (every vertex on its convex hull)"


# ------------------------------------------------------------------------------------------- rays


def light_targets(light) -> tuple[Float[Array, "S 3"], bool]:
    """Where shadow rays go for one light: ``(S, 3)`` points (or one direction for a directional light) and
    whether they are directions (at infinity)."""
    if isinstance(light, DirectionalLight):
        return safe_normalize(light.direction)[None, :], True
    if isinstance(light, PointLight):
        return light.position[None, :], False
    if isinstance(light, AreaLight):
        from lightfit.shading import area_light_samples  # local: shading imports raster, not shadows

        return area_light_samples(light)[0], False
    raise TypeError(f"shadows: unknown light {type(light).__name__}")


def _hits(origins, directions, t_max, triangles) -> np.ndarray:
    """Moeller-Trumbore, float64, pairwise: does ray ``i`` (``o + t d``, ``0 < t < t_max``) hit triangle
    ``i``? All arguments have the pair axis first; triangles ``(N, 3, 3)``."""
    v0 = triangles[:, 0]
    e1, e2 = triangles[:, 1] - v0, triangles[:, 2] - v0
    p = np.cross(directions, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = det != 0
    inv = 1.0 / np.where(ok, det, 1.0)
    s = origins - v0
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = np.einsum("ij,ij->i", directions, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < t_max)


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ``counts (N,)``: the owner ``(sum,)`` of each expanded slot and its rank within its owner."""
    owner = np.repeat(np.arange(len(counts)), counts)
    rank = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, rank


def cast_shadow_rays(triangles: np.ndarray, origins: np.ndarray, target: np.ndarray, at_infinity: bool,
                     *, pair_chunk: int = PAIR_CHUNK) -> np.ndarray:
    """Blocked ``(R,)`` bool for rays from ``origins (R, 3)`` toward one light: the direction ``target``
    (at infinity) or the point ``target`` (rays end there). ``triangles (F, 3, 3)``. Host NumPy, float64.

    Culling: rays and triangles are projected along the rays (orthographically along the direction, or
    centrally from the light point onto the plane facing the query points), binned on a grid over the
    projected ray points, and only the triangles whose projected box covers a ray's cell are tested, exactly,
    in 3-D. Triangles the central projection cannot handle (a vertex behind or beside the light) are tested
    against every ray. Pair tests run in chunks of ``pair_chunk`` (~100 bytes each).
    """
    triangles = np.asarray(triangles, np.float64)
    origins = np.asarray(origins, np.float64)
    target = np.asarray(target, np.float64)
    count = len(origins)
    blocked = np.zeros(count, bool)
    if count == 0 or len(triangles) == 0:
        return blocked
    scale = max(float(np.ptp(triangles.reshape(-1, 3), axis=0).max()), 1e-30)
    if at_infinity:
        axis = target / np.linalg.norm(target)
        u, v = _frame(axis)
        q = np.stack([origins @ u, origins @ v], axis=1)
        tq = np.stack([triangles @ u, triangles @ v], axis=-1)  # (F, 3, 2)
        binnable = np.ones(len(triangles), bool)
        ray_ok = np.ones(count, bool)
    else:
        axis = origins.mean(axis=0) - target
        axis = axis / max(np.linalg.norm(axis), 1e-30)
        u, v = _frame(axis)
        rel = origins - target
        z = rel @ axis
        ray_ok = z > 1e-6 * scale
        zq = np.where(ray_ok, z, 1.0)
        q = np.stack([rel @ u / zq, rel @ v / zq], axis=1)
        trel = triangles - target
        tz = trel @ axis  # (F, 3)
        binnable = np.all(tz > 1e-6 * scale, axis=1)
        tzs = np.where(tz > 1e-6 * scale, tz, 1.0)
        tq = np.stack([trel @ u / tzs, trel @ v / tzs], axis=-1)
    pairs_ray, pairs_tri = [], []
    good = np.flatnonzero(ray_ok)
    if good.size:
        lo, hi = q[good].min(axis=0), q[good].max(axis=0)
        cells = int(np.clip(np.sqrt(len(triangles)) * 2, 8, 512))
        size = np.maximum((hi - lo) / cells, 1e-12 * scale)
        tri_ids = np.flatnonzero(binnable)
        box_lo = np.floor((tq[tri_ids].min(axis=1) - lo) / size).astype(np.int64)
        box_hi = np.floor((tq[tri_ids].max(axis=1) - lo) / size).astype(np.int64)
        inside = np.all(box_hi >= 0, axis=1) & np.all(box_lo < cells, axis=1)
        tri_ids, box_lo, box_hi = tri_ids[inside], np.clip(box_lo[inside], 0, cells - 1), \
            np.clip(box_hi[inside], 0, cells - 1)
        nx, ny = box_hi[:, 0] - box_lo[:, 0] + 1, box_hi[:, 1] - box_lo[:, 1] + 1
        owner, rank = _expand(nx * ny)
        cell = (box_lo[owner, 1] + rank // nx[owner]) * cells + box_lo[owner, 0] + rank % nx[owner]
        order = np.argsort(cell, kind="stable")
        cell_tris = tri_ids[owner[order]]
        per_cell = np.bincount(cell, minlength=cells * cells)
        first = np.cumsum(per_cell) - per_cell
        ray_cell = np.clip(np.floor((q[good] - lo) / size).astype(np.int64), 0, cells - 1)
        ray_cell = ray_cell[:, 1] * cells + ray_cell[:, 0]
        ray_owner, ray_rank = _expand(per_cell[ray_cell])
        pairs_ray.append(good[ray_owner])
        pairs_tri.append(cell_tris[first[ray_cell[ray_owner]] + ray_rank])
    rest_tris = np.flatnonzero(~binnable)
    if rest_tris.size:  # every ray against the triangles the projection cannot bin
        pairs_ray.append(np.repeat(good, rest_tris.size))
        pairs_tri.append(np.tile(rest_tris, good.size))
    rest_rays = np.flatnonzero(~ray_ok)
    if rest_rays.size:
        pairs_ray.append(np.repeat(rest_rays, len(triangles)))
        pairs_tri.append(np.tile(np.arange(len(triangles)), rest_rays.size))
    pair_ray = np.concatenate(pairs_ray) if pairs_ray else np.zeros(0, np.int64)
    pair_tri = np.concatenate(pairs_tri) if pairs_tri else np.zeros(0, np.int64)
    for start in range(0, len(pair_ray), pair_chunk):
        r, t = pair_ray[start:start + pair_chunk], pair_tri[start:start + pair_chunk]
        o = origins[r]
        if at_infinity:
            d = np.broadcast_to(target, o.shape)
            t_max = np.inf
        else:
            d = target - o
            t_max = 1.0
        hit = _hits(o, d, t_max, triangles[t])
        blocked[r[hit]] = True
    return blocked


def light_visibility(mesh: Mesh, position: Float[Array, "N 3"], normal: Float[Array, "N 3"], light, *,
                     bias: float | None = None) -> np.ndarray:
    """Visibility ``(N, S)`` (0 or 1, host NumPy in the mesh's dtype) of one light's ``S`` samples (1 for
    directional and point lights, ``samples_per_side**2`` for an area light) from points ``position`` with
    unit normals ``normal`` (world space). ``bias`` is in world units (default `SHADOW_BIAS` x the mesh's
    radius). Points whose normal faces away from a sample get 1 without a ray: the shading's
    ``max(N.L, 0)`` already zeroes them (so the visibility only says which facing points are shadowed)."""
    vertices = np.asarray(mesh.vertices)
    dtype = vertices.dtype
    if bias is None:
        center = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        bias = SHADOW_BIAS * float(np.max(np.linalg.norm(vertices - center, axis=1)))
    normal = np.asarray(normal, np.float64)
    origins = np.asarray(position, np.float64) + bias * normal  # (N, 3)
    targets, at_infinity = light_targets(light)
    targets = np.asarray(targets, np.float64)
    triangles = np.asarray(vertices, np.float64)[np.asarray(mesh.faces)]
    seen = np.ones((len(origins), len(targets)), dtype)
    for k, target in enumerate(targets):
        toward = np.broadcast_to(target, origins.shape) if at_infinity else target - origins
        facing = np.flatnonzero(np.einsum("ij,ij->i", normal, toward) > 0)  # the others reflect nothing
        blocked = cast_shadow_rays(triangles, origins[facing], target, at_infinity)
        seen[facing, k] = np.where(blocked, 0.0, 1.0)
    return seen


def rig_visibility(mesh: Mesh, position, normal, rig: LightRig, *, bias: float | None = None
                   ) -> tuple[np.ndarray, ...]:
    """Per light of ``rig``, its visibility ``(N, S_k)`` from the points (see `light_visibility`)."""
    return tuple(light_visibility(mesh, position, normal, light, bias=bias) for light in rig.lights)


def never_shadowed(mesh: Mesh, position: Float[Array, "N 3"], normal: Float[Array, "N 3"], lights, *,
                   bias: float | None = None) -> np.ndarray:
    """``(N,)`` bool: the points that none of ``lights`` (any sample of any of them) shadows. Where the
    points were not shadowed by any candidate light of a search, the shading without cast shadows is exact
    for every candidate rig (`lightfit.fitting.fit_shadowed` starts its second attempt there)."""
    free = np.ones(np.shape(position)[0], bool)
    for light in lights:
        free &= np.all(light_visibility(mesh, position, normal, light, bias=bias) > 0, axis=1)
    return free


# ------------------------------------------------------------------------------------------- boundaries


def _moved(light, center: np.ndarray, angle: float, axis: int, sign: float):
    """``light`` moved by ``angle`` radians seen from ``center`` along tangent axis ``axis`` (0, 1), or, for
    ``axis == 2``, along the radius by the same relative amount."""
    import equinox as eqx

    if isinstance(light, DirectionalLight):
        d = np.asarray(safe_normalize(light.direction), np.float64)
        u, v = (np.asarray(a, np.float64) for a in area_light_axes(d))
        if axis == 2:
            return None
        moved = d * np.cos(angle) + sign * np.sin(angle) * (u if axis == 0 else v)
        return eqx.tree_at(lambda li: li.direction, light, jnp.asarray(moved, light.direction.dtype))
    where = (lambda li: li.position) if isinstance(light, PointLight) else (lambda li: li.center)
    p = np.asarray(where(light), np.float64)
    offset = p - center
    distance = np.linalg.norm(offset)
    d = offset / max(distance, 1e-30)
    if axis == 2:
        moved = center + d * distance * (1.0 + sign * np.tan(angle))
    else:
        u, v = (np.asarray(a, np.float64) for a in area_light_axes(d))
        moved = p + sign * distance * np.tan(angle) * (u if axis == 0 else v)
    return eqx.tree_at(where, light, jnp.asarray(moved, where(light).dtype))


def boundary_mask(mesh: Mesh, position, normal, rig: LightRig, visibility: tuple[np.ndarray, ...], *,
                  margin_deg: float = 1.0, bias: float | None = None) -> np.ndarray:
    """``(N,)`` bool: points where some light's visibility (any sample) changes when that light moves by
    ``margin_deg`` (see the module docstring). ``visibility`` is `rig_visibility` at ``rig``."""
    vertices = np.asarray(mesh.vertices, np.float64)
    center = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    angle = np.deg2rad(margin_deg)
    flips = np.zeros(np.shape(position)[0], bool)
    for light, seen in zip(rig.lights, visibility, strict=True):
        for axis in (0, 1, 2):
            for sign in (-1.0, 1.0):
                moved = _moved(light, center, angle, axis, sign)
                if moved is None:
                    continue
                flips |= np.any(light_visibility(mesh, position, normal, moved, bias=bias) != seen, axis=1)
    return flips


# ------------------------------------------------------------------------------------------- G-buffers


def _surface_visibility(mesh: Mesh, surface, mask, rig: LightRig, bias) -> tuple[np.ndarray, ...]:
    shape = np.shape(surface.position)[:-1]
    position = np.asarray(surface.position).reshape(-1, 3)
    normal = np.asarray(surface.normal).reshape(-1, 3)
    keep = np.flatnonzero(np.asarray(mask).reshape(-1)) if mask is not None else np.arange(len(position))
    out = []
    for seen in rig_visibility(mesh, position[keep], normal[keep], rig, bias=bias):
        full = np.ones((len(position), seen.shape[1]), seen.dtype)
        full[keep] = seen
        out.append(full.reshape(shape + (seen.shape[1],)))
    return tuple(out)


def with_visibility(gbuffer, mesh: Mesh, rig: LightRig, *, bias: float | None = None, vertices: bool = False):
    """``gbuffer`` (image ``(H, W)`` or compacted ``(P,)``) with every light's visibility ``(..., S_k)``
    at its foreground points (ones on background) set on its surface; with ``vertices`` also on its
    per-vertex surface (for per-vertex shading). Host step, outside ``jit``."""
    import equinox as eqx

    surface = gbuffer.surface
    seen = _surface_visibility(mesh, surface, gbuffer.mask, rig, bias)
    gbuffer = eqx.tree_at(lambda g: g.surface.visibility, gbuffer,
                          tuple(jnp.asarray(v) for v in seen), is_leaf=lambda x: x is None)
    if vertices:
        vertex = gbuffer.vertex_surface
        seen = _surface_visibility(mesh, vertex, None, rig, bias)
        gbuffer = eqx.tree_at(lambda g: g.vertex_surface.visibility, gbuffer,
                              tuple(jnp.asarray(v) for v in seen), is_leaf=lambda x: x is None)
    return gbuffer
