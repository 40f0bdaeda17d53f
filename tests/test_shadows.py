"""Cast shadows: when they are traced, the ray caster against an analytic outline and a brute-force
reference, gradients with the visibility held fixed, and a shadowed fit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import lightfit as lf
from data_synth.scenes import make_scene
from lightfit.shadows import cast_shadow_rays, light_visibility, needs_shadows, with_visibility


def _mesh(name: str) -> lf.Mesh:
    geometry = make_scene(name)
    return lf.Mesh.from_trimesh(geometry.mesh, texture=geometry.texture)


def _sphere_above_plane(radius=0.5, height=1.0, subdivisions=4):
    ball = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    ball.apply_translation((0.0, 0.0, height))
    plane = trimesh.creation.box(extents=(6.0, 6.0, 0.1))
    plane.apply_translation((0.0, 0.0, -0.05))  # top face at z = 0
    vertices = np.concatenate([ball.vertices, plane.vertices])
    faces = np.concatenate([ball.faces, plane.faces + len(ball.vertices)])
    return lf.Mesh.from_arrays(vertices, faces)


@pytest.mark.parametrize("name, expected", [
    ("sphere", False), ("box", False), ("capsule", False), ("textured_sphere", False),
    ("torus", True), ("blob", True), ("two_objects", True),
])
def test_needs_shadows(name, expected):
    shadows, why = needs_shadows(_mesh(name))
    assert shadows is expected, why
    assert lf.Effects.of(lf.Scene(_mesh(name), lf.Material())).shadows is expected
    assert lf.Effects.of(lf.Scene(_mesh(name), lf.Material()), shadows=not expected).shadows is not expected


def test_needs_shadows_remembers_a_mesh_it_has_seen(monkeypatch):
    """An equal mesh (another object, the same vertices and faces) is not tested again; a changed one is."""
    from lightfit import shadows

    tested = []
    monkeypatch.setattr(shadows, "_VERDICTS", type(shadows._VERDICTS)())
    real = shadows._self_shadowing
    monkeypatch.setattr(shadows, "_self_shadowing", lambda v, f: tested.append(1) or real(v, f))
    sphere = trimesh.creation.icosphere(subdivisions=2)
    assert needs_shadows(lf.Mesh.from_trimesh(sphere))[0] is False
    assert needs_shadows(lf.Mesh.from_trimesh(sphere.copy()))[0] is False
    assert len(tested) == 1
    dented = sphere.copy()
    dented.vertices[0] *= 0.5  # a vertex pushed inside: no longer convex
    assert needs_shadows(lf.Mesh.from_trimesh(dented))[0] is True
    assert len(tested) == 2


def test_shadow_scope_only_when_called_for(look_at):
    rig = lf.LightRig([lf.DirectionalLight((0.3, 0.5, 1.0))], lf.AmbientLight(0.1))
    camera = look_at((0.0, 0.0, 4.0), width=24, height=24)
    convex = _mesh("sphere")
    effects = lf.Effects.of(lf.Scene(convex, lf.Material(), rig=rig))
    gbuffer = lf.rasterize(convex, camera)
    assert not effects.shadows
    assert "shadow" not in lf.traced_terms(lf.shade, gbuffer, rig, lf.Material(), effects)
    concave = _mesh("two_objects")
    effects = lf.Effects.of(lf.Scene(concave, lf.Material(), rig=rig))
    assert effects.shadows
    gbuffer = with_visibility(lf.rasterize(concave, camera), concave, rig)
    assert "shadow" in lf.traced_terms(lf.shade, gbuffer, rig, lf.Material(), effects)
    with pytest.raises(ValueError, match="visibility"):
        lf.shade(lf.rasterize(concave, camera), rig, lf.Material(), effects)


def test_sphere_shadow_on_plane_is_the_analytic_ellipse(x64):
    """A sphere of radius r above the plane z = 0 under a directional light at polar angle theta: its shadow
    is the ellipse of semi-axes r / cos(theta) (along the light's azimuth) and r around the foot of the ray
    through the center. Points disagree with it only within the mesh's faceting error of the outline."""
    radius, height = 0.5, 1.0
    mesh = _sphere_above_plane(radius, height)
    direction = np.array([0.6, 0.25, 1.0])
    direction /= np.linalg.norm(direction)
    grid = np.linspace(-2.0, 2.0, 161)
    xx, yy = np.meshgrid(grid, grid)
    points = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    normals = np.broadcast_to([0.0, 0.0, 1.0], points.shape)
    seen = light_visibility(mesh, points, normals, lf.DirectionalLight(direction))[:, 0]
    center = np.array([0.0, 0.0, height])
    offset = center - points
    along = offset @ direction
    distance = np.linalg.norm(offset - along[:, None] * direction, axis=1)
    analytic = (distance < radius) & (along > 0)
    disagree = (seen == 0) != analytic
    assert np.all(np.abs(distance[disagree] - radius) < 0.01 * radius)
    cos_theta = direction[2]
    area = np.pi * radius * (radius / cos_theta)
    cell = (grid[1] - grid[0]) ** 2
    assert abs(np.sum(seen == 0) * cell / area - 1.0) < 0.02
    foot = center - height / cos_theta * direction  # where the ray through the center meets the plane
    shadowed = points[seen == 0]
    assert np.allclose(shadowed.mean(axis=0)[:2], foot[:2], atol=0.02)


def _reference_blocked(triangles, origin, target, at_infinity):
    """Independent reference: intersect the segment with each triangle's plane, then test the hit point
    with same-side edge tests (no Moeller-Trumbore)."""
    direction = target if at_infinity else target - origin
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]  # every triangle at once (NumPy, float64)
    n = np.cross(b - a, c - a)
    denominator = n @ direction
    parallel = np.abs(denominator) < 1e-15
    t = np.einsum("ij,ij->i", n, a - origin) / np.where(parallel, 1.0, denominator)
    ahead = ~parallel & (t > 0) & (at_infinity | (t < 1))
    p = origin + t[:, None] * direction
    inside = ((np.einsum("ij,ij->i", np.cross(b - a, p - a), n) >= 0)
              & (np.einsum("ij,ij->i", np.cross(c - b, p - b), n) >= 0)
              & (np.einsum("ij,ij->i", np.cross(a - c, p - c), n) >= 0))
    return bool(np.any(ahead & inside))


@pytest.mark.parametrize("light", ["directional", "point"])
def test_ray_caster_matches_a_brute_force_reference(light):
    mesh = _mesh("blob")
    triangles = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)]
    rng = np.random.default_rng(0)
    pick = rng.choice(mesh.num_vertices, size=60, replace=False)
    normals = np.asarray(mesh.vertex_normals, np.float64)[pick]
    origins = np.asarray(mesh.vertices, np.float64)[pick] + 1e-3 * normals
    target = np.array([0.4, 0.8, 0.45]) if light == "directional" else np.array([1.2, 0.9, 0.4])
    at_infinity = light == "directional"
    fast = cast_shadow_rays(triangles, origins, target, at_infinity)
    slow = np.array([_reference_blocked(triangles, o, target, at_infinity) for o in origins])
    assert 0 < fast.sum() < len(fast)  # both outcomes occur
    assert np.array_equal(fast, slow)


def test_area_light_soft_shadow_is_the_visible_fraction_of_its_samples(x64):
    mesh = _sphere_above_plane(0.5, 1.0, subdivisions=3)
    light = lf.AreaLight(center=(0.0, 0.0, 3.0), normal=(0.0, 0.0, -1.0), size=(1.0, 1.0), samples_per_side=4)
    points = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.55, 0.0, 0.0]])
    seen = light_visibility(mesh, points, np.broadcast_to([0.0, 0.0, 1.0], points.shape), light)
    assert seen.shape == (3, 16)
    assert seen[0].sum() == 0 and seen[1].sum() == 16  # umbra, fully lit
    assert 0 < seen[2].sum() < 16  # penumbra: some samples hidden


def test_gradients_at_a_shadow_boundary_are_finite_and_match_finite_differences(x64, look_at):
    """With the visibility held fixed, shading is smooth in the light: gradients at pixels next to a shadow
    edge are finite and agree with central differences."""
    mesh = _sphere_above_plane(0.5, 1.0, subdivisions=3)
    camera = look_at((0.0, -3.0, 4.0), width=32, height=32)
    rig = lf.LightRig([lf.DirectionalLight((0.6, 0.25, 1.0), 1.0)], lf.AmbientLight(0.1))
    effects = lf.Effects.of(lf.Scene(mesh, lf.Material(), rig=rig))
    assert effects.shadows
    gbuffer = with_visibility(lf.rasterize(mesh, camera), mesh, rig)
    seen = np.asarray(gbuffer.surface.visibility[0])[..., 0]
    mask = np.asarray(gbuffer.mask)
    edge = mask & (seen != np.roll(seen, 1, axis=1))  # pixels next to a shadow edge
    assert edge.sum() > 5
    weights = jnp.asarray(edge, jnp.float64)[..., None]

    def loss(direction):
        lit = lf.LightRig([lf.DirectionalLight(direction, 1.0)], rig.ambient)
        return jnp.sum(weights * lf.shade(gbuffer, lit, lf.Material(), effects))

    d0 = jnp.asarray([0.6, 0.25, 1.0])
    grad = np.asarray(jax.grad(loss)(d0))
    assert np.all(np.isfinite(grad))
    step = 1e-6
    fd = np.array([(loss(d0.at[i].add(step)) - loss(d0.at[i].add(-step))) / (2 * step) for i in range(3)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-8)
