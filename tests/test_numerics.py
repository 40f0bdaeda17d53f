"""Safe numerics: values, and finite gradients at zero vectors, ``0**n`` and exponents up to ``1e4``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import lightfit as lf
from lightfit import numerics
from lightfit.compiler import jit
from lightfit.numerics import clamp01, dot, positive_part, safe_divide, safe_normalize

# One jit per function: hypothesis calls these many times with the same shapes.
norm = jit(lf.safe_norm)
normalize = jit(lf.safe_normalize)
power = jit(lf.safe_pow)
divide = jit(safe_divide)
grad_norm = jit(jax.grad(lf.safe_norm))
jac_normalize = jit(jax.jacfwd(lf.safe_normalize))
grad_power = jit(jax.grad(lf.safe_pow, argnums=(0, 1)))
grad_divide = jit(jax.grad(safe_divide, argnums=(0, 1)))

finite_floats = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, width=32)
vectors = st.lists(finite_floats, min_size=3, max_size=3).map(lambda v: np.asarray(v, dtype=np.float32))
tiny_vectors = st.lists(st.floats(-(2.0**-53), 2.0**-53, width=32), min_size=3, max_size=3).map(
    lambda v: np.asarray(v, dtype=np.float32)
)
cosines = st.floats(min_value=-1.0, max_value=1.0, width=32)
exponents = st.one_of(
    st.sampled_from([1.0, 2.0, 1e2, 1e3, 1e4]), st.floats(min_value=1.0, max_value=1e4, width=32)
)


def _finite(*arrays) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in arrays)


# --------------------------------------------------------------------------------------- fixed points

ZERO_CASES = [
    # function, input, expected value, expected gradient (or Jacobian)
    ("safe_norm", np.zeros(3), 0.0, np.zeros(3)),
    ("safe_normalize", np.zeros(3), np.zeros(3), np.zeros((3, 3))),
    ("safe_pow", (0.0, 5.0), 0.0, (0.0, 0.0)),
    ("safe_pow", (0.0, 1.0), 0.0, (0.0, 0.0)),
    ("safe_pow", (-0.5, 1e4), 0.0, (0.0, 0.0)),
    ("safe_pow", (1.0, 1e4), 1.0, (1e4, 0.0)),  # d/dx x^n = n, d/dn x^n = x^n log x = 0 at x = 1
    ("safe_pow", (1e-30, 1e4), 0.0, (0.0, 0.0)),
    ("safe_divide", (1.0, 0.0), 0.0, (0.0, 0.0)),
    ("safe_divide", (0.0, 0.0), 0.0, (0.0, 0.0)),
    ("safe_divide", (3.0, 2.0), 1.5, (0.5, -0.75)),
]


@pytest.mark.parametrize(
    "name, args, value, gradient",
    ZERO_CASES,
    ids=[f"{c[0]}{c[1] if isinstance(c[1], tuple) else '(0)'}" for c in ZERO_CASES],
)
def test_values_and_gradients_at_special_points(name, args, value, gradient):
    if name == "safe_norm":
        got, grad = norm(jnp.asarray(args, jnp.float32)), grad_norm(jnp.asarray(args, jnp.float32))
    elif name == "safe_normalize":
        got, grad = normalize(jnp.asarray(args, jnp.float32)), jac_normalize(jnp.asarray(args, jnp.float32))
    else:
        fn, grad_fn = (power, grad_power) if name == "safe_pow" else (divide, grad_divide)
        x = tuple(jnp.float32(a) for a in args)
        got, grad = fn(*x), grad_fn(*x)
    np.testing.assert_allclose(np.asarray(got), value, rtol=1e-6, atol=0)
    for g, expected in zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(gradient), strict=True):
        np.testing.assert_allclose(np.asarray(g), expected, rtol=1e-6, atol=0)


def test_small_helpers():
    np.testing.assert_array_equal(np.asarray(clamp01(jnp.array([-1.0, 0.25, 2.0]))), [0.0, 0.25, 1.0])
    np.testing.assert_array_equal(np.asarray(positive_part(jnp.array([-1.0, 0.0, 2.0]))), [0.0, 0.0, 2.0])
    np.testing.assert_allclose(
        np.asarray(dot(jnp.ones((4, 3)), jnp.array([1.0, 2.0, 3.0]))), np.full(4, 6.0), rtol=0, atol=0
    )


# -------------------------------------------------------------------------------------- properties


@given(vectors)
def test_safe_norm_matches_numpy_with_finite_gradient(v):
    expected = np.linalg.norm(v.astype(np.float64))
    np.testing.assert_allclose(float(norm(v)), expected, rtol=2e-7 * 4, atol=1e-15)
    grad = np.asarray(grad_norm(v))
    assert _finite(grad)
    if expected > 1e-6:
        np.testing.assert_allclose(grad, v / expected, rtol=1e-5, atol=1e-6)  # d|v| = v / |v|


@given(st.one_of(vectors, tiny_vectors))
def test_safe_normalize_is_unit_or_zero_with_finite_jacobian(v):
    out, jac = np.asarray(normalize(v)), np.asarray(jac_normalize(v))
    assert _finite(out, jac)
    length = np.linalg.norm(v.astype(np.float64))
    if length > 1e-10:
        np.testing.assert_allclose(np.linalg.norm(out), 1.0, rtol=0, atol=1e-6)
        np.testing.assert_allclose(out, v / length, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(jac @ out, 0.0, rtol=0, atol=1e-3 / length)  # no radial component
    elif length < 1e-15:  # inside the zero tolerance (|v|^2 <= 1e-30): zero, zero Jacobian
        assert np.all(out == 0) and np.all(jac == 0)


@given(cosines, exponents)
def test_safe_pow_matches_numpy_with_finite_gradients(x, n):
    x32, n32 = np.float32(x), np.float32(n)
    expected = max(float(x32), 0.0) ** float(n32)
    # exp(n log x) in float32: relative error ~ (1 + |n log x|) * eps, i.e. up to ~70 eps where x^n ~ 1e-30.
    np.testing.assert_allclose(float(power(x32, n32)), expected, rtol=1e-5, atol=1e-30)
    dx, dn = (float(g) for g in grad_power(x32, n32))
    assert np.isfinite(dx) and np.isfinite(dn)
    if x32 > 1e-3:
        np.testing.assert_allclose(dx, float(n32) * float(x32) ** (float(n32) - 1), rtol=1e-4, atol=1e-30)
        np.testing.assert_allclose(dn, expected * np.log(float(x32)), rtol=1e-4, atol=1e-30)
    if x32 <= 0:
        assert dx == 0 and dn == 0


@given(st.floats(0.0, 1.0 + 2.0**-20, width=32), st.floats(1.0, 1e4, width=32))
def test_safe_pow_at_float32_cosines_slightly_above_one(x, n):
    """Dot products of unit vectors can exceed 1 by an ulp or two; the lobe must stay finite and ~1 there."""
    value = float(power(np.float32(x), np.float32(n)))
    assert np.isfinite(value) and value <= np.exp(float(n) * 2.0**-20 * 1.01)


@given(finite_floats, st.one_of(st.just(0.0), finite_floats.filter(lambda d: abs(d) > 1e-3)))
def test_safe_divide_matches_division_with_finite_gradients(a, b):
    got = float(divide(np.float32(a), np.float32(b)))
    if b == 0:
        assert got == 0.0
    else:
        # XLA's CPU backend flushes subnormal floats to zero (inputs and results): below the smallest
        # normal float32 the quotient may read 0.
        np.testing.assert_allclose(got, np.float32(a) / np.float32(b), rtol=1e-6,
                                   atol=np.finfo(np.float32).tiny)
    assert all(np.isfinite(float(g)) for g in grad_divide(np.float32(a), np.float32(b)))


def test_safe_pow_gradients_finite_in_float64_at_extremes(x64):
    x = jnp.array([0.0, 1e-300, 1e-31, 1e-29, 0.5, 1.0 - 1e-12, 1.0])
    for n in (1.0, 1e4):
        grads = jax.vmap(jax.grad(lf.safe_pow, argnums=(0, 1)), in_axes=(0, None))(x, jnp.float64(n))
        assert _finite(*grads) and _finite(lf.safe_pow(x, n))
    np.testing.assert_allclose(
        np.asarray(lf.safe_pow(x, 1e4))[4:], [0.5**1e4, (1 - 1e-12) ** 1e4, 1.0], rtol=1e-12, atol=1e-300
    )


@pytest.mark.parametrize("pixels", [2048, 6957])
def test_dot_jacobian_is_right_under_jit(pixels):
    """``N.L`` times a per-pixel albedo, differentiated with ``jit(jacfwd)`` in the light's tangent tilts and
    log intensities, equals the eager Jacobian. XLA's CPU backend (jax 0.10.2) miscompiled the
    ``jnp.sum(a * b, -1)`` form of this at these sizes: whole columns came out wrong."""
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(pixels, 3)).astype(np.float32)
    normals = jnp.asarray(normals / np.linalg.norm(normals, axis=1, keepdims=True))
    albedo = jnp.asarray(rng.uniform(0.5, 1.0, (pixels, 3)).astype(np.float32))
    base = jnp.array([0.3, 0.7, 0.6], jnp.float32)
    basis = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], jnp.float32)

    def diffuse(q):
        to_light = safe_normalize(base + q[:2] @ basis)
        return positive_part(dot(normals, to_light))[:, None] * albedo * jnp.exp(q[2:5])

    q = jnp.zeros(8, jnp.float32)
    jitted = np.asarray(jit(jax.jacfwd(diffuse))(q)).reshape(-1, 8)
    eager = np.asarray(jax.jacfwd(diffuse)(q)).reshape(-1, 8)
    np.testing.assert_allclose(jitted, eager, rtol=0, atol=1e-5)
    assert np.all(eager[:, 5:] == 0.0)


def test_dot_rejects_other_than_three_vectors():
    with pytest.raises(ValueError, match="3-vectors"):
        dot(jnp.ones((4, 2)), jnp.ones((4, 2)))


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 11])
def test_small_spd_solve_matches_a_float64_solve(n):
    """Batched SPD systems as the search builds them (an equilibrated Gram matrix plus a 1e-6 ridge,
    conditions up to ~1e6), float32: the solution's error against NumPy's float64 solve is within what the
    condition number allows (cond * 1e-6 relative, float32's epsilon being 1.2e-7), under jit."""
    rng = np.random.default_rng(n)
    a = rng.normal(size=(64, 40, n)) + np.where(rng.uniform(size=(64, 1, 1)) < 0.5, 2.0, 0.0)
    a[:8, :, -1] = a[:8, :, 0] * (1 + 1e-4 * rng.normal(size=(8, 40)))  # nearly collinear columns
    gram = np.einsum("bpi,bpj->bij", a, a)
    scale = np.sqrt(np.diagonal(gram, axis1=1, axis2=2))
    unit = gram / (scale[:, :, None] * scale[:, None, :]) + 1e-6 * np.eye(n)
    rhs = rng.normal(size=(64, n))
    solved = np.asarray(jit(numerics.small_spd_solve)(jnp.asarray(unit, jnp.float32),
                                                      jnp.asarray(rhs, jnp.float32)), np.float64)
    exact = np.linalg.solve(unit, rhs[..., None])[..., 0]
    cond = np.linalg.cond(unit)
    error = np.linalg.norm(solved - exact, axis=-1) / np.linalg.norm(exact, axis=-1)
    assert np.all(np.isfinite(solved))
    assert np.all(error <= np.maximum(cond, 10.0) * 1e-6), float(np.max(error / cond))


def test_small_spd_solve_stays_finite_on_a_singular_matrix():
    """A zero matrix (a light that reaches no pixel, before the caller's ridge) gives finite numbers."""
    x = numerics.small_spd_solve(jnp.zeros((2, 3, 3)), jnp.ones((2, 3)))
    assert np.all(np.isfinite(np.asarray(x)))


@pytest.mark.parametrize("rows, cols", [(5, 9), (9, 9), (300, 4), (5376, 9), (20000, 17)])
def test_householder_r_matches_lapack(x64, rows, cols):
    """`numerics.householder_r` (the non-CPU path of `tall_qr_r`) on tall matrices with columns of scales
    1 to 1e-3, a nearly dependent pair and a zero column: ``R`` upper triangular with ``R^T R = A^T A`` and
    the singular values of ``A`` (LAPACK in float64 as the reference), to float64 rounding, and in float32
    within 1e-6 of the largest (the rank decision's ``rcond`` is 1e-5); shapes that are not a multiple of the
    block and wider than tall are padded."""
    rng = np.random.default_rng(rows)
    a = rng.normal(size=(rows, cols)) * np.logspace(0, -3, cols)
    a[:, cols // 2] = 2.0 * a[:, 0] + 1e-7 * rng.normal(size=rows)
    a[:, -1] = 0.0
    expected = np.linalg.svd(a, compute_uv=False)
    for dtype, tolerance in ((np.float64, 1e-13), (np.float32, 1e-6)):
        r = np.asarray(jit(numerics.householder_r)(jnp.asarray(a, dtype)), np.float64)
        assert r.shape == (cols, cols) and np.array_equal(r, np.triu(r))
        got = np.linalg.svd(r, compute_uv=False)[:expected.size]
        assert np.max(np.abs(got - expected)) <= tolerance * expected[0], dtype
        np.testing.assert_allclose(r.T @ r, a.T @ a, atol=10 * tolerance * expected[0] ** 2)
    # the CPU path (LAPACK) is the same triangle up to the rows' signs
    lapack = np.asarray(jit(numerics.tall_qr_r)(jnp.asarray(a)))
    np.testing.assert_allclose(lapack.T @ lapack, a.T @ a, atol=1e-12 * expected[0] ** 2)


def test_householder_r_unrolled_is_the_rolled_triangle(monkeypatch):
    """`numerics.householder_r` unrolled (its form on accelerators, `numerics.fixed_loop`) gives the rolled
    loop's triangle on this machine, to float32 rounding."""
    a = jnp.asarray(np.random.default_rng(4).normal(size=(700, 6)) * np.logspace(0, -2, 6), jnp.float32)
    triangles = []
    for unrolled in (False, True):
        monkeypatch.setattr(numerics, "UNROLL_FIXED_LOOPS", unrolled)
        triangles.append(np.asarray(jax.jit(lambda m: numerics.householder_r(m))(a)))
    largest = float(np.abs(triangles[0]).max())
    np.testing.assert_allclose(triangles[1], triangles[0], rtol=1e-5, atol=1e-6 * largest)
