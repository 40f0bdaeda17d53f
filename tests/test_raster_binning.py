"""Rasterizer binning: the G-buffer against a brute-force reference, culling of tiny faces, ties, bounded
work-item memory and compilation reuse."""

from __future__ import annotations

import numpy as np
import pytest

import lightfit as lf
from lightfit import raster

WIDTH, HEIGHT = 48, 40
NEAR = 1e-3


def soup_mesh(seed: int = 0) -> lf.Mesh:
    """~500 faces: a jittered closed icosphere (320 faces) plus 180 random triangles of every size, some
    huge, some reaching behind the cameras used below (near-plane crossings), some inverted."""
    import trimesh

    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.8)
    vertices = np.asarray(sphere.vertices) * (1 + 0.03 * rng.standard_normal((len(sphere.vertices), 1)))
    faces = np.asarray(sphere.faces)
    centers = rng.uniform(-1.6, 1.6, (180, 1, 3))
    scale = np.exp(rng.uniform(np.log(0.02), np.log(3.0), (180, 1, 1)))
    soup = centers + scale * rng.standard_normal((180, 3, 3))
    all_vertices = np.concatenate([vertices, soup.reshape(-1, 3)])
    all_faces = np.concatenate([faces, len(vertices) + np.arange(540).reshape(180, 3)])
    return lf.Mesh.from_arrays(all_vertices, all_faces)


def random_camera(rng) -> lf.Camera:
    """Eyes from inside the geometry (near-plane crossings) to outside it, looking near the origin."""
    direction = rng.standard_normal(3)
    eye = direction / np.linalg.norm(direction) * rng.uniform(0.5, 4.0)
    target = rng.uniform(-0.3, 0.3, 3)
    return lf.Camera.look_at(tuple(eye), tuple(target), width=WIDTH, height=HEIGHT,
                             fov_y_degrees=float(rng.uniform(30.0, 80.0)))


def brute_force(mesh: lf.Mesh, camera: lf.Camera, cull_backfaces: bool, near: float = NEAR):
    """Every pixel center against every face, float64 NumPy: ``(triangle_id (H, W), ambiguous (H, W))``.

    Nearest hit in front of the near plane, ties to the smaller id; ``ambiguous`` marks pixels whose
    answer float32 round-off may change: a center within ~1e-4 (relative) of a covering candidate's edge or
    of the near plane, or two candidates' depths within 1e-5 (relative) of each other.
    """
    K, R, t = (np.asarray(x, np.float64) for x in (camera.K, camera.R, camera.t))
    vertices = np.asarray(mesh.vertices, np.float64) @ R.T + t
    tri = vertices[np.asarray(mesh.faces)]  # (F, 3, 3)
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    planes = np.stack([np.cross(v1, v2), np.cross(v2, v0), np.cross(v0, v1)], axis=1)  # (F, 3, 3)
    det = np.einsum("fi,fi->f", v0, planes[:, 0])
    rows, cols = np.mgrid[0:camera.height, 0:camera.width]
    rays = np.stack([cols, rows, np.ones_like(cols)], -1).reshape(-1, 3) @ np.linalg.inv(K).T  # (P, 3)
    w = np.einsum("pk,fjk->pfj", rays, planes)  # (P, F, 3)
    scale = np.einsum("pk,fjk->pfj", np.abs(rays), np.abs(planes))
    w_sum = w.sum(-1)
    depth = det[None] / np.where(w_sum == 0, 1.0, w_sum)
    signed = w * np.sign(w_sum)[..., None]
    inside = (signed >= 0).all(-1) & (w_sum != 0) & (depth > near)
    if cull_backfaces:
        inside &= (det < 0)[None]
    nearly_inside = (signed >= -1e-4 * scale).all(-1) & (depth > near * (1 - 1e-4))
    if cull_backfaces:
        nearly_inside &= (det < 0)[None]
    edge = nearly_inside & ((np.abs(w) <= 1e-4 * scale).any(-1) | (np.abs(depth - near) <= 1e-4 * near))
    z = np.where(inside, depth, np.inf)
    best = z.min(axis=1)
    ids = np.arange(z.shape[1])
    triangle_id = np.where(np.isfinite(best), np.where(z == best[:, None], ids, z.shape[1]).min(axis=1), -1)
    with np.errstate(invalid="ignore"):  # inf - inf where a pixel has no hit
        close = nearly_inside & (np.abs(np.where(nearly_inside, depth, np.inf) - best[:, None])
                                 <= 1e-5 * np.abs(best[:, None]))
    ambiguous = edge.any(axis=1) | (close.sum(axis=1) > 1)
    shape = (camera.height, camera.width)
    return triangle_id.reshape(shape), ambiguous.reshape(shape)


@pytest.fixture(scope="module")
def soup():
    return soup_mesh()


CAMERA_SEEDS = list(range(6))


@pytest.mark.parametrize("cull_backfaces", [False, True], ids=["both-sides", "cull"])
def test_gbuffer_matches_brute_force(soup, cull_backfaces):
    rng = np.random.default_rng(11 + cull_backfaces)
    crossing = 0
    checked = 0
    for _ in CAMERA_SEEDS:
        camera = random_camera(rng)
        z = (np.asarray(soup.vertices, np.float64) @ np.asarray(camera.R, np.float64).T
             + np.asarray(camera.t, np.float64))[:, 2][np.asarray(soup.faces)]
        crossing += int(((z.min(1) < NEAR) & (z.max(1) > NEAR)).sum())
        gbuffer = lf.rasterize(soup, camera, cull_backfaces=cull_backfaces, near=NEAR)
        expected, ambiguous = brute_force(soup, camera, cull_backfaces)
        got = np.asarray(gbuffer.triangle_id)
        clear = ~ambiguous
        assert ambiguous.mean() < 0.1
        np.testing.assert_array_equal(got[clear], expected[clear])
        np.testing.assert_array_equal(np.asarray(gbuffer.mask)[clear], expected[clear] >= 0)
        checked += int(clear.sum())
    assert crossing > 0  # the cameras do exercise near-plane clipping
    assert checked > 0.9 * len(CAMERA_SEEDS) * WIDTH * HEIGHT


def test_binning_is_exact_whatever_the_tiling_and_the_tiny_face_cull(soup, monkeypatch):
    """Culling tiny faces, tile size and list cutting change the work items, never the G-buffer (bit for
    bit); ties go to the smaller id either way."""
    rng = np.random.default_rng(5)
    cameras = [random_camera(rng) for _ in range(4)]
    kwargs = [dict(), dict(tile_size=5, triangles_per_item=3, items_per_batch=4), dict(tile_size=16)]
    baseline = [[np.asarray(lf.rasterize(soup, c, cull_backfaces=cull, **kw).triangle_id) for kw in kwargs]
                for c in cameras for cull in (False, True)]
    monkeypatch.setattr(raster, "_may_cover_a_center", lambda planes, col0, *args: np.ones(col0.shape, bool))
    for views, camera_cull in zip(baseline, [(c, cull) for c in cameras for cull in (False, True)],
                                  strict=True):
        camera, cull = camera_cull
        unculled = np.asarray(lf.rasterize(soup, camera, cull_backfaces=cull).triangle_id)
        for view in views:
            np.testing.assert_array_equal(view, unculled)


def test_face_chunks_do_not_change_the_work_items(soup, monkeypatch):
    camera = random_camera(np.random.default_rng(3))
    whole = raster._bin_triangles(soup, camera, NEAR, False, 8, 32)
    monkeypatch.setattr(raster, "_FACE_CHUNK", 37)
    chunked = raster._bin_triangles(soup, camera, NEAR, False, 8, 32)
    for a, b in zip(whole, chunked, strict=True):
        np.testing.assert_array_equal(a, b)


def test_tiny_face_cull_drops_most_subpixel_faces():
    """A dense sphere (faces ~0.4 px across): most faces whose box holds a pixel center cover none."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=5)
    mesh = lf.Mesh.from_arrays(np.asarray(sphere.vertices), np.asarray(sphere.faces))
    camera = lf.Camera.look_at((0.3, 0.4, 2.8), width=96, height=96, fov_y_degrees=50.0)
    with_cull = raster._bin_triangles(mesh, camera, NEAR, False, 8, 32)
    pairs = int((with_cull[1] >= 0).sum())
    original = raster._may_cover_a_center
    try:
        raster._may_cover_a_center = lambda planes, col0, *args: np.ones(col0.shape, bool)
        without = raster._bin_triangles(mesh, camera, NEAR, False, 8, 32)
    finally:
        raster._may_cover_a_center = original
    assert pairs < 0.75 * int((without[1] >= 0).sum())
    # ... and nothing they drop was visible.
    visible = np.unique(np.asarray(lf.rasterize(mesh, camera).triangle_id))
    assert np.isin(visible[visible >= 0], with_cull[1]).all()


@pytest.mark.parametrize("triangles_per_item", [1, 2, 32])
def test_exact_ties_go_to_the_smaller_id(quad, triangles_per_item):
    """Two copies of one face: equal depths everywhere; the first copy wins in and across work items (as
    the old binning gave within an item; across items it gave the larger id)."""
    corners = [(-1.0, -1.0, 0.0), (1.0, -1.0, 0.0), (1.0, 1.0, 0.0), (-1.0, 1.0, 0.0)]
    mesh = lf.Mesh.from_arrays(np.asarray(corners), np.array([[0, 1, 2], [0, 1, 2], [0, 2, 3]]))
    camera = lf.Camera.look_at((0.2, 0.1, 3.0), width=WIDTH, height=HEIGHT)
    ids = np.asarray(lf.rasterize(mesh, camera, triangles_per_item=triangles_per_item).triangle_id)
    assert (ids == 0).sum() > 100 and (ids == 1).sum() == 0


def test_work_item_memory_is_bounded():
    """Faces smaller than a tile touch at most 2 x 2 tiles, so the items hold at most ``4 F`` (face, tile)
    pairs plus less than one item of slack per tile; batching pads to at most twice that (plus one batch)."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=6)  # 81,920 faces
    mesh = lf.Mesh.from_arrays(np.asarray(sphere.vertices), np.asarray(sphere.faces))
    camera = lf.Camera.look_at((0.3, 0.4, 2.8), width=512, height=512, fov_y_degrees=50.0)
    tile, per_item, per_batch = 8, 32, 256
    item_tile, item_tris, table = raster._bin_triangles(mesh, camera, NEAR, False, tile, per_item)
    n_faces = mesh.num_faces
    n_tiles = (512 // tile) ** 2
    assert table.shape == (n_faces + 1, 10)
    assert len(item_tile) <= 4 * n_faces / per_item + n_tiles
    assert int((item_tris >= 0).sum()) <= 4 * n_faces
    tiles, tris = raster._batched_items(item_tile, item_tris, n_faces, per_batch)
    assert tris.size <= 2 * (len(item_tile) + per_batch) * per_item
    assert tris.dtype == np.int32 and tiles.dtype == np.int32


def test_similar_views_reuse_the_compiled_kernels(soup):
    camera = lf.Camera.look_at((0.3, 0.2, 3.0), width=WIDTH, height=HEIGHT)
    lf.rasterize(soup, camera)
    zbuffer, attributes = raster._zbuffer._cache_size(), raster._attributes._cache_size()
    for eye in [(0.31, 0.2, 3.0), (0.3, 0.25, 2.9), (-0.3, 0.2, 3.1)]:
        lf.rasterize(soup, lf.Camera.look_at(eye, width=WIDTH, height=HEIGHT))
    assert raster._zbuffer._cache_size() == zbuffer
    assert raster._attributes._cache_size() == attributes
