"""Numerically safe primitives: the one place where zero vectors, ``0**n`` and large exponents are handled.

Every function here has finite values *and* finite gradients for every finite input, which is what lets the
shader be differentiated at grazing angles, for lights behind the surface and for shininess up to ``1e4``.
The pattern is the "double where": the unsafe branch is fed a harmless input wherever it would be selected
away, so that its gradient (multiplied by zero by ``where``) is never ``0 * inf = nan``.

It is also the one place for `fixed_loop`, the loop over a static count used by the small iterative solves
below and by the start search: rolled on the CPU, unrolled on accelerators.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import jax
import jax.numpy as jnp
from jax.scipy.special import erf, ndtr
from jaxtyping import Array, ArrayLike, Float

# Squared norms below this are treated as zero vectors. Far below any geometric length in this library
# (scenes are O(1) in size) yet well above float32's smallest normal number (~1e-38).
_TINY_SQUARED_NORM = 1e-30
# Bases at or below this give exactly zero in `safe_pow`; log(1e-30) * n stays finite for every n we allow.
_TINY_BASE = 1e-30


def safe_norm(v: Float[ArrayLike, "... 3"]) -> Float[Array, "..."]:
    """Euclidean norm over the last axis whose gradient at the zero vector is zero instead of NaN."""
    v = jnp.asarray(v)
    squared = dot(v, v)
    nonzero = squared > _TINY_SQUARED_NORM
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, squared, 1.0)), 0.0)


def safe_normalize(v: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3"]:
    """``v / |v|`` over the last axis; the zero vector maps to the zero vector (with zero gradient)."""
    v = jnp.asarray(v)
    squared = dot(v, v)[..., None]
    nonzero = squared > _TINY_SQUARED_NORM
    inv_norm = jnp.where(nonzero, 1.0 / jnp.sqrt(jnp.where(nonzero, squared, 1.0)), 0.0)
    return v * inv_norm


def safe_pow(base: Float[ArrayLike, "..."], exponent: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """``max(base, 0) ** exponent`` for ``exponent > 0``, finite in value and gradient everywhere.

    Computed as ``exp(exponent * log(base))`` on the positive part, so it is accurate for exponents up to
    ``1e4`` (where ``x**n`` underflows gracefully to 0) and its derivative in ``exponent``, ``x**n log x``,
    is defined. Bases ``<= 1e-30`` give exactly 0 with zero gradient.
    """
    base = jnp.asarray(base)
    positive = base > _TINY_BASE
    safe_base = jnp.where(positive, base, 1.0)
    return jnp.where(positive, jnp.exp(exponent * jnp.log(safe_base)), 0.0)


# `safe_exp` saturates above this: a relative change of e^30 ~ 1e13 is far beyond any step a fit needs, and
# keeps every log-parameter's value (and its square in a residual sum) finite in float32.
_EXP_CAP = 30.0


def safe_exp(x: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """``exp(min(x, 30))``: finite in value and gradient for every finite ``x`` (flat beyond 30).

    The map of every log-parameter: a solver step along a direction the data hardly see (a shininess with
    ``ks ~ 1e-6``) can be ~1e4, and ``exp`` of that is ``inf`` in float32 -- and ``1 ** inf`` in the
    specular lobe is NaN.
    """
    return jnp.exp(jnp.minimum(jnp.asarray(x), _EXP_CAP))


def clamp01(x: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """Clip to ``[0, 1]`` (gradient 1 inside, 0 outside)."""
    return jnp.clip(x, 0.0, 1.0)


def positive_part(x: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """``max(x, 0)``: the cosine clamp of every shading term."""
    return jnp.maximum(x, 0.0)


def safe_divide(numerator: Float[ArrayLike, "..."], denominator: Float[ArrayLike, "..."],
                fallback: float = 0.0) -> Float[Array, "..."]:
    """``numerator / denominator`` where the denominator is non-zero, ``fallback`` (zero gradient)
    elsewhere."""
    denominator = jnp.asarray(denominator)
    nonzero = denominator != 0
    return jnp.where(nonzero, numerator / jnp.where(nonzero, denominator, 1.0), fallback)


def dot(a: Float[ArrayLike, "... 3"], b: Float[ArrayLike, "... 3"]) -> Float[Array, "..."]:
    """Dot product of 3-vectors over the last axis, broadcasting leading axes.

    Written out as three products and two sums, not ``jnp.sum(a * b, axis=-1)``: with jax/jaxlib 0.10.2 on
    the CPU, XLA miscompiles that reduction inside ``jit(jacfwd(...))`` once its result is multiplied by
    another per-pixel array (``N.L * albedo``, every diffuse term): beyond ~2k pixels whole Jacobian columns
    came out wrong, and Levenberg–Marquardt stopped far from the optimum. Eager evaluation, single JVPs and
    this form are right (``tests/test_numerics.py::test_dot_jacobian_is_right_under_jit``). It is also a
    plain elementwise fusion, with no reduction to schedule.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    if a.shape[-1:] != (3,) or b.shape[-1:] != (3,):
        raise ValueError(f"dot: expected 3-vectors on the last axis, got shapes {a.shape} and {b.shape}")
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


# Whether `fixed_loop` unrolls: ``None`` decides by the backend (`unroll_fixed_loops`); tests set it to
# compare the two forms of one program on one machine.
UNROLL_FIXED_LOOPS: bool | None = None
_Carry = TypeVar("_Carry")


def unroll_fixed_loops() -> bool:
    """Whether `fixed_loop` unrolls its iterations at trace time: everywhere but on the CPU.

    Why: on a GPU every iteration of a rolled loop is a few kernel launches of its own (the body, the
    counter, copies of the carry), each costing the host ~5-15 us whatever its size; the search's and the
    small solves' loops of 3-9 iterations over tiny arrays made the 512² engine program ~1800 kernels for
    ~3 ms of GPU work on an NVIDIA H200. Unrolled, XLA fuses across iterations and the carry is not copied:
    the engine program took 15.5 instead of 20.1 ms at 512² on one H200, and ~4 s longer to compile
    (`benchmarks/results/engine_gpu-h200-s20-loops.md`). On the CPU a rolled loop costs ~nothing per
    iteration and keeps the program and its compile small (unrolled, the 64² whole fit took 44 instead of
    11 ms there). Decided by the default backend when a program is traced (the program store keys its
    programs on that backend too); `UNROLL_FIXED_LOOPS` overrides it."""
    if UNROLL_FIXED_LOOPS is not None:
        return UNROLL_FIXED_LOOPS
    return jax.default_backend() != "cpu"


def fixed_loop(lower: int, upper: int, body: Callable[[int, _Carry], _Carry], init: _Carry) -> _Carry:
    """``jax.lax.fori_loop(lower, upper, body, init)`` for static Python bounds, unrolled where
    `unroll_fixed_loops` (then ``body`` gets Python ints: its indexing is static)."""
    if unroll_fixed_loops():
        carry = init
        for i in range(lower, upper):
            carry = body(i, carry)
        return carry
    return jax.lax.fori_loop(lower, upper, body, init)


def small_spd_solve(matrix: Float[ArrayLike, "... n n"], rhs: Float[ArrayLike, "... n"]
                    ) -> Float[Array, "... n"]:
    """``matrix^-1 rhs`` for symmetric positive-definite ``matrix`` (small ``n``), batched over leading axes.

    Gauss-Jordan elimination without pivoting (none is needed for a positive-definite matrix) as elementwise
    array operations over the whole batch, one loop iteration per pivot: the search solves millions of 3x3-6x6
    systems, one per (candidate, partial rig, channel), and ``jnp.linalg.solve`` runs LAPACK's LU once per
    matrix on the CPU. A `fixed_loop` (rolled on the CPU: a small program). A pivot that is
    not positive (a matrix that is not positive definite within rounding) is floored at the smallest
    normal number, so the result stays finite where the matrix is zero; callers add a ridge.
    """
    matrix, rhs = jnp.asarray(matrix), jnp.asarray(rhs)
    n = matrix.shape[-1]
    tiny = jnp.finfo(matrix.dtype).tiny
    augmented = jnp.concatenate([matrix, rhs[..., None]], axis=-1)  # (..., n, n + 1)

    def eliminate(k, augmented):
        row = jax.lax.dynamic_index_in_dim(augmented, k, axis=-2, keepdims=False)  # (..., n + 1)
        pivot = jnp.maximum(jax.lax.dynamic_index_in_dim(row, k, axis=-1, keepdims=False), tiny)
        row = row / pivot[..., None]
        column = jax.lax.dynamic_index_in_dim(augmented, k, axis=-1, keepdims=False)  # (..., n)
        augmented = augmented - column[..., :, None] * row[..., None, :]
        return jax.lax.dynamic_update_index_in_dim(augmented, row, k, axis=-2)

    return fixed_loop(0, n, eliminate, augmented)[..., n]


# Rows per block of `tall_qr_r`'s sums: each sum over rows is a sum over blocks of sums within a block, so its
# rounding grows with ~sqrt(block) + sqrt(N / block) rather than with the backend's order over all N rows.
_QR_BLOCK = 256


def tall_qr_r(matrix: Float[ArrayLike, "N p"]) -> Float[Array, "p p"]:
    """The upper-triangular ``R`` ``(p, p)`` of ``matrix = Q R`` for a tall ``matrix (N, p)`` (the rows' signs
    are arbitrary: ``R^T R = matrix^T matrix``, the same singular values and right singular vectors).

    On the CPU, LAPACK's ``geqrf``. Elsewhere ``p`` Householder reflections as whole-array passes (a norm, a
    matrix-vector product and a rank-one update per column), the numerics of LAPACK's unblocked ``geqr2``
    with blocked sums (`_QR_BLOCK`): on an NVIDIA H100 cuSOLVER's ``geqrf`` took 71 ms for the 5.3M x 9
    Jacobian of a 2048² fit, most of the engine, where these passes are memory bound. (On the CPU the passes
    were 2-4x slower than LAPACK and their float32 rounding up to 1e-5 of the largest singular value at
    200k rows, LAPACK's 1e-7.)"""
    matrix = jnp.asarray(matrix)
    n, p = matrix.shape
    if n < p:  # zero rows leave R^T R unchanged and make R square
        matrix = jnp.concatenate([matrix, jnp.zeros((p - n, p), matrix.dtype)])
    return jax.lax.platform_dependent(matrix, default=householder_r,
                                      cpu=lambda a: jnp.linalg.qr(a, mode="r"))


def householder_r(matrix: Float[ArrayLike, "N p"]) -> Float[Array, "p p"]:
    """`tall_qr_r` by Householder reflections on any backend (see there). A matrix with fewer rows than
    columns, or rows not a multiple of `_QR_BLOCK`, is padded with zero rows (which leave ``R^T R``
    unchanged)."""
    matrix = jnp.asarray(matrix)
    n, p = matrix.shape
    padded = max(p, -(-n // _QR_BLOCK) * _QR_BLOCK if n > _QR_BLOCK else n)
    if padded > n:
        matrix = jnp.concatenate([matrix, jnp.zeros((padded - n, p), matrix.dtype)])
    block = _QR_BLOCK if padded % _QR_BLOCK == 0 else padded
    rows = jnp.arange(padded)

    def row_sum(x):  # sum over the leading (row) axis, block by block
        return jnp.sum(jnp.sum(x.reshape((padded // block, block) + x.shape[1:]), axis=1), axis=0)

    def reflect(k, a):
        column = jax.lax.dynamic_index_in_dim(a, k, axis=1, keepdims=False)
        x = jnp.where(rows >= k, column, 0.0)
        norm = jnp.sqrt(row_sum(x * x))
        head = jax.lax.dynamic_index_in_dim(column, k, keepdims=False)
        # x - alpha e_k with alpha of the sign opposite to the head: no cancellation
        v = jnp.where(rows == k, head - jnp.where(head >= 0, -norm, norm), x)
        vv = row_sum(v * v)
        scale = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
        return a - (scale * v)[:, None] * row_sum(v[:, None] * a)[None, :]

    return jnp.triu(fixed_loop(0, p, reflect, matrix)[:p])


_INV_SQRT_2PI = 0.3989422804014327
_INV_SQRT_2 = 0.7071067811865476


def _normal_pdf(z):
    return _INV_SQRT_2PI * jnp.exp(-0.5 * z * z)


def clipped_normal_mean(mean: Float[ArrayLike, "..."], std: Float[ArrayLike, "..."], upper: float = 1.0
                        ) -> Float[Array, "..."]:
    """The mean reading of a sensor that saturates, adds Gaussian noise, clips at zero and whose top-coded
    readings are discarded: ``E[max(X, 0) | X < upper]`` for ``X ~ Normal(min(mean, upper), std^2)``.

    ``min(mean, upper)`` is the full well (the clean value cannot exceed full scale); clipping the noisy value
    at 0 raises the mean of dark pixels (to ``0.40 std`` at ``mean = 0``), and discarding readings at the top
    lowers the mean of pixels near full scale (to ``upper - 0.80 std`` at ``mean >= upper``). Far from both
    ends it is ``mean``. Smooth and increasing in ``mean`` for every real ``mean`` (a negative ``mean`` tends
    to 0 with a non-zero slope). ``std = 0`` (or non-finite) gives ``clip(mean, 0, upper)``. Finite values and
    gradients for every finite input; in float32 the absolute error is ~1e-7 for ``std <= upper`` and stays
    below ~1e-5 up to ``std = 1000 upper``.
    """
    x, _, noisy, _, b, truncated = _clipped_parts(mean, std, upper)
    return jnp.where(noisy, truncated / ndtr(b), jnp.clip(x, 0.0, upper))


def _clipped_parts(mean, std, upper: float):
    """The shared terms of `clipped_normal_mean`: the full-well mean ``x``, the usable ``std`` ``s``, whether
    it is noisy, ``P(0 < X < upper)``, ``b = (upper - x) / s`` and ``E[max(X, 0); X < upper]``."""
    x = jnp.minimum(jnp.asarray(mean), upper)
    std = jnp.asarray(std)
    noisy = jnp.isfinite(std) & (std > 0)
    s = jnp.where(noisy, std, 1.0)
    a, b = x / s, (upper - x) / s  # b >= 0, so ndtr(b) >= 1/2: no division by ~0
    # E[max(X, 0); X < upper] = x P(0 < X < upper) + s (pdf(a) - pdf(b)). Both differences are written so
    # that they do not cancel: P(0 < X < upper) with ndtr tails when a < 0 and with erf (accurate near 0)
    # otherwise, and pdf(a) - pdf(b) as the larger pdf times expm1(-|b^2 - a^2| / 2) (never overflows). Taken
    # as plain differences they lost all digits for std >> upper (both ~1/2 and ~0.4): the mean stopped
    # increasing.
    inside = jnp.where(a < 0, ndtr(a) - ndtr(-b), 0.5 * (erf(a * _INV_SQRT_2) + erf(b * _INV_SQRT_2)))
    squares = ((upper - 2.0 * x) / s) * (upper / s)  # b^2 - a^2
    shrink = jnp.expm1(-0.5 * jnp.abs(squares))
    pdf_difference = jnp.where(squares >= 0, -_normal_pdf(a) * shrink, _normal_pdf(b) * shrink)
    truncated = x * inside + s * pdf_difference
    return x, s, noisy, inside, b, truncated


def clipped_normal_mean_and_slope(mean: Float[ArrayLike, "..."], std: Float[ArrayLike, "..."],
                                  upper: float = 1.0) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """`clipped_normal_mean` (the same expression) and its derivative in ``mean``, in closed form
    from the same terms instead of differentiating through every ``erf`` (the fit's Jacobian rows).

    With ``m = N / Phi(b)``, ``N = x (Phi(b) - Phi(-a)) + s (pdf(a) - pdf(b))``, ``a = x / s``,
    ``b = (upper - x) / s``: ``dN/dx = P(0 < X < upper) - (upper / s) pdf(b)`` and
    ``dPhi(b)/dx = -pdf(b) / s``, so ``dm/dx = (P(0 < X < upper) - pdf(b) (upper - m) / s) / Phi(b)``;
    zero above ``upper`` (the full well); without noise the slope of ``clip``.
    """
    raw = jnp.asarray(mean)
    x, s, noisy, inside, b, truncated = _clipped_parts(raw, std, upper)
    denominator = ndtr(b)
    noisy_value = truncated / denominator
    value = jnp.where(noisy, noisy_value, jnp.clip(x, 0.0, upper))
    noisy_slope = (inside - _normal_pdf(b) * (upper - noisy_value) / s) / denominator
    slope = jnp.where(noisy, noisy_slope, ((x > 0.0) & (x < upper)).astype(noisy_value.dtype))
    return value, jnp.where(raw < upper, slope, 0.0)


# z of the standard normal's 0.999 quantile (the acceptance test's level).
_Z_999 = 3.090232306167813


def chi2_quantile_999(dof: Float[ArrayLike, "..."], xp=jnp) -> Float[Array, "..."]:
    """The 0.999 quantile of a chi-square with ``dof`` degrees of freedom, by the Wilson–Hilferty cube
    approximation (relative error below 2% at ``dof >= 3``, below 0.1% at ``dof >= 100``). ``xp``:
    ``jax.numpy`` (device code) or ``numpy`` (the host's words: no dispatch of device operations), in JAX's
    default float type either way, so host and device agree."""
    dof = xp.maximum(xp.asarray(dof, jnp.result_type(float)), 1.0)
    return dof * (1.0 - 2.0 / (9.0 * dof) + _Z_999 * xp.sqrt(2.0 / (9.0 * dof))) ** 3
