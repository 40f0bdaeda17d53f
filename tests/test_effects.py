"""Effects: a scene traces only the terms it calls for, and new values never retrace."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import lightfit as lf
from lightfit.compiler import jit

TRANSCENDENTAL = {"pow", "log", "exp", "exp2", "log1p", "expm1"}


def _directional():
    return lf.DirectionalLight(direction=(0.3, 0.5, 1.0), intensity=0.9)


def _point():
    return lf.PointLight(position=(1.0, 1.0, 2.0), intensity=3.0, attenuation=(0.2, 0.1, 1.0))


def _area():
    return lf.AreaLight(center=(0.0, 2.0, 1.0), normal=(0.0, -1.0, -0.5), size=(0.5, 0.5), samples_per_side=2)


# id, lights, ks, ambient intensity, shading, terms that must be traced, terms that must not
SCENES = [
    (
        "diffuse-directional",
        [_directional],
        0.0,
        0.2,
        "pixel",
        {"ambient", "directional", "diffuse"},
        {"specular", "attenuation", "point", "area"},
    ),
    (
        "diffuse-directional-vertex",
        [_directional],
        0.0,
        0.2,
        "vertex",
        {"ambient", "directional", "diffuse"},
        {"specular", "attenuation", "point", "area"},
    ),
    (
        "diffuse-point",
        [_point],
        0.0,
        0.2,
        "pixel",
        {"point", "diffuse", "attenuation"},
        {"specular", "directional", "area"},
    ),
    ("diffuse-area", [_area], 0.0, 0.2, "pixel", {"area", "diffuse", "attenuation"}, {"specular", "point"}),
    (
        "specular-directional",
        [_directional],
        0.5,
        0.2,
        "pixel",
        {"directional", "diffuse", "specular"},
        {"attenuation", "point", "area"},
    ),
    (
        "specular-point-no-ambient",
        [_point],
        0.5,
        0.0,
        "pixel",
        {"point", "diffuse", "specular", "attenuation"},
        {"ambient", "directional", "area"},
    ),
    (
        "ambient-only",
        [],
        0.5,
        0.3,
        "pixel",
        {"ambient"},
        {"directional", "point", "area", "diffuse", "specular", "attenuation"},
    ),
    (
        "all-kinds",
        [_directional, _point, _area, _directional],
        0.5,
        0.2,
        "vertex",
        {"ambient", "directional", "point", "area", "diffuse", "specular", "attenuation"},
        set(),
    ),
]


@pytest.fixture(scope="module")
def gbuffer(icosphere):
    return lf.rasterize(icosphere(2), lf.Camera.look_at((0.0, 0.0, 3.0), width=32, height=32)).compact()[0]


def _scene(mesh_like, lights, ks, ambient):
    return lf.Scene(
        mesh_like,
        lf.Material(ka=0.5, kd=0.7, ks=ks, shininess=20.0),
        [make() for make in lights],
        lf.AmbientLight(ambient),
    )


@pytest.mark.parametrize("case", SCENES, ids=[c[0] for c in SCENES])
def test_only_called_for_terms_are_traced(case, gbuffer, icosphere):
    _, lights, ks, ambient, shading, present, absent = case
    scene = _scene(icosphere(2), lights, ks, ambient)
    effects = lf.Effects.of(scene, shading=shading)
    assert effects.specular == (ks > 0) and effects.ambient == (ambient > 0)
    assert effects.attenuation == bool({"point", "area"} & present)
    terms = lf.traced_terms(lf.shade, gbuffer, scene.rig, scene.material, effects)
    assert present <= terms, f"missing terms: {present - terms}"
    assert not (absent & terms), f"terms traced that the scene does not call for: {absent & terms}"
    primitives = lf.traced_primitives(lf.shade, gbuffer, scene.rig, scene.material, effects)
    if "specular" in present:
        assert {"exp", "log"} <= primitives, "safe_pow's exp(n log x) should be traced for specular"
    else:
        assert not (TRANSCENDENTAL & primitives), (
            f"a diffuse-only program traced {TRANSCENDENTAL & primitives}"
        )


def test_traced_terms_sees_through_jit(gbuffer, icosphere):
    """`render_gbuffer` is jitted; the scopes inside its sub-jaxpr are still found."""
    scene = _scene(icosphere(2), [_point], 0.0, 0.2)
    effects = lf.Effects.of(scene)
    terms = lf.traced_terms(lf.render_gbuffer, gbuffer, scene.rig, scene.material, lf.Sensor(), effects)
    assert {"point", "attenuation", "diffuse", "ambient"} <= terms and "specular" not in terms
    linear = lf.traced_primitives(lf.render_gbuffer, gbuffer, scene.rig, scene.material, lf.Sensor(), effects)
    srgb = lf.traced_primitives(
        lf.render_gbuffer, gbuffer, scene.rig, scene.material, lf.Sensor(srgb=True), effects
    )
    assert not (TRANSCENDENTAL & linear) and {"exp", "log"} <= srgb  # the sRGB curve's power law


# ------------------------------------------------------------------------------------- Effects.of


def test_effects_of_reads_the_scene(icosphere):
    plain = icosphere(1)
    colored = icosphere(1, vertex_colors=np.full((42, 3), 0.5))
    textured = lf.Mesh.from_arrays(
        np.asarray(plain.vertices), np.asarray(plain.faces), uvs=np.zeros((42, 2)), texture=np.ones((2, 2, 3))
    )
    for mesh, albedo in ((plain, "constant"), (colored, "vertex"), (textured, "texture")):
        assert lf.Effects.of(lf.Scene(mesh, lf.Material())).albedo == albedo
    scene = _scene(plain, [_directional, _area], 0.0, 0.0)
    effects = lf.Effects.of(scene)
    assert effects.light_kinds == ("directional", "area") and not effects.specular and not effects.ambient
    assert lf.Effects.of(scene, specular=True).specular  # a fit that frees ks forces the term on
    assert hash(effects) == hash(lf.Effects.of(scene)) and effects == lf.Effects.of(scene)
    assert lf.Effects.of(scene, specular_model="blinn") != effects


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(light_kinds=("spot",)),
        dict(specular_model="cook-torrance"),
        dict(shading="flat"),
        dict(albedo="uv"),
    ],
    ids=["light-kind", "specular-model", "shading", "albedo"],
)
def test_invalid_effects_raise_naming_the_field(kwargs):
    field = next(iter(kwargs))
    with pytest.raises(lf.InvalidSceneError, match=field):
        lf.Effects(**kwargs)


def test_rig_that_does_not_match_effects_raises(gbuffer):
    effects = lf.Effects(light_kinds=("directional",))
    rig = lf.LightRig([_point()])
    with pytest.raises(lf.InvalidSceneError, match="derive them again"):
        lf.shade(gbuffer, rig, lf.Material(), effects)


# ----------------------------------------------------------------------------------------- retrace


def _rigs(dtype_source):
    """Three rigs with the same structure and different values, built from different kinds of inputs."""
    yield lf.LightRig(
        [
            lf.DirectionalLight(direction=(0.3, 0.5, 1.0), intensity=0.9),
            lf.PointLight(position=(1.0, 1.0, 2.0), intensity=3.0),
        ],
        lf.AmbientLight(0.1),
    )
    yield lf.LightRig(
        [
            lf.DirectionalLight(direction=np.array([-0.2, 0.1, 1.0]), intensity=np.array([1, 2, 3.0])),
            lf.PointLight(position=np.array([0.0, 2.0, 1.0]), intensity=np.float64(5.0)),
        ],
        lf.AmbientLight(np.array(0.4)),
    )
    yield lf.LightRig(
        [
            lf.DirectionalLight(direction=jnp.array([0.1, 0.1, 1.0]), intensity=jnp.array(0.5)),
            lf.PointLight(
                position=jnp.array([1.0, 0.0, 1.0]),
                intensity=jnp.ones(3),
                attenuation=jnp.array([1.0, 0.0, 0.0]),
            ),
        ],
        lf.AmbientLight(jnp.array(0.0)),
    )


def test_new_light_and_material_values_do_not_retrace(gbuffer):
    effects = lf.Effects(light_kinds=("directional", "point"), specular=True)

    @jit(static_argnames="effects")
    @eqx.debug.assert_max_traces(max_traces=1)
    def shade_once(gbuffer, rig, material, effects):
        return lf.shade(gbuffer, rig, material, effects)

    images = []
    for rig, material in zip(
        _rigs(None),
        [
            lf.Material(),
            lf.Material(ks=0.3, shininess=5.0),
            lf.Material(ka=jnp.array([0.1, 0.2, 0.3]), ks=np.float32(0.7)),
        ],
        strict=True,
    ):
        images.append(np.asarray(shade_once(gbuffer, rig, material, effects)))
    assert eqx.debug.get_num_traces(shade_once) == 1
    assert not np.allclose(images[0], images[1]), "the values did change"


def test_render_gbuffer_compiles_once_per_effects(gbuffer):
    cache_size = lf.render_gbuffer._cache_size
    effects = lf.Effects(light_kinds=("directional", "point"), specular=True, specular_model="blinn")
    rigs = list(_rigs(None))
    before = cache_size()
    lf.render_gbuffer(gbuffer, rigs[0], lf.Material(ks=0.2), lf.Sensor(), effects)
    first = cache_size()
    assert first <= before + 1
    for rig, exposure in zip(rigs[1:], (0.5, jnp.array(2.0)), strict=True):
        lf.render_gbuffer(
            gbuffer, rig, lf.Material(ks=0.4, shininess=9.0), lf.Sensor(exposure=exposure), effects
        )
    assert cache_size() == first, "new light, material or exposure values recompiled render_gbuffer"
    lf.render_gbuffer(
        gbuffer,
        rigs[0],
        lf.Material(ks=0.2),
        lf.Sensor(),
        lf.Effects(light_kinds=("directional", "point"), specular=True, specular_model="phong"),
    )
    assert cache_size() == first + 1, "a different Effects is a different program"
