"""Per-image lights with a shared unknown material: the photometric-stereo calibration problem.

Every image ``k`` of one camera and one geometry (a normal map or a rasterized mesh, compacted to ``P``
pixels) has its own directional light, a unit direction ``l_k`` and an RGB intensity ``E_k``; the material is
shared: ``kd`` is held (the gauge, below) and the specular ``ks`` scale and exponent ``n`` are fitted when the
effects trace a specular term (Phong or Blinn-Phong, `lightfit.effects.Effects.specular_model`). The model of
image ``k`` is lightfit's own shader, ``E_k * shade_light(gbuffer, DirectionalLight(l_k, 1), material)``.

**Gauge.** Only ``albedo x intensity`` is identifiable per color channel: ``kd`` is held at its given value,
so the fitted intensities are the lights' intensities times the albedo (one unknown global scale per
channel against the true ones). ``ks`` is relative to that albedo.

**Solver: block structure.** One light's 5 parameters (two tangent angles of the direction, three log
intensities) touch one image only; the ``S`` shared parameters (log ``ks`` scale, log ``n``) touch all.
Levenberg-Marquardt's normal equations are therefore block-arrow: per image ``A_k`` (5 x 5) and ``B_k`` (5 x
S), and ``C`` (S x S). Each step eliminates the lights (Schur complement ``C - sum_k B_k^T A_k^-1 B_k``),
solves the ``S x S`` system, and back-substitutes every light independently: ``O(K)`` work, vmapped over the
images, one compiled program. Jacobians are forward-mode through the shader (7 tangents per image).

**Robust loss (IRLS).** The residuals are the photos' whitened differences (``weights`` as in
`lightfit.problem.Problem`; 1 without a noise model). With ``robust="huber"`` the fit is the Huber
M-estimate, solved by iteratively re-weighted least squares: the residual scale ``sigma`` is 1.4826 x the
median absolute residual (1 when the noise is known), residuals beyond ``robust_scale * sigma`` are
down-weighted by ``robust_scale * sigma / |r|``, and the weights are recomputed from the converged solution
for ``irls_rounds`` rounds. That is what makes attached-shadow terminators, unmodelled gloss and inter-
reflections outliers rather than bias; nothing here is tuned to one object.

**Statistics.** ``chi2`` is the sum of the plain whitened squared residuals (no robust weights). The
covariance is the sandwich estimate ``H^-1 M H^-1`` with ``H = J^T W J`` (``W`` the robust weights) and
``M = sum_i w_i^2 r_i^2 J_i^T J_i`` (the scores' outer products, heteroscedasticity-consistent), which is
``sigma^2 (J^T J)^-1`` for Gaussian noise without outliers.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lightfit.effects import Effects
from lightfit.numerics import safe_normalize
from lightfit.raster import GBuffer
from lightfit.scene import DirectionalLight, InvalidSceneError, Material
from lightfit.shading import shade_light

ROBUST_LOSSES = (None, "huber")
# Largest LM step per parameter: tangent angles (rad) and log intensities.
_STEP_BOUND = np.array([0.2, 0.2, 1.0, 1.0, 1.0])  # NumPy: nothing runs on the device at import


@dataclasses.dataclass(frozen=True)
class PerImageOptions:
    """How the per-image-lights fit is solved (static).

    Attributes:
        robust: ``"huber"`` (default) or ``None`` (plain least squares).
        robust_scale: the Huber transition in residual standard deviations.
        irls_rounds: re-weighting rounds of the robust loss (each a full LM solve from the last solution).
        max_steps: LM steps per solve.
        rtol: a solve stops when a step lowers the cost by less than this fraction.
    """

    robust: str | None = "huber"
    robust_scale: float = 2.0
    irls_rounds: int = 3
    max_steps: int = 100
    rtol: float = 1e-5

    def __post_init__(self):
        if self.robust not in ROBUST_LOSSES:
            raise InvalidSceneError(f"per-image fit: robust must be one of {ROBUST_LOSSES}, "
                                    f"got {self.robust!r}")
        if self.irls_rounds < 1 or self.max_steps < 1 or not self.robust_scale > 0:
            raise InvalidSceneError("per-image fit: irls_rounds, max_steps >= 1 and robust_scale > 0 needed")


@dataclasses.dataclass(frozen=True)
class PerImageResult:
    """The fitted lights (one per image) and shared material, with sandwich standard errors.

    Attributes:
        directions: ``(K, 3)`` unit vectors toward each image's light, world space.
        intensities: ``(K, 3)`` RGB intensities times the albedo (the gauge: module docstring).
        direction_std_deg: ``(K,)`` RMS angular standard error of each direction, degrees.
        intensity_std: ``(K, 3)`` standard errors of the intensities.
        material: the fitted material (``kd`` as given).
        ks_scale, shininess: the fitted specular scale (multiplying the given ``ks``) and exponent, with
            ``ks_scale_std``, ``shininess_std`` (``nan`` when not fitted).
        covariance: ``(5 K + S, 5 K + S)`` sandwich covariance of the local parameters (per image: two tangent
            angles in radians, three log intensities; then log ks scale, log n).
        chi2: plain whitened chi-square at the solution; ndata: residuals that count; sigma: the robust
            residual scale of the last round.
        steps: LM steps over every round; converged: every solve stopped on its tolerance; time_s: wall time.
        held: what is held, in words.
    """

    directions: np.ndarray
    intensities: np.ndarray
    direction_std_deg: np.ndarray
    intensity_std: np.ndarray
    material: Material
    ks_scale: float
    ks_scale_std: float
    shininess: float
    shininess_std: float
    covariance: np.ndarray
    chi2: float
    ndata: int
    sigma: float
    steps: int
    converged: bool
    time_s: float
    held: tuple[str, ...]


def _tangent_basis(direction):
    """Two unit vectors ``(3,)`` orthogonal to unit ``direction`` and to each other."""
    helper = jnp.where(jnp.abs(direction[2]) < 0.9, jnp.array([0.0, 0.0, 1.0], direction.dtype),
                       jnp.array([1.0, 0.0, 0.0], direction.dtype))
    u = safe_normalize(jnp.cross(direction, helper))
    return u, jnp.cross(direction, u)


class _Anchor(eqx.Module):
    direction: jnp.ndarray  # (K, 3)
    intensity: jnp.ndarray  # (K, 3)
    material: Material


def _unpack(theta, phi, anchor_dir, anchor_int, material: Material, specular: bool):
    u, v = _tangent_basis(anchor_dir)
    direction = safe_normalize(anchor_dir + theta[0] * u + theta[1] * v)
    intensity = anchor_int * jnp.exp(theta[2:5])
    if specular:
        material = Material(ka=material.ka, kd=material.kd, ks=material.ks * jnp.exp(phi[0]),
                            shininess=material.shininess * jnp.exp(phi[1]))
    return direction, intensity, material


def _image_residual(theta, phi, anchor_dir, anchor_int, observed, weights, gbuffer, material, effects):
    """Plain whitened residuals ``(P, 3)`` of one image."""
    direction, intensity, mat = _unpack(theta, phi, anchor_dir, anchor_int, material, effects.specular)
    model = intensity * shade_light(gbuffer, DirectionalLight(direction, 1.0), mat, effects)
    return weights * (model - observed)


def _linearize(theta, phi, anchor: _Anchor, observed, weights, gbuffer, effects):
    """Residuals ``(K, P, 3)`` and Jacobians ``(K, P, 3, 5)``, ``(K, P, 3, S)`` at ``theta, phi``."""
    def one(t, d, e, y, w):
        fn = functools.partial(_image_residual, anchor_dir=d, anchor_int=e, observed=y, weights=w,
                               gbuffer=gbuffer, material=anchor.material, effects=effects)
        r = fn(t, phi)
        jt, jp = jax.jacfwd(fn, argnums=(0, 1))(t, phi)
        return r, jt, jp

    return jax.vmap(one)(theta, anchor.direction, anchor.intensity, observed, weights)


def _normal_equations(r, jt, jp, robust_w):
    """Blocks of ``J^T W J`` and ``J^T W r``: ``A (K, 5, 5)``, ``B (K, 5, S)``, ``C (S, S)``, ``g_t (K, 5)``,
    ``g_p (S,)``."""
    w = robust_w[..., None]
    A = jnp.einsum("kpci,kpc,kpcj->kij", jt, robust_w, jt)
    B = jnp.einsum("kpci,kpc,kpcj->kij", jt, robust_w, jp)
    C = jnp.einsum("kpci,kpc,kpcj->ij", jp, robust_w, jp)
    g_t = jnp.einsum("kpci,kpc->ki", jt * w, r)
    g_p = jnp.einsum("kpci,kpc->i", jp * w, r)
    return A, B, C, g_t, g_p


def _damped_step(A, B, C, g_t, g_p, lam):
    """LM step of the block-arrow system with Marquardt damping ``lam * diag``, by the Schur complement."""
    eye5 = jnp.eye(A.shape[-1], dtype=A.dtype)
    Ad = A + lam * (A * eye5) + 1e-12 * eye5
    A_inv_g = jnp.linalg.solve(Ad, g_t[..., None])[..., 0]  # (K, 5)
    if C.shape[0] == 0:
        return -A_inv_g, jnp.zeros(0, A.dtype)
    A_inv_B = jnp.linalg.solve(Ad, B)  # (K, 5, S)
    eyeS = jnp.eye(C.shape[0], dtype=C.dtype)
    schur = C + lam * (C * eyeS) + 1e-12 * eyeS - jnp.einsum("kis,kit->st", B, A_inv_B)
    rhs = -g_p + jnp.einsum("kis,ki->s", B, A_inv_g)
    d_phi = jnp.linalg.solve(schur, rhs)
    d_theta = -A_inv_g - jnp.einsum("kis,s->ki", A_inv_B, d_phi)
    return d_theta, d_phi


@functools.partial(jax.jit, static_argnames=("effects", "options"))
def _solve(anchor: _Anchor, observed, weights, robust_w, gbuffer: GBuffer, effects: Effects,
           options: PerImageOptions):
    """One LM solve from the anchor (``theta = 0``) with fixed robust weights: ``theta, phi``, steps, and
    whether it stopped on the tolerance."""
    K = observed.shape[0]
    S = 2 if effects.specular else 0
    dtype = observed.dtype

    def cost_of(theta, phi):
        r = jax.vmap(lambda t, d, e, y, w: _image_residual(t, phi, d, e, y, w, gbuffer, anchor.material,
                                                           effects))(theta, anchor.direction,
                                                                     anchor.intensity, observed, weights)
        return jnp.sum(robust_w * r * r)

    theta0, phi0 = jnp.zeros((K, 5), dtype), jnp.zeros(S, dtype)

    def cond(state):
        _, _, _, _, step, done = state
        return (step < options.max_steps) & ~done

    def body(state):
        theta, phi, lam, cost, step, _ = state
        r, jt, jp = _linearize(theta, phi, anchor, observed, weights, gbuffer, effects)
        A, B, C, g_t, g_p = _normal_equations(r, jt, jp, robust_w)
        d_theta, d_phi = _damped_step(A, B, C, g_t, g_p, lam)
        # a bounded step (0.2 rad of tilt, a factor e of an intensity, ks or n): far starts stay in range
        bound = jnp.asarray(_STEP_BOUND, d_theta.dtype)
        d_theta = jnp.clip(d_theta, -bound, bound)
        d_phi = jnp.clip(d_phi, -1.0, 1.0)
        new_theta, new_phi = theta + d_theta, phi + d_phi
        new_cost = cost_of(new_theta, new_phi)
        better = jnp.isfinite(new_cost) & (new_cost < cost)
        # converged: the step changes the cost by less than rtol (taken or not: float round-off)
        done = jnp.isfinite(new_cost) & (jnp.abs(cost - new_cost) <= options.rtol * cost)
        theta = jnp.where(better, new_theta, theta)
        phi = jnp.where(better, new_phi, phi)
        lam = jnp.where(better, jnp.maximum(lam / 3.0, 1e-9), lam * 4.0)
        return theta, phi, lam, jnp.where(better, new_cost, cost), step + 1, done | (lam > 1e10)

    state = (theta0, phi0, jnp.asarray(1e-3, dtype), cost_of(theta0, phi0), jnp.array(0), jnp.array(False))
    theta, phi, lam, _, steps, done = jax.lax.while_loop(cond, body, state)
    return theta, phi, steps, done & (lam <= 1e10)


@functools.partial(jax.jit, static_argnames=("effects",))
def _assess(anchor: _Anchor, observed, weights, robust_w, gbuffer: GBuffer, effects: Effects):
    """At the anchor: plain chi-square, and the sandwich covariance ``(5 K + S, 5 K + S)``."""
    K = observed.shape[0]
    S = 2 if effects.specular else 0
    dtype = observed.dtype
    r, jt, jp = _linearize(jnp.zeros((K, 5), dtype), jnp.zeros(S, dtype), anchor, observed, weights, gbuffer,
                           effects)
    A, B, C, _, _ = _normal_equations(r, jt, jp, robust_w)
    score_w = (robust_w * r) ** 2  # meat: sum_i (w_i r_i)^2 J_i^T J_i
    Am, Bm, Cm, _, _ = _normal_equations(r, jt, jp, score_w)

    def dense(A, B, C):
        top = jax.scipy.linalg.block_diag(*[A[k] for k in range(K)])
        if S == 0:
            return top
        Bf = B.reshape(5 * K, S)
        return jnp.block([[top, Bf], [Bf.T, C]])

    bread = dense(A, B, C)
    meat = dense(Am, Bm, Cm)
    bread_inv = jnp.linalg.pinv(bread, rtol=1e-10)
    return jnp.sum(r * r), bread_inv @ meat @ bread_inv


@functools.partial(jax.jit, static_argnames=("effects",))
def _anchor_residuals(anchor: _Anchor, observed, weights, gbuffer: GBuffer, effects: Effects):
    """Plain whitened residuals ``(K, P, 3)`` at the anchor."""
    K = observed.shape[0]
    dtype = observed.dtype
    phi = jnp.zeros(2 if effects.specular else 0, dtype)
    return jax.vmap(lambda d, e, y, w: _image_residual(jnp.zeros(5, dtype), phi, d, e, y, w, gbuffer,
                                                       anchor.material, effects))(
        anchor.direction, anchor.intensity, observed, weights)[:K]


def _robust_weights(r, valid, options: PerImageOptions, noise_known: bool):
    """IRLS Huber weights ``(K, P, 3)`` of plain whitened residuals and the scale used (module docstring)."""
    if options.robust is None:
        return valid.astype(r.dtype), 1.0
    if noise_known:
        sigma = 1.0
    else:
        sigma = 1.4826 * float(np.median(np.abs(np.asarray(r)[np.asarray(valid)])))
        sigma = sigma if sigma > 0 else 1.0
    c = options.robust_scale * sigma
    a = jnp.abs(r)
    w = jnp.where(a <= c, 1.0, c / jnp.maximum(a, 1e-30))
    return w * valid, sigma


def initial_lights(normals: np.ndarray, observed: np.ndarray, valid: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form Lambertian start per image: least squares ``y_c = n . b_c`` on the image's lit pixels
    (brighter than its median usable pixel); direction ``normalize(sum_c b_c)``, intensity ``|b_c|``.

    Args: normals ``(P, 3)``, observed ``(K, P, 3)`` linear, valid ``(K, P)`` bool. Returns ``(K, 3)`` twice.
    """
    directions, intensities = [], []
    for y, ok in zip(observed, valid, strict=True):
        gray = y.mean(axis=1)
        lit = ok & (gray > np.median(gray[ok]))
        if lit.sum() < 3:
            lit = ok
        b = np.linalg.lstsq(normals[lit], y[lit], rcond=None)[0]  # (3, 3): column c is b_c
        total = b.sum(axis=1)
        directions.append(total / max(np.linalg.norm(total), 1e-12))
        intensities.append(np.maximum(np.linalg.norm(b, axis=0), 1e-6))
    return np.array(directions), np.array(intensities)


def fit_per_image_lights(gbuffer: GBuffer, observed, weights, material: Material, effects: Effects, *,
                         options: PerImageOptions = PerImageOptions(), noise_known: bool = False,
                         initial: tuple[np.ndarray, np.ndarray] | None = None) -> PerImageResult:
    """Fit one directional light per image and the shared specular material (module docstring).

    Args:
        gbuffer: compacted ``(P,)`` G-buffer shared by the images (one camera, one geometry).
        observed: ``(K, P, 3)`` linear sensor values (exposure folded in).
        weights: ``(K, P, 3)`` inverse noise standard deviations (1 without a noise model), 0 for pixels
            left out (saturated, masked, padding).
        material: ``kd`` held (gauge); ``ks`` and ``shininess`` the initial specular when
            ``effects.specular``.
        effects: one directional light; ``specular`` and ``specular_model`` say which lobe is fitted.
        noise_known: the weights whiten by a calibrated noise model (robust scale 1 then).
        initial: optional ``(directions (K, 3), intensities (K, 3))``; default `initial_lights`.
    """
    start = time.perf_counter()
    if effects.light_kinds != ("directional",) or effects.ambient or effects.shading != "pixel":
        raise InvalidSceneError("per-image fit: effects must trace one directional light, no ambient, "
                                f"per-pixel shading; got {effects}")
    observed = jnp.asarray(observed)
    weights = jnp.asarray(weights, observed.dtype)
    pixels = gbuffer.mask.shape[0]
    if observed.ndim != 3 or observed.shape[1:] != (pixels, 3) or weights.shape != observed.shape:
        raise InvalidSceneError(f"per-image fit: observed and weights must be (K, {pixels}, 3), "
                                f"got {observed.shape} and {weights.shape}")
    valid = (weights > 0) & gbuffer.mask[None, :, None]
    if initial is None:
        initial = initial_lights(np.asarray(gbuffer.surface.normal), np.asarray(observed),
                                 np.asarray(valid.all(axis=-1)))
    dtype = observed.dtype
    anchor = _Anchor(jnp.asarray(initial[0], dtype), jnp.asarray(initial[1], dtype),
                     jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), material))
    robust_w = valid.astype(dtype)
    steps, converged, sigma = 0, True, 1.0
    rounds = options.irls_rounds if options.robust is not None else 1
    for round_ in range(rounds + (1 if options.robust is not None else 0)):
        if round_ > 0 or options.robust is None:
            r = _anchor_residuals(anchor, observed, weights, gbuffer, effects)
            robust_w, sigma = _robust_weights(r, valid, options, noise_known)
        if round_ == rounds:
            break
        theta, phi, taken, done = _solve(anchor, observed, weights, robust_w, gbuffer, effects, options)
        steps += int(taken)
        converged &= bool(done)
        directions, intensities, mat = jax.vmap(
            functools.partial(_unpack, phi=phi, material=anchor.material, specular=effects.specular))(
            theta, anchor_dir=anchor.direction, anchor_int=anchor.intensity)
        anchor = _Anchor(directions, intensities, jax.tree_util.tree_map(lambda x: x[0], mat))
    chi2, covariance = _assess(anchor, observed, weights, robust_w, gbuffer, effects)
    covariance = np.asarray(covariance, np.float64)
    K = observed.shape[0]
    local = np.diagonal(covariance)[:5 * K].reshape(K, 5)
    intensities = np.asarray(anchor.intensity, np.float64)
    material_out = anchor.material
    base = np.asarray(material.ks, np.float64)
    ks_scale = float(np.asarray(material_out.ks)[np.argmax(base)] / base.max()) if base.max() > 0 else 0.0
    shininess = float(material_out.shininess)
    if effects.specular:
        ks_scale_std = ks_scale * float(np.sqrt(max(covariance[5 * K, 5 * K], 0.0)))
        shininess_std = shininess * float(np.sqrt(max(covariance[5 * K + 1, 5 * K + 1], 0.0)))
    else:
        ks_scale_std = shininess_std = float("nan")
    held = ("material.kd: held at its given value (gauge: per color channel only albedo x intensity is "
            "identifiable; the fitted intensities carry one unknown global scale per channel)",)
    if not effects.specular:
        held += ("material.ks, shininess: no specular term traced",)
    return PerImageResult(
        directions=np.asarray(anchor.direction, np.float64), intensities=intensities,
        direction_std_deg=np.degrees(np.sqrt(np.maximum(local[:, 0] + local[:, 1], 0.0))),
        intensity_std=intensities * np.sqrt(np.maximum(local[:, 2:5], 0.0)), material=material_out,
        ks_scale=ks_scale, ks_scale_std=ks_scale_std, shininess=shininess, shininess_std=shininess_std,
        covariance=covariance, chi2=float(chi2), ndata=int(np.count_nonzero(np.asarray(valid))),
        sigma=float(sigma), steps=steps, converged=converged, time_s=time.perf_counter() - start, held=held)


def capture_per_image_inputs(capture, *, pixel_stride: int = 1, edge_band: int = 1):
    """The shared compacted G-buffer ``(P,)``, observed ``(K, P, 3)`` linear values over the exposure, and
    weights ``(K, P, 3)`` of a one-camera capture (a normal map, or a mesh seen by one camera), with every
    ``pixel_stride``-th foreground pixel (raster order) kept and the silhouette band of ``edge_band`` pixels
    left out. Saturated and masked-out pixels get weight 0. Returns ``(gbuffer, observed, weights,
    noise_known)``."""
    from lightfit.fitting import capture_noise
    from lightfit.raster import silhouette_band

    if pixel_stride < 1:
        raise InvalidSceneError(f"per-image fit: pixel_stride must be >= 1, got {pixel_stride}")
    first = capture.views[0].camera
    if not all(view.camera.same_as(first, atol=1e-6) for view in capture.views):
        raise InvalidSceneError("per-image fit: every image must be taken by one camera (one G-buffer)")
    full = capture.gbuffer(capture.views[0])
    usable = np.array(full.mask, bool)
    usable &= ~silhouette_band(usable, edge_band)
    index = np.flatnonzero(usable)[::pixel_stride]
    gbuffer, _ = full.compact(index)
    noise = capture_noise(capture)
    observed, weights = [], []
    for view in capture.views:
        linear = capture.linear_pixels(view).reshape(-1, 3)[index].astype(np.float64)
        ok = view.usable.reshape(-1)[index]
        w = np.ones_like(linear) if noise is None else 1.0 / np.sqrt(noise.linear_variance_np(linear))
        observed.append(linear / float(capture.sensor.exposure))
        weights.append(np.where(ok[:, None], w * float(capture.sensor.exposure), 0.0))
    dtype = gbuffer.surface.position.dtype
    return gbuffer, jnp.asarray(np.stack(observed), dtype), jnp.asarray(np.stack(weights), dtype), \
        noise is not None


def fit_capture_per_image(capture, *, options: PerImageOptions = PerImageOptions(), pixel_stride: int = 1,
                          edge_band: int = 1) -> PerImageResult:
    """`fit_per_image_lights` of a capture with ``rig.per_image`` (one directional light per image), its
    material's ``kd`` held, ``ks`` / ``shininess`` fitted when the capture fits them (``fit.ks``) or has
    ``ks > 0``, with its ``specular_model``."""
    if capture.rig_kinds != ("directional",):
        raise InvalidSceneError(f"per-image fit: the rig must be one directional light per image, got "
                                f"{capture.rig_kinds}")
    gbuffer, observed, weights, noise_known = capture_per_image_inputs(capture, pixel_stride=pixel_stride,
                                                                      edge_band=edge_band)
    specular = bool(capture.fit_ks or np.any(np.asarray(capture.material.ks) > 0))
    material = capture.material
    if specular and not np.any(np.asarray(material.ks) > 0):
        material = Material(ka=material.ka, kd=material.kd, ks=0.1, shininess=material.shininess)
    effects = Effects(light_kinds=("directional",), ambient=False, specular=specular,
                      specular_model=capture.specular_model, shading="pixel", albedo="constant")
    return fit_per_image_lights(gbuffer, observed, weights, material, effects, options=options,
                                noise_known=noise_known)
