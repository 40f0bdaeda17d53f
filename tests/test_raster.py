"""Rasterizer: coverage, depth, normals and attributes against analytic ray casting, and its edge cases."""

from __future__ import annotations

import numpy as np
import pytest
import reference as ref
from scipy import ndimage

import lightfit as lf
from lightfit.compiler import jit

shade = jit(lf.shade, static_argnames="effects")  # eager shading would compile every op separately


def band(mask: np.ndarray, pixels: int = 1) -> np.ndarray:
    """Pixels within ``pixels`` of the boundary of ``mask`` (both sides)."""
    return ndimage.binary_dilation(mask, iterations=pixels) & ~ndimage.binary_erosion(mask, iterations=pixels)


def interior(mask: np.ndarray, pixels: int = 2) -> np.ndarray:
    return ndimage.binary_erosion(mask, iterations=pixels)


# ----------------------------------------------------------------------------------- sphere vs. analytic

# Tolerances from the chord error of the icosphere: its faces lie inside the sphere by at most the sagitta
# r (1 - cos(theta)), theta the angular circumradius of a face (~1.3 deg at subdivision 4, ~0.65 at 5);
# along a ray the depth error grows toward the silhouette, hence the margin. Interpolated unit normals are
# within a fraction of theta of the true normal.
SPHERE_CASES = [
    # id, subdivisions, radius, center, eye, width, height, depth_atol (x radius), normal_deg
    ("front-sub4", 4, 1.0, (0.0, 0.0, 0.0), (0.0, 0.0, 3.0), 64, 48, 4e-3, 0.3),
    ("oblique-sub5", 5, 0.7, (0.2, -0.1, 0.1), (1.0, 2.0, 2.5), 96, 64, 1e-3, 0.08),
    ("close-wide-sub4", 4, 1.0, (0.0, 0.0, 0.0), (0.0, 0.0, 1.8), 48, 80, 4e-3, 0.3),
    ("below-sub4", 4, 0.5, (0.0, 1.0, 0.0), (0.3, -1.0, 0.4), 128, 96, 4e-3, 0.3),
]


@pytest.mark.parametrize("case", SPHERE_CASES, ids=[c[0] for c in SPHERE_CASES])
def test_sphere_matches_ray_sphere_intersection(case, icosphere, assert_close):
    _, subdivisions, radius, center, eye, width, height, depth_atol, normal_deg = case
    mesh = icosphere(subdivisions, radius, center)
    camera = lf.Camera.look_at(eye, center, width=width, height=height, fov_y_degrees=45.0)
    gbuffer = lf.rasterize(mesh, camera)
    exact = ref.ray_sphere(camera, center, radius)
    mask, expected = np.asarray(gbuffer.mask), exact["mask"]

    assert expected.sum() > 200, "the sphere should cover a good part of the image"
    mismatch = mask != expected
    assert not np.any(mismatch & ~band(expected, 1)), "mask differs away from the silhouette band"
    assert mismatch.sum() <= 0.02 * band(expected, 1).sum()

    inside = interior(expected, 2) & mask
    assert_close(gbuffer.depth, exact["depth"], rtol=0, atol=depth_atol * radius, where=inside, what="depth")
    assert_close(
        gbuffer.surface.position,
        exact["position"],
        rtol=0,
        atol=1.2 * depth_atol * radius,
        where=inside,
        what="position",
    )
    normal = np.asarray(gbuffer.surface.normal)
    assert_close(np.linalg.norm(normal, axis=-1), 1.0, rtol=0, atol=1e-6, where=mask, what="|normal|")
    assert_close(
        lf.angle_between_deg(normal, exact["normal"]), 0.0, rtol=0, atol=normal_deg, where=inside,
        what="normal angle",
    )
    view = ref._unit(np.asarray(camera.center) - exact["position"])
    assert_close(gbuffer.surface.view_dir, view, rtol=0, atol=1e-5, where=inside, what="view_dir")
    assert np.all(np.asarray(gbuffer.front_facing) == mask), "a closed sphere shows only front faces"
    # Background is zeroed / -1 everywhere.
    assert np.all(np.asarray(gbuffer.triangle_id)[~mask] == -1)
    assert np.all(np.asarray(gbuffer.depth)[~mask] == 0)
    assert np.all(np.asarray(gbuffer.surface.normal)[~mask] == 0)


def test_image_axes_follow_opencv(quad, assert_close):
    """A square in the world's upper-left (x < 0, y > 0) seen from +z with up = +y lands in the image's
    top-left: columns grow with x, rows grow downward; a non-square image keeps width and height apart."""
    corners = [(-0.9, 0.1, 0.0), (-0.1, 0.1, 0.0), (-0.1, 0.9, 0.0), (-0.9, 0.9, 0.0)]
    camera = lf.Camera.look_at((0.0, 0.0, 3.0), width=48, height=40)
    gbuffer = lf.rasterize(quad(corners), camera)
    assert gbuffer.shape == (40, 48)
    rows, cols = np.nonzero(np.asarray(gbuffer.mask))
    assert rows.size > 20
    assert rows.max() < 20 and cols.max() < 24, "expected the top-left quadrant"
    hit = ref.ray_plane(camera, (0, 0, 0), (0, 0, 1))
    x, y = hit["position"][..., 0], hit["position"][..., 1]
    expected = hit["hit"] & (x > -0.9) & (x < -0.1) & (y > 0.1) & (y < 0.9)
    assert not np.any((np.asarray(gbuffer.mask) != expected) & ~band(expected))
    assert_close(gbuffer.depth, hit["depth"], rtol=1e-5, atol=0, where=interior(expected, 1), what="depth")


# ------------------------------------------------------------------------------------------ near plane

L = 40.0  # half-size of the "infinite" quads: most of their triangles cross the near plane or lie behind

NEAR_CASES = [
    # id, corners (CCW from the front), eye, target, near
    ("ground-extends-behind", [(-L, 0, -L), (-L, 0, L), (L, 0, L), (L, 0, -L)], (0, 0.5, 0), (0, 0, 4), 1e-3),
    ("ground-near-clipped", [(-L, 0, -L), (-L, 0, L), (L, 0, L), (L, 0, -L)], (0, 0.5, 0), (0, 0, 4), 2.0),
    (
        "wall-beside-camera",
        [(0.3, -L, -L), (0.3, -L, L), (0.3, L, L), (0.3, L, -L)],
        (0, 0, 0),
        (0, 0, 1),
        1e-3,
    ),
    (  # two corners exactly on the camera plane (z = 0): a naive projection divides by zero there
        "wall-from-camera-plane",
        [(0.3, -L, 0), (0.3, -L, L), (0.3, L, L), (0.3, L, 0)],
        (0, 0, 0),
        (0, 0, 1),
        1e-3,
    ),
    (
        "tilted-through-view",
        [(-L, -L, -L + 1), (L, -L, -L + 1), (L, L, L + 1), (-L, L, L + 1)],
        (0, 0, 0),
        (0.2, 0.1, 1),
        1e-3,
    ),
    (
        "camera-just-above",
        [(-L, 0, -L), (-L, 0, L), (L, 0, L), (L, 0, -L)],
        (0.1, 0.02, 0.3),
        (0.1, -1, 0.5),
        1e-3,
    ),
]


def _plane_of(corners):
    corners = np.asarray(corners, dtype=np.float64)
    normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    return corners, normal / np.linalg.norm(normal)


def _inside_convex_polygon(points, corners, normal):
    inside = np.ones(points.shape[:-1], dtype=bool)
    for i in range(len(corners)):
        edge = corners[(i + 1) % len(corners)] - corners[i]
        inside &= np.sum(np.cross(edge, points - corners[i]) * normal, axis=-1) >= 0
    return inside


@pytest.mark.parametrize("case", NEAR_CASES, ids=[c[0] for c in NEAR_CASES])
def test_quad_crossing_near_plane_matches_ray_plane(case, quad, assert_close):
    """No wrapped triangles: coverage equals the analytic ray-plane hit in front of the near plane and inside
    the quad, except on the one-pixel band around the coverage boundary; depth matches where not huge."""
    _, corners, eye, target, near = case
    corners, normal = _plane_of(corners)
    camera = lf.Camera.look_at(eye, target, width=64, height=48, fov_y_degrees=60.0)
    cam_z = np.asarray(camera.world_to_camera(corners))[:, 2]
    assert cam_z.min() < near < cam_z.max(), "the quad must cross the near plane"
    gbuffer = lf.rasterize(quad(corners), camera, near=near)
    hit = ref.ray_plane(camera, corners[0], normal, near=near)
    expected = hit["hit"] & _inside_convex_polygon(hit["position"], corners, normal)
    mask = np.asarray(gbuffer.mask)
    assert 50 < expected.sum() < expected.size or expected.all()
    wrong = (mask != expected) & ~band(expected, 1)
    assert not np.any(wrong), f"{wrong.sum()} pixels differ from the analytic coverage away from its boundary"
    close = interior(expected, 1) & mask & (hit["depth"] < 10.0)
    assert_close(gbuffer.depth, hit["depth"], rtol=1e-4, atol=0, where=close, what="depth")
    assert np.all(np.asarray(gbuffer.depth)[mask] > near)


def test_triangles_behind_camera_are_not_drawn(quad):
    camera = lf.Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), width=48, height=40)
    behind = [(-1, -1, -2), (1, -1, -2), (1, 1, -2), (-1, 1, -2)]  # z = -2: mirror image of a visible quad
    front = [(-0.2, -0.2, 2), (0.2, -0.2, 2), (0.2, 0.2, 2), (-0.2, 0.2, 2)]
    only_behind = lf.rasterize(quad(behind), camera)
    assert not np.any(np.asarray(only_behind.mask))
    both = lf.Mesh.from_arrays(
        np.array(behind + front, dtype=float), np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    )
    gbuffer = lf.rasterize(both, camera)
    ids = np.asarray(gbuffer.triangle_id)[np.asarray(gbuffer.mask)]
    assert ids.size > 10 and set(np.unique(ids)) <= {2, 3}


# -------------------------------------------------------------------------------------------- facing

FACING_CASES = [
    # id, winding seen from the camera, cull_backfaces, drawn, front_facing
    ("front-nocull", "ccw", False, True, True),
    ("front-cull", "ccw", True, True, True),
    ("back-nocull", "cw", False, True, False),
    ("back-cull", "cw", True, False, False),
]


@pytest.mark.parametrize("case", FACING_CASES, ids=[c[0] for c in FACING_CASES])
def test_backface_culling(case, quad):
    _, winding, cull, drawn, front = case
    corners = [(-0.5, -0.5, 0.0), (0.5, -0.5, 0.0), (0.5, 0.5, 0.0), (-0.5, 0.5, 0.0)]  # CCW seen from +z
    if winding == "cw":
        corners = corners[::-1]
    gbuffer = lf.rasterize(
        quad(corners), lf.Camera.look_at((0.0, 0.0, 2.0), width=48, height=40), cull_backfaces=cull
    )
    mask = np.asarray(gbuffer.mask)
    assert mask.any() == drawn
    if drawn:
        assert mask.sum() > 50
        assert np.all(np.asarray(gbuffer.front_facing)[mask] == front)


def test_culling_does_not_change_a_closed_mesh(icosphere):
    mesh = icosphere(3)
    camera = lf.Camera.look_at((0.5, 0.4, 2.6), width=48, height=40)
    plain = lf.rasterize(mesh, camera)
    culled = lf.rasterize(mesh, camera, cull_backfaces=True)
    np.testing.assert_array_equal(np.asarray(plain.mask), np.asarray(culled.mask))
    same = np.asarray(plain.triangle_id) == np.asarray(culled.triangle_id)
    assert same.mean() > 0.999


# -------------------------------------------------------------------------------- off screen and empty


def _projected_triangle_coverage(camera, triangle):
    """Pixel centers strictly inside the projected triangle, and those within 1e-3 px of an edge."""
    uv, _ = camera.project(np.asarray(triangle, dtype=np.float32))
    uv = np.asarray(uv, dtype=np.float64)
    rows, cols = np.mgrid[0 : camera.height, 0 : camera.width]
    p = np.stack([cols, rows], -1).astype(np.float64)
    edge_values = []
    for i in range(3):
        a, b = uv[i], uv[(i + 1) % 3]
        e = b - a
        edge_values.append((e[0] * (p[..., 1] - a[1]) - e[1] * (p[..., 0] - a[0])) / np.linalg.norm(e))
    edge_values = np.stack(edge_values, -1)
    sign = np.sign(np.sum(edge_values, -1, keepdims=True))
    inside = np.all(edge_values * sign > 0, -1)
    ambiguous = np.any(np.abs(edge_values) < 1e-3, -1)
    return inside, ambiguous


@pytest.mark.parametrize(
    "triangle, expect_pixels",
    [
        ([(-5, -0.5, 0), (-4, -0.5, 0), (-4.5, 0.5, 0)], False),  # fully left of the view
        ([(0.5, 6, 0), (1.5, 6, 0), (1, 7, 0)], False),  # fully above
        ([(-3, -0.6, 0), (0.4, -0.3, 0), (-0.2, 0.7, 0)], True),  # crosses the left border
        ([(0.2, -4, 0), (4, 3.5, 0), (-0.5, 0.3, 0)], True),  # crosses two borders
    ],
    ids=["left", "above", "left-border", "two-borders"],
)
def test_off_screen_triangles(triangle, expect_pixels, all_finite):
    camera = lf.Camera.look_at((0.0, 0.0, 3.0), width=48, height=40)
    mesh = lf.Mesh.from_arrays(np.array(triangle, dtype=float), np.array([[0, 1, 2]]))
    gbuffer = lf.rasterize(mesh, camera)
    inside, ambiguous = _projected_triangle_coverage(camera, triangle)
    mask = np.asarray(gbuffer.mask)
    assert mask.any() == expect_pixels
    np.testing.assert_array_equal(mask[~ambiguous], inside[~ambiguous])
    assert all_finite(gbuffer)


EMPTY_VIEWS = [
    ("behind-camera", (0.0, 0.0, 3.0), (0.0, 0.0, 6.0)),  # looking away from the sphere
    ("beside-frustum", (0.0, 0.0, 3.0), (4.0, 0.0, 3.0)),  # looking sideways, sphere out of the 40 deg cone
    ("far-off-axis", (30.0, 30.0, 30.0), (60.0, 30.0, 30.0)),
]


@pytest.mark.parametrize("eye, target", [c[1:] for c in EMPTY_VIEWS], ids=[c[0] for c in EMPTY_VIEWS])
def test_empty_view_is_background_without_nan(eye, target, icosphere, all_finite):
    mesh = icosphere(3, vertex_colors=np.full((642, 3), 0.5))
    camera = lf.Camera.look_at(eye, target, width=48, height=40)
    gbuffer = lf.rasterize(mesh, camera)
    assert not np.any(np.asarray(gbuffer.mask))
    assert all_finite(gbuffer)
    assert np.all(np.asarray(gbuffer.triangle_id) == -1)
    scene = lf.Scene(
        mesh,
        lf.Material(ks=0.5, shininess=20.0),
        [
            lf.DirectionalLight(direction=(0, 0, 1)),
            lf.PointLight(position=(1, 1, 1)),
            lf.AreaLight(center=(0, 2, 0), normal=(0, -1, 0), samples_per_side=2),
        ],
        lf.AmbientLight(0.3),
    )
    image = np.asarray(
        lf.render_gbuffer(gbuffer, scene.rig, scene.material, lf.Sensor(srgb=True), lf.Effects.of(scene))
    )
    assert np.all(image == 0) and image.shape == (40, 48, 3)
    radiance = np.asarray(shade(gbuffer, scene.rig, scene.material, lf.Effects.of(scene, shading="vertex")))
    assert np.all(radiance == 0)
    compact, index = gbuffer.compact()
    assert index.size == 0 and compact.shape == (0,)


# ----------------------------------------------------------------------------------- tiling invariance


@pytest.mark.parametrize(
    "tile_size, triangles_per_item, items_per_batch",
    [
        (5, 3, 4),  # tiles that do not divide the image, many items per tile, many batches
        (16, 7, 256),  # big tiles split into items
    ],
    ids=["tile5-items3-batch4", "tile16-items7"],
)
def test_binning_parameters_do_not_change_the_result(
    tile_size, triangles_per_item, items_per_batch, icosphere
):
    mesh = icosphere(3)
    camera = lf.Camera.look_at((0.4, 0.3, 2.4), width=44, height=36)
    baseline = lf.rasterize(mesh, camera)
    other = lf.rasterize(
        mesh,
        camera,
        tile_size=tile_size,
        triangles_per_item=triangles_per_item,
        items_per_batch=items_per_batch,
    )
    np.testing.assert_array_equal(np.asarray(other.triangle_id), np.asarray(baseline.triangle_id))
    np.testing.assert_allclose(np.asarray(other.depth), np.asarray(baseline.depth), rtol=0, atol=0)


# ------------------------------------------------------------------------------------------ attributes


def test_flat_and_smooth_normals(icosphere, assert_close):
    import trimesh

    mesh = icosphere(3)
    camera = lf.Camera.look_at((0.3, 0.2, 2.8), width=48, height=40)
    smooth = lf.rasterize(mesh, camera)
    flat = lf.rasterize(mesh, camera, smooth_normals=False)
    mask = np.asarray(flat.mask)
    ids = np.asarray(flat.triangle_id)
    face_normals = trimesh.Trimesh(
        np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False
    ).face_normals
    assert_close(
        flat.surface.normal,
        face_normals[np.where(mask, ids, 0)],
        rtol=0,
        atol=1e-5,
        where=mask,
        what="flat normal",
    )
    # Flat normals are constant per face; smooth ones vary inside a face and track the sphere better.
    exact = ref.ray_sphere(camera, (0, 0, 0), 1.0)
    inside = interior(exact["mask"], 2) & mask
    angle = {
        name: lf.angle_between_deg(g.surface.normal, exact["normal"])[inside]
        for name, g in (("flat", flat), ("smooth", smooth))
    }
    assert angle["smooth"].mean() < 0.3 * angle["flat"].mean()
    assert angle["flat"].max() > 1.5  # subdivision 3: faces ~ 4 deg across
    np.testing.assert_array_equal(np.asarray(smooth.triangle_id), ids)


@pytest.mark.parametrize("eye", [(0.0, 0.0, 3.0), (1.6, 0.7, 2.2)], ids=["frontal", "oblique"])
def test_texture_lookup_is_perspective_correct_and_v_up(eye, quad, assert_close):
    """A linear ramp texture (R = u, G = v) sampled bilinearly is exact, so the albedo must equal the analytic
    UV of each pixel's hit point; ``v = 0`` is the bottom row of the texture image."""
    tex_h, tex_w = 8, 16
    rows, cols = np.mgrid[0:tex_h, 0:tex_w]
    texture = np.stack([cols / (tex_w - 1), 1 - rows / (tex_h - 1), np.full(rows.shape, 0.25)], -1)
    corners = np.array([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], dtype=float)
    mesh = quad(corners, uvs=(corners[:, :2] + 1) / 2, texture=texture)
    camera = lf.Camera.look_at(eye, width=48, height=40)
    gbuffer = lf.rasterize(mesh, camera)
    mask = np.asarray(gbuffer.mask)
    assert mask.sum() > 300
    hit = ref.ray_plane(camera, (0, 0, 0), (0, 0, 1))["position"]
    expected = np.concatenate([(hit[..., :2] + 1) / 2, np.full(hit.shape[:-1] + (1,), 0.25)], -1)
    assert_close(gbuffer.surface.albedo, expected, rtol=0, atol=2e-4, where=interior(mask, 1), what="albedo")
    # The top image row of a frontal view sees high v (texture top): green is larger at the top.
    albedo = np.asarray(gbuffer.surface.albedo)
    top, bottom = np.nonzero(mask.any(1))[0][[0, -1]]
    assert albedo[top][mask[top]][:, 1].mean() > albedo[bottom][mask[bottom]][:, 1].mean() + 0.5
    # The per-vertex albedo samples the texture at the vertex UVs.
    assert_close(
        gbuffer.vertex_surface.albedo,
        expected_vertex := np.concatenate([(corners[:, :2] + 1) / 2, np.full((4, 1), 0.25)], -1),
        rtol=0,
        atol=1e-6,
        what="vertex albedo",
    )
    assert expected_vertex.shape == (4, 3)


def test_vertex_colors_are_interpolated(icosphere, assert_close):
    unit = np.asarray(icosphere(3).vertex_normals)
    colors = 0.5 + 0.5 * unit  # linear in position, so the interpolated color is exact at every hit point
    mesh = icosphere(3, radius=0.8, center=(0.1, 0.0, -0.2), vertex_colors=colors)
    camera = lf.Camera.look_at((0.5, 0.5, 2.5), (0.1, 0.0, -0.2), width=48, height=40)
    gbuffer = lf.rasterize(mesh, camera)
    mask = np.asarray(gbuffer.mask)
    position = np.asarray(gbuffer.surface.position)
    expected = 0.5 + 0.5 * (position - np.array([0.1, 0.0, -0.2])) / 0.8
    assert_close(gbuffer.surface.albedo, expected, rtol=0, atol=2e-6, where=mask, what="albedo")
    assert_close(gbuffer.vertex_surface.albedo, colors, rtol=0, atol=1e-7, what="vertex albedo")
    assert lf.Effects.of(lf.Scene(mesh, lf.Material())).albedo == "vertex"


def test_barycentrics_reconstruct_position(icosphere, assert_close):
    mesh = icosphere(3)
    gbuffer = lf.rasterize(mesh, lf.Camera.look_at((0.2, -0.4, 2.5), width=48, height=40))
    mask = np.asarray(gbuffer.mask)
    bary = np.asarray(gbuffer.barycentrics)
    assert_close(bary.sum(-1), 1.0, rtol=0, atol=1e-6, where=mask, what="sum of barycentrics")
    assert bary.min() >= 0
    ids = np.asarray(gbuffer.vertex_ids)
    np.testing.assert_array_equal(ids[mask], np.asarray(mesh.faces)[np.asarray(gbuffer.triangle_id)[mask]])
    rebuilt = np.einsum("...k,...kc->...c", bary, np.asarray(mesh.vertices)[ids])
    assert_close(rebuilt, gbuffer.surface.position, rtol=0, atol=1e-6, where=mask, what="position")


# ------------------------------------------------------------------------------------ compact / concat


@pytest.fixture(scope="module")
def two_views(icosphere):
    mesh = icosphere(3, vertex_colors=0.5 + 0.5 * np.asarray(icosphere(3).vertex_normals))
    cameras = [
        lf.Camera.look_at((0.0, 0.3, 2.6), width=48, height=40),
        lf.Camera.look_at((2.2, 0.5, -1.0), width=48, height=40),
    ]
    return mesh, [lf.rasterize(mesh, c) for c in cameras]


def _shiny_scene(mesh):
    return lf.Scene(
        mesh,
        lf.Material(ka=0.2, kd=0.7, ks=0.4, shininess=12.0),
        [
            lf.DirectionalLight(direction=(0.3, 0.5, 1.0), intensity=(1.0, 0.9, 0.8)),
            lf.PointLight(position=(1.5, 1.0, 1.5), intensity=3.0),
        ],
        lf.AmbientLight(0.1),
    )


def test_compact_round_trip(two_views, assert_close):
    mesh, (gbuffer, _) = two_views
    compact, index = gbuffer.compact()
    mask = np.asarray(gbuffer.mask)
    np.testing.assert_array_equal(index, np.flatnonzero(mask))
    assert compact.shape == (index.size,) and np.all(np.asarray(compact.mask))

    def per_pixel(g):
        s = g.surface
        return (
            g.depth,
            g.triangle_id,
            g.barycentrics,
            g.vertex_ids,
            g.front_facing,
            s.position,
            s.normal,
            s.albedo,
            s.view_dir,
        )

    for full, small in zip(per_pixel(gbuffer), per_pixel(compact), strict=True):
        full, small = np.asarray(full), np.asarray(small)
        flat = full.reshape((mask.size,) + full.shape[2:])
        rebuilt = flat.copy()
        rebuilt[~mask.reshape(-1)] = flat[~mask.reshape(-1)]  # background untouched
        rebuilt[index] = small
        np.testing.assert_array_equal(rebuilt.reshape(full.shape), full)
    scene = _shiny_scene(mesh)
    for shading in ("pixel", "vertex"):
        effects = lf.Effects.of(scene, shading=shading)
        image = np.asarray(shade(gbuffer, scene.rig, scene.material, effects)).reshape(-1, 3)
        pixels = np.asarray(shade(compact, scene.rig, scene.material, effects))
        assert_close(
            pixels, image[index], rtol=1e-6, atol=1e-7, what=f"{shading} shading of compacted pixels"
        )
    # An explicit pixel list may include background pixels; they stay background.
    chosen, kept = gbuffer.compact(np.array([0, index[3], index[7]]))
    np.testing.assert_array_equal(np.asarray(chosen.mask), [False, True, True])
    np.testing.assert_array_equal(kept, [0, index[3], index[7]])


def test_concatenate_gbuffers_reindexes_vertices(two_views, assert_close):
    mesh, gbuffers = two_views
    compacts = [g.compact()[0] for g in gbuffers]
    joined = lf.concatenate_gbuffers(compacts)
    sizes = [c.shape[0] for c in compacts]
    assert joined.shape == (sum(sizes),)
    assert joined.vertex_surface.position.shape == (2 * mesh.num_vertices, 3)
    np.testing.assert_array_equal(
        np.asarray(joined.vertex_ids[sizes[0] :]), np.asarray(compacts[1].vertex_ids) + mesh.num_vertices
    )
    scene = _shiny_scene(mesh)
    effects = lf.Effects.of(scene, shading="vertex")  # per-vertex specular depends on each view's view dirs
    together = np.asarray(shade(joined, scene.rig, scene.material, effects))
    apart = np.concatenate([np.asarray(shade(c, scene.rig, scene.material, effects)) for c in compacts])
    assert_close(together, apart, rtol=1e-6, atol=1e-7, what="per-vertex shading of joined views")
    view_dirs = [np.asarray(c.vertex_surface.view_dir) for c in compacts]
    assert np.abs(view_dirs[0] - view_dirs[1]).max() > 0.5, "the two views must differ for this test to bite"
