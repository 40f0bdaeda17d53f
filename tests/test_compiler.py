"""lightfit.compiler: the XLA options lightfit's programs are compiled with, and the jit that applies them."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import lightfit as lf
from lightfit import compiler


def test_this_jaxlib_compiles_lightfit_programs_with_the_default_options(monkeypatch):
    assert compiler.supported(compiler.DEFAULT_OPTIONS)
    assert compiler.supported(compiler.FAST_COMPILE_OPTIONS)
    monkeypatch.delenv(compiler.OPTIONS_ENV, raising=False)
    assert compiler.compiler_options.__wrapped__() == compiler.DEFAULT_OPTIONS


def test_an_option_this_jaxlib_does_not_know_is_dropped_not_raised(monkeypatch):
    assert not compiler.supported({"xla_cpu_no_such_option_in_any_jaxlib": True})
    unknown = {"xla_cpu_no_such_option_in_any_jaxlib": True}
    monkeypatch.setattr(compiler, "DEFAULT_OPTIONS", unknown)
    monkeypatch.setattr(compiler, "FAST_COMPILE_OPTIONS", unknown)
    for choice in ("default", "fast-compile"):
        monkeypatch.setenv(compiler.OPTIONS_ENV, choice)
        assert compiler.compiler_options.__wrapped__() == {}


@pytest.mark.parametrize("value, expected", [("off", {}), ("0", {}), ("default", compiler.DEFAULT_OPTIONS),
                                             ("Fast-Compile", compiler.FAST_COMPILE_OPTIONS)])
def test_the_environment_variable_chooses(monkeypatch, value, expected):
    monkeypatch.setenv(compiler.OPTIONS_ENV, value)
    assert compiler.compiler_options.__wrapped__() == expected


def test_a_bad_environment_value_names_the_variable(monkeypatch):
    monkeypatch.setenv(compiler.OPTIONS_ENV, "fastest")
    with pytest.raises(ValueError, match=compiler.OPTIONS_ENV):
        compiler.compiler_options.__wrapped__()


def test_jit_is_jax_jit_with_the_options():
    @compiler.jit(static_argnames=("power",))
    def scaled_power(x, power):
        """Docstring kept."""
        return jnp.sin(x) ** power

    x = jnp.linspace(0.0, 3.0, 7)
    assert scaled_power.__doc__ == "Docstring kept." and scaled_power.__name__ == "scaled_power"
    expected = np.sin(np.asarray(x, np.float64)) ** 3
    np.testing.assert_allclose(scaled_power(x, 3), expected, rtol=1e-5, atol=1e-6)
    assert scaled_power._cache_size() == 1
    scaled_power(x + 1, 3)
    assert scaled_power._cache_size() == 1  # same static structure: no new program
    lowered = scaled_power.lower(x, 2)  # jax.jit's API passes through
    assert "sine" in lowered.as_text()


def test_the_options_change_compilation_not_results(sphere_scene):
    """The same lightfit program compiled with and without the options agrees to float32 rounding."""
    gbuffer, rig, material, sensor, effects = sphere_scene
    with_options = lf.render_gbuffer(gbuffer, rig, material, sensor, effects)
    plain = jax.jit(lf.render_gbuffer.__wrapped__, static_argnames=("effects",))(gbuffer, rig, material,
                                                                                 sensor, effects)
    np.testing.assert_allclose(np.asarray(with_options), np.asarray(plain), rtol=0, atol=2e-6)
    assert float(jnp.max(with_options)) > 0.1  # a lit image, not two blank ones


@pytest.fixture(scope="module")
def sphere_scene():
    mesh = lf.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3, radius=1.0))
    camera = lf.Camera.look_at(eye=(0.0, 0.0, 3.0), width=48, height=48)
    gbuffer = lf.rasterize(mesh, camera)
    rig = lf.LightRig([lf.DirectionalLight(direction=(0.3, 0.4, 1.0), intensity=(0.9, 0.8, 0.7)),
                       lf.PointLight(position=(1.5, 1.0, 2.0), intensity=(2.0, 2.0, 2.0))],
                      lf.AmbientLight(0.05))
    effects = lf.Effects(light_kinds=("directional", "point"), ambient=True, specular=True)
    return gbuffer, rig, lf.Material(), lf.Sensor(), effects


def test_a_lightfit_program_inside_a_user_transformation(sphere_scene):
    """Inside a user's jit, grad or vmap the program is the plain nested jit (JAX takes compiler options only
    on the outermost jit): the same image, and gradients flow."""
    gbuffer, rig, material, sensor, effects = sphere_scene
    direct = np.asarray(lf.render_gbuffer(gbuffer, rig, material, sensor, effects))

    @jax.jit
    def mean_brightness(rig):
        return jnp.mean(lf.render_gbuffer(gbuffer, rig, material, sensor, effects))

    np.testing.assert_allclose(float(mean_brightness(rig)), direct.mean(), rtol=1e-5)
    gradient = jax.grad(mean_brightness)(rig)
    assert float(jnp.sum(gradient.lights[0].intensity)) > 0  # brighter light, brighter image
    scales = jnp.asarray([0.5, 1.0])
    batch = jax.vmap(lambda s: lf.render_gbuffer(gbuffer, eqx.tree_at(lambda r: r.ambient.intensity, rig,
                                                                       rig.ambient.intensity * s),
                                                  material, sensor, effects))(scales)
    np.testing.assert_allclose(np.asarray(batch[1]), direct, rtol=1e-5, atol=1e-6)


def test_a_call_with_a_large_array_gets_xla_defaults(monkeypatch):
    """Arrays of `LARGE_ARRAY` elements or more: XLA's default options (faster kernels, where the run
    dominates); smaller calls: lightfit's (faster compilation). Same values either way. Under
    ``fast-compile`` every call gets its options."""
    monkeypatch.setattr(compiler, "compiler_options", lambda: dict(compiler.DEFAULT_OPTIONS))

    @compiler.jit
    def squared_sum(x):
        return jnp.sum(x * x)

    small = jnp.ones(compiler.LARGE_ARRAY - 1, jnp.float32)
    large = jnp.ones(compiler.LARGE_ARRAY, jnp.float32)
    assert compiler.options_for((small,), {}) == compiler.compiler_options()
    assert compiler.options_for((large,), {}) == {}
    assert float(squared_sum(small)) == compiler.LARGE_ARRAY - 1
    assert float(squared_sum(large)) == compiler.LARGE_ARRAY
    assert squared_sum._cache_size() == 2  # one program per variant
    assert squared_sum._variants[()]._cache_size() == 1  # the large call's: no options
    monkeypatch.setattr(compiler, "compiler_options", lambda: dict(compiler.FAST_COMPILE_OPTIONS))
    assert compiler.options_for((large,), {}) == compiler.FAST_COMPILE_OPTIONS


def test_the_shipped_default_options_give_the_fit_the_suite_tests(monkeypatch):
    """The suite compiles with ``fast-compile`` (tests/conftest.py); a user's programs with the default
    options. The same fit compiled both ways agrees to float32 rounding, and both converge."""
    mesh = lf.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3, radius=1.0))
    camera = lf.Camera.look_at(eye=(0.0, 0.0, 3.0), width=40, height=40)
    truth = lf.LightRig([lf.DirectionalLight(direction=(0.4, 0.3, 1.0), intensity=(0.8, 0.7, 0.6))],
                        lf.AmbientLight(0.05))
    material = lf.Material(ks=0.2, shininess=20.0)
    image = np.asarray(lf.render(lf.Scene(mesh, material, rig=truth), camera))
    noise = lf.NoiseModel(gain=0.0, read_sigma=0.01, bit_depth=32, srgb=False)
    image = np.clip(image + np.random.default_rng(3).normal(0.0, 0.01, image.shape), 0, 1).astype(np.float32)

    def fit(choice):
        monkeypatch.setenv(compiler.OPTIONS_ENV, choice)
        compiler.compiler_options.cache_clear()
        try:
            assert compiler.compiler_options() == (compiler.DEFAULT_OPTIONS if choice == "default"
                                                   else compiler.FAST_COMPILE_OPTIONS)
            return lf.fit_observations(mesh, material, [lf.Observation(camera, image)],
                                       kinds=("directional",), noise=noise)
        finally:
            monkeypatch.undo()
            compiler.compiler_options.cache_clear()

    fast, shipped = fit("fast-compile"), fit("default")
    assert fast.success and shipped.success, (fast.status, shipped.status)
    np.testing.assert_allclose(shipped.values, fast.values, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(shipped.std, fast.std, rtol=1e-3)
    np.testing.assert_allclose(shipped.chi2, fast.chi2, rtol=1e-4)
