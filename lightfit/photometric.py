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
images. The image is linear in its intensity, so the three intensity columns of the Jacobian are analytic;
only the two tilts and the ``S`` material parameters are forward-mode tangents through the shader. The blocks
are one batched matrix product per image of the ``sqrt(W)``-scaled stacked Jacobian.

**One program.** Every IRLS round and the final assessment run in one ``while_loop`` of one compiled
program (`_program`): an iteration linearizes at the current point, takes a damped step and evaluates the
cost there; when a round's solve stops, a ``cond`` re-anchors the parameterization at its solution and
recomputes the robust weights from its residuals; one last pass at the solution keeps the normal-equation
blocks for the covariance. The shader is traced twice (its linearization and one residual evaluation), and
the program compiles once per shape.

**Robust loss (IRLS).** The residuals are the photos' whitened differences (``weights`` as in
`lightfit.problem.Problem`; 1 without a noise model). With ``robust="huber"`` the fit is the Huber
M-estimate, solved by iteratively re-weighted least squares: the first round is plain least squares; after
each round the residual scale ``sigma`` is 1.4826 x the median absolute residual, **per image and color
channel** without a noise model (``robust_scope="image"``; 1 when the noise is known), residuals beyond
``robust_scale * sigma`` are down-weighted by ``robust_scale * sigma / |r|``, and each image and channel is
whitened by its own ``sigma`` (an unknown noise level per photo: a dim photo's residuals then count as much
as a bright one's in the shared material, and one pooled scale does not make the Huber transition depend on
the photo's brightness). The rounds before the last are solved to ``reweight_rtol`` (their solutions only
set the next weights), the last to ``rtol``. That is what makes attached-shadow terminators, unmodelled gloss
and inter-reflections outliers rather than bias; nothing here is tuned to one object.

**Per-pixel albedo** (``PerImageOptions(albedo="per_pixel")``, ``lightfit fit --albedo per-pixel``): a
textured object's diffuse albedo is a multiplier ``rho_pc = exp(alpha_pc)`` per pixel and channel on the
G-buffer's, shared by the images, fitted with the lights: ``3 P`` more parameters, each touching one pixel's
residuals in every image, so the normal equations gain a diagonal block; every LM step eliminates it (its
Schur complement is a dense ``(5 K + S)`` system: the albedo couples all images) and back-substitutes the
albedo. A pixel lit (``N.L > 0.1``) in fewer than ``min_lit_images`` usable images is left out
(`albedo_support`): its albedo would absorb what it tells about the lights. Gauge: only albedo x intensity
is identifiable; after each IRLS round the albedo's geometric mean is moved into the intensities (and
``ks``), per channel without a specular lobe, over the channels with one (the lobe, not multiplied by the
albedo, fixes the channels' ratio). The covariance is the lights' and material's block of the full sandwich
with the albedo a nuisance. On a uniform object this costs precision and, where the model misfits (the
DiLiGenT ball), accuracy: the per-pixel freedom absorbs shading errors that pin the directions with a
uniform albedo (`benchmarks/results/real_diligent_cpu.md`); it is for textured objects.

**Statistics.** ``chi2`` is the sum of the plain whitened squared residuals (no robust weights). The
covariance is the sandwich estimate ``H^-1 M H^-1`` with ``H = J^T W J`` (``W`` the robust weights) and
``M = sum_i w_i^2 r_i^2 J_i^T J_i`` (the scores' outer products, heteroscedasticity-consistent), which is
``sigma^2 (J^T J)^-1`` for Gaussian noise without outliers.
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lightfit.compiler import jit
from lightfit.effects import Effects
from lightfit.numerics import safe_normalize
from lightfit.raster import GBuffer
from lightfit.scene import DirectionalLight, InvalidSceneError, Material
from lightfit.shading import shade_light

ROBUST_LOSSES = (None, "huber")
ALBEDO_MODELS = ("uniform", "per_pixel")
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
        rtol: a solve stops when a step changes the cost by less than this fraction.
        reweight_rtol: the same for the IRLS rounds before the last (their solutions only set the next
            round's weights; the last round is solved to ``rtol``).
        robust_scope: without a noise model, ``"image"`` (default) estimates the residual scale per image and
            color channel (it both sets the Huber transition and whitens that image's channel), ``"all"``
            one scale for every residual. (With a noise model the residuals are already whitened: scale 1.)
        albedo: ``"uniform"`` (default: the G-buffer's albedo times ``kd``) or ``"per_pixel"``: a diffuse
            albedo multiplier per pixel and channel, shared by the images and fitted with the lights
            (module docstring, **Per-pixel albedo**), at the pixels lit in at least ``min_lit_images``
            usable images (`albedo_support`; the other pixels are left out of that fit).
    """

    robust: str | None = "huber"
    robust_scale: float = 3.0  # as the engine's `lightfit.options.FitOptions.robust_scale`
    irls_rounds: int = 3
    max_steps: int = 100
    rtol: float = 1e-5
    reweight_rtol: float = 1e-3
    robust_scope: str = "image"
    albedo: str = "uniform"
    min_lit_images: int = 4

    def __post_init__(self):
        if self.robust not in ROBUST_LOSSES:
            raise InvalidSceneError(f"per-image fit: robust must be one of {ROBUST_LOSSES}, "
                                    f"got {self.robust!r}")
        if self.robust_scope not in ("image", "all"):
            raise InvalidSceneError(f"per-image fit: robust_scope must be 'image' or 'all', got "
                                    f"{self.robust_scope!r}")
        if self.irls_rounds < 1 or self.max_steps < 1 or not self.robust_scale > 0:
            raise InvalidSceneError("per-image fit: irls_rounds, max_steps >= 1 and robust_scale > 0 needed")
        if self.albedo not in ALBEDO_MODELS:
            raise InvalidSceneError(f"per-image fit: albedo must be one of {ALBEDO_MODELS}, "
                                    f"got {self.albedo!r}")
        if self.min_lit_images < 2:
            raise InvalidSceneError("per-image fit: min_lit_images >= 2 needed")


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
            residual scale of the last round (the median over images and channels with a per-image scale).
        steps: LM steps over every round; converged: every solve stopped on its tolerance; time_s: wall time.
        held: what is held, in words.
        noise_known: the weights whiten by a calibrated noise model; robust: the loss (``None``, ``"huber"``);
        specular: a specular lobe was fitted; history: the robust cost after each LM step, every round.
        albedo: with ``albedo="per_pixel"``, the ``(P, 3)`` diffuse albedo multiplier of each pixel
            (geometric mean 1 over the pixels it is fitted at; ``nan`` at pixels left out); else ``None``.
            albedo_parameters: how many it fitted (3 per fitted pixel; they count against the degrees of
            freedom).
            albedo_image: from a capture (`fit_capture_per_image`), the same multiplier in the images'
            ``(H, W, 3)`` layout, ``nan`` at pixels not fitted.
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
    noise_known: bool = False
    robust: str | None = None
    specular: bool = False
    history: np.ndarray | None = None
    albedo: np.ndarray | None = None
    albedo_parameters: int = 0
    albedo_image: np.ndarray | None = None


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


def _moved(angles, phi, anchor_dir, material: Material, specular: bool):
    """The direction tilted by ``angles`` (2,) from ``anchor_dir`` and the material with the log-scales
    ``phi`` (S,) applied to ``ks`` and ``n``."""
    u, v = _tangent_basis(anchor_dir)
    direction = safe_normalize(anchor_dir + angles[0] * u + angles[1] * v)
    if specular:
        material = Material(ka=material.ka, kd=material.kd, ks=material.ks * jnp.exp(phi[0]),
                            shininess=material.shininess * jnp.exp(phi[1]))
    return direction, material


def _unit_shading(angles, phi, anchor_dir, material, gbuffer, effects):
    """Radiance ``(P, 3)`` of one image's light at unit intensity (the model is linear in the intensity)."""
    direction, mat = _moved(angles, phi, anchor_dir, material, effects.specular)
    return shade_light(gbuffer, DirectionalLight(direction, 1.0), mat, effects)


def _image_residual(theta, phi, anchor_dir, anchor_int, observed, weights, gbuffer, material, effects):
    """Plain whitened residuals ``(P, 3)`` of one image."""
    intensity = anchor_int * jnp.exp(theta[2:5])
    shading = _unit_shading(theta[:2], phi, anchor_dir, material, gbuffer, effects)
    return weights * (intensity * shading - observed)


def _all_residuals(theta, phi, anchor: _Anchor, observed, weights, gbuffer, effects):
    """Plain whitened residuals ``(K, P, 3)``."""
    return jax.vmap(lambda t, d, e, y, w: _image_residual(t, phi, d, e, y, w, gbuffer, anchor.material,
                                                          effects))(theta, anchor.direction, anchor.intensity,
                                                                    observed, weights)


def _linearize(theta, phi, anchor: _Anchor, observed, weights, gbuffer, effects, diffuse: bool = False):
    """Residuals ``(K, P, 3)`` and Jacobians ``(K, P, 3, 5)``, ``(K, P, 3, S)`` at ``theta, phi``; with
    ``diffuse``, also the whitened diffuse part of the model ``(K, P, 3)`` (the Jacobian column of a pixel's
    log albedo), else ``None``.

    The intensity columns are analytic (the image is ``E_c * S_c``: ``d r_c / d log E_c = w E_c S_c``);
    only the two tilts and the ``S`` material log-scales are forward-mode tangents through the shader (``2 +
    S`` of them instead of ``5 + S``)."""
    matte = Material(ka=anchor.material.ka, kd=anchor.material.kd, ks=jnp.zeros_like(anchor.material.ks),
                     shininess=anchor.material.shininess)

    def one(t, d, e, y, w):
        shading, tangent = jax.linearize(
            lambda a, p: _unit_shading(a, p, d, anchor.material, gbuffer, effects), t[:2], phi)
        basis = jnp.eye(2 + phi.shape[0], dtype=shading.dtype)
        tangents = jax.vmap(tangent, out_axes=-1)(basis[:, :2], basis[:, 2:])  # (P, 3, 2 + S)
        scale = w * e * jnp.exp(t[2:5])  # (P, 3)
        model = scale * shading
        eye3 = jnp.eye(3, dtype=shading.dtype)
        jt = jnp.concatenate([scale[..., None] * tangents[..., :2], model[..., None] * eye3], axis=-1)
        matte_model = scale * _unit_shading(t[:2], phi, d, matte, gbuffer, effects) if diffuse else None
        return model - w * y, jt, scale[..., None] * tangents[..., 2:], matte_model

    return jax.vmap(one)(theta, anchor.direction, anchor.intensity, observed, weights)


def _albedo_blocks(r, jt, jp, diffuse_model, weight, support):
    """The per-pixel log-albedo's part of the weighted normal equations (module docstring, **Per-pixel
    albedo**), for the weights ``weight (K, P, 3)``: ``d (G,)`` its diagonal block, ``U (G, 5 K + S)`` its
    coupling to the lights and material (columns as `_block_dense`), ``g (G,)`` its gradient, one row per
    pixel and channel ``G = 3 P``; rows off the ``support (P,)`` are zero (``d`` 1: held)."""
    K, P = r.shape[0], r.shape[1]
    on = support[None, :, None].astype(r.dtype)
    wa = weight * diffuse_model * on  # (K, P, 3)
    d = jnp.sum(wa * diffuse_model, axis=0).reshape(-1)
    g = jnp.sum(wa * r, axis=0).reshape(-1)
    u_lights = jnp.moveaxis(wa[..., None] * jt, 0, 2).reshape(3 * P, 5 * K)  # (P, 3, K, 5) -> (G, 5K)
    u_material = jnp.sum(wa[..., None] * jp, axis=0).reshape(3 * P, jp.shape[-1])
    held = jnp.repeat(~support, 3)
    return jnp.where(held, 1.0, d), jnp.concatenate([u_lights, u_material], axis=1), g


def _damped_step_with_albedo(A, B, C, g_t, g_p, lam, d, U, g_a):
    """LM step of the lights, material and per-pixel log-albedo: the albedo's diagonal block eliminated
    (Schur complement, dense ``(5 K + S)`` system: the albedo couples every image); Marquardt damping."""
    K = A.shape[0]
    H = _block_dense(A, B, C)
    n = H.shape[0]
    eye = jnp.eye(n, dtype=H.dtype)
    Hd = H + lam * (H * eye) + 1e-12 * eye
    dd = d * (1.0 + lam) + 1e-30
    scaled = U / dd[:, None]
    schur = Hd - U.T @ scaled
    g = jnp.concatenate([g_t.reshape(-1), g_p])
    step = jnp.linalg.solve(schur, -(g - scaled.T @ g_a))
    d_alpha = -(g_a + U @ step) / dd
    return step[:5 * K].reshape(K, 5), step[5 * K:], d_alpha


def _normal_equations(r, jt, jp, robust_w):
    """Blocks of ``J^T W J`` and ``J^T W r``: ``A (K, 5, 5)``, ``B (K, 5, S)``, ``C (S, S)``, ``g_t (K, 5)``,
    ``g_p (S,)``.

    As one batched matrix product per image of the ``sqrt(W)``-scaled stacked Jacobian ``(K, 3 P, 5 + S)``:
    on the CPU ~8x faster than three-operand einsums over ``(p, c)``."""
    K = r.shape[0]
    n = jt.shape[-1] + jp.shape[-1]
    root_w = jnp.sqrt(robust_w).reshape(K, -1, 1)
    scaled = jnp.concatenate([jt, jp], axis=-1).reshape(K, -1, n) * root_w
    scaled_t = jnp.swapaxes(scaled, 1, 2)
    full = scaled_t @ scaled  # (K, 5 + S, 5 + S)
    g = (scaled_t @ (root_w * r.reshape(K, -1, 1)))[..., 0]
    return full[:, :5, :5], full[:, :5, 5:], full[:, 5:, 5:].sum(axis=0), g[:, :5], g[:, 5:].sum(axis=0)


def _damped_step(A, B, C, g_t, g_p, lam):
    """LM step of the block-arrow system with Marquardt damping ``lam * diag``, by the Schur complement."""
    eye5 = jnp.eye(A.shape[-1], dtype=A.dtype)
    Ad = A + lam * (A * eye5) + 1e-12 * eye5
    solved = jnp.linalg.solve(Ad, jnp.concatenate([g_t[..., None], B], axis=-1))  # one batched solve
    A_inv_g, A_inv_B = solved[..., 0], solved[..., 1:]  # (K, 5), (K, 5, S)
    if C.shape[0] == 0:
        return -A_inv_g, jnp.zeros(0, A.dtype)
    eyeS = jnp.eye(C.shape[0], dtype=C.dtype)
    schur = C + lam * (C * eyeS) + 1e-12 * eyeS - jnp.einsum("kis,kit->st", B, A_inv_B)
    rhs = -g_p + jnp.einsum("kis,ki->s", B, A_inv_g)
    d_phi = jnp.linalg.solve(schur, rhs)
    d_theta = -A_inv_g - jnp.einsum("kis,s->ki", A_inv_B, d_phi)
    return d_theta, d_phi


def _advanced(anchor: _Anchor, theta, phi, effects: Effects) -> _Anchor:
    """The anchor moved to ``theta, phi`` (the next solve starts there at ``theta = 0``)."""
    directions, materials = jax.vmap(lambda t, d: _moved(t[:2], phi, d, anchor.material, effects.specular))(
        theta, anchor.direction)
    return _Anchor(directions, anchor.intensity * jnp.exp(theta[:, 2:5]),
                   jax.tree_util.tree_map(lambda x: x[0], materials))


class _State(eqx.Module):
    """The carry of `_program`'s one loop (module docstring, **One program**)."""

    anchor: _Anchor
    theta: jnp.ndarray  # (K, 5) tilts and log intensities from the anchor
    phi: jnp.ndarray  # (S,) log ks scale, log n from the anchor's material
    lam: jnp.ndarray  # LM damping
    round: jnp.ndarray  # IRLS round; == rounds: the assessment pass
    step: jnp.ndarray  # LM step within the round
    steps: jnp.ndarray  # LM steps over every round
    converged: jnp.ndarray  # every finished round stopped on its tolerance
    robust_w: jnp.ndarray  # (K, P, 3) IRLS weights of this round
    sigma: jnp.ndarray  # robust residual scale (median over images and channels)
    r: jnp.ndarray  # (K, P, 3) plain residuals at the current point (after the last iteration)
    bread: tuple  # blocks A, B, C of J^T W J at the current point
    meat: tuple  # blocks of sum (w_i r_i)^2 J_i^T J_i
    history: jnp.ndarray  # (rounds, max_steps + 1) robust cost per step, NaN where unused
    alpha: jnp.ndarray  # (P, 3) log albedo multiplier per pixel and channel ((0, 3) with a uniform albedo)
    albedo_bread: tuple  # `_albedo_blocks` of J^T W J at the current point (empty with a uniform albedo)
    albedo_meat: tuple  # the same of sum (w_i r_i)^2 J_i^T J_i


def _robust_weights(r, valid, options: PerImageOptions, noise_known: bool):
    """IRLS weights ``(K, P, 3)`` of plain whitened residuals ``r`` and the median residual scale (module
    docstring, **Robust loss**); jit-able."""
    valid_f = valid.astype(r.dtype)
    if options.robust is None:
        return valid_f, jnp.asarray(1.0, r.dtype)
    a = jnp.abs(r)
    if noise_known:
        sigma = jnp.ones((1, 1, 1), r.dtype)
    elif options.robust_scope == "image":
        sigma = 1.4826 * jnp.nanmedian(jnp.where(valid, a, jnp.nan), axis=1, keepdims=True)  # (K, 1, 3)
    else:
        sigma = 1.4826 * jnp.nanmedian(jnp.where(valid, a, jnp.nan)).reshape(1, 1, 1)
    sigma = jnp.where(sigma > 0, sigma, 1.0)
    c = options.robust_scale * sigma
    huber = jnp.where(a <= c, 1.0, c / jnp.maximum(a, 1e-30)) * valid_f
    typical = jnp.median(sigma)
    # without a noise model each image and channel is whitened by its own scale (relative to the median, so
    # the cost keeps its units): a dim image's residuals count as much as a bright one's
    return huber * (typical / sigma) ** 2, typical


def _block_dense(A, B, C):
    """The dense ``(5 K + S)`` square matrix of block-arrow blocks ``A (K, 5, 5)``, ``B (K, 5, S)``, ``C``."""
    K, n = A.shape[0], A.shape[1]
    top = jnp.einsum("kij,kl->kilj", A, jnp.eye(K, dtype=A.dtype)).reshape(n * K, n * K)
    if C.shape[0] == 0:
        return top
    Bf = B.reshape(n * K, C.shape[0])
    return jnp.block([[top, Bf], [Bf.T, C]])


@jit(static_argnames=("effects", "options", "noise_known"))
def _program(anchor: _Anchor, observed, weights, valid, gbuffer: GBuffer, effects: Effects,
             options: PerImageOptions, noise_known: bool):
    """The whole fit as one compiled program with one loop (module docstring, **One program**): every IRLS
    round's LM solve, then one assessment pass at the solution. Returns ``(anchor, chi2, covariance (5 K + S,
    5 K + S), sigma, steps, converged, history (rounds, max_steps + 1), albedo (P, 3) or (0, 3), support
    (P,))``: with ``options.albedo == "per_pixel"`` the per-pixel albedo multiplier and the pixels it is
    fitted at."""
    K, P = observed.shape[0], observed.shape[1]
    S = 2 if effects.specular else 0
    dtype = observed.dtype
    rounds = options.irls_rounds if options.robust is not None else 1
    bound = jnp.asarray(_STEP_BOUND, dtype)
    per_pixel = options.albedo == "per_pixel"
    base_albedo = gbuffer.surface.albedo
    # per-pixel albedo: fitted at every pixel with a usable value (`albedo_support`: the others are left out)
    support = jnp.any(valid, axis=(0, 2)) if per_pixel else jnp.zeros(P, bool)

    def with_albedo(alpha):
        if not per_pixel:
            return gbuffer
        return eqx.tree_at(lambda g: g.surface.albedo, gbuffer, base_albedo * jnp.exp(alpha))

    def body(s: _State) -> _State:
        # the Jacobian at the current point; in the assessment pass (round == rounds) only its blocks count
        current = with_albedo(s.alpha)
        r, jt, jp, diffuse = _linearize(s.theta, s.phi, s.anchor, observed, weights, current, effects,
                                        diffuse=per_pixel)
        bread = _normal_equations(r, jt, jp, s.robust_w)
        meat = _normal_equations(r, jt, jp, (s.robust_w * r) ** 2)
        cost = jnp.sum(s.robust_w * r * r)
        A, B, C, g_t, g_p = bread
        if per_pixel:
            albedo_bread = _albedo_blocks(r, jt, jp, diffuse, s.robust_w, support)
            albedo_meat = _albedo_blocks(r, jt, jp, diffuse, (s.robust_w * r) ** 2, support)
            d_theta, d_phi, d_alpha = _damped_step_with_albedo(A, B, C, g_t, g_p, s.lam, *albedo_bread)
            new_alpha = s.alpha + jnp.clip(d_alpha.reshape(P, 3), -1.0, 1.0)
        else:
            albedo_bread, albedo_meat = s.albedo_bread, s.albedo_meat
            d_theta, d_phi = _damped_step(A, B, C, g_t, g_p, s.lam)
            new_alpha = s.alpha
        # a bounded step (0.2 rad of tilt, a factor e of an intensity, ks, n or an albedo): far starts stay
        # in range
        new_theta = s.theta + jnp.clip(d_theta, -bound, bound)
        new_phi = s.phi + jnp.clip(d_phi, -1.0, 1.0)
        new_r = _all_residuals(new_theta, new_phi, s.anchor, observed, weights, with_albedo(new_alpha),
                               effects)
        new_cost = jnp.sum(s.robust_w * new_r * new_r)
        solving = s.round < rounds
        better = solving & jnp.isfinite(new_cost) & (new_cost < cost)
        # converged: the step changes the cost by less than rtol (taken or not: float round-off)
        # (the rounds before the last only set the next round's weights: solved to reweight_rtol)
        rtol = jnp.where(s.round == rounds - 1, options.rtol, max(options.rtol, options.reweight_rtol))
        tolerance = jnp.isfinite(new_cost) & (jnp.abs(cost - new_cost) <= rtol * cost)
        lam = jnp.where(better, jnp.maximum(s.lam / 3.0, 1e-9), s.lam * 4.0)
        step = s.step + 1
        row = jnp.minimum(s.round, rounds - 1)
        history = s.history.at[row, s.step].set(jnp.where(solving, cost, s.history[row, s.step]))
        history = history.at[row, step].set(jnp.where(solving, jnp.where(better, new_cost, cost),
                                                      history[row, step]))
        moved = _State(anchor=s.anchor, theta=jnp.where(better, new_theta, s.theta),
                       phi=jnp.where(better, new_phi, s.phi), lam=lam, round=s.round, step=step,
                       steps=s.steps + solving.astype(s.steps.dtype), converged=s.converged,
                       robust_w=s.robust_w, sigma=s.sigma, r=jnp.where(better, new_r, r), bread=bread,
                       meat=meat, history=history, alpha=jnp.where(better, new_alpha, s.alpha),
                       albedo_bread=albedo_bread, albedo_meat=albedo_meat)
        finished = solving & (tolerance | (step >= options.max_steps) | (lam > 1e10))

        def next_round(m: _State) -> _State:
            # re-anchor at the solution (theta = 0 there) and re-weight from its residuals
            robust_w, sigma = _robust_weights(m.r, valid, options, noise_known)
            anchor, alpha = _advanced(m.anchor, m.theta, m.phi, effects), m.alpha
            if per_pixel:
                anchor, alpha = _albedo_gauge(anchor, alpha, support, effects)
            return dataclasses.replace(
                m, anchor=anchor, theta=jnp.zeros_like(m.theta), alpha=alpha,
                phi=jnp.zeros_like(m.phi), lam=jnp.asarray(1e-3, dtype), round=m.round + 1,
                step=jnp.zeros_like(m.step), converged=m.converged & tolerance & (lam <= 1e10),
                robust_w=robust_w, sigma=sigma)

        after = jax.lax.cond(finished, next_round, lambda m: m, moved)
        # the assessment pass ends the loop (round past the last)
        return dataclasses.replace(after, round=jnp.where(solving, after.round, rounds + 1))

    K5 = (K, 5)
    zero_blocks = (jnp.zeros((K, 5, 5), dtype), jnp.zeros((K, 5, S), dtype), jnp.zeros((S, S), dtype),
                   jnp.zeros(K5, dtype), jnp.zeros(S, dtype))
    G = 3 * P if per_pixel else 0
    zero_albedo = (jnp.ones(G, dtype), jnp.zeros((G, 5 * K + S), dtype), jnp.zeros(G, dtype))
    state = _State(anchor=anchor, theta=jnp.zeros(K5, dtype), phi=jnp.zeros(S, dtype),
                   lam=jnp.asarray(1e-3, dtype), round=jnp.array(0), step=jnp.array(0), steps=jnp.array(0),
                   converged=jnp.array(True), robust_w=valid.astype(dtype), sigma=jnp.asarray(1.0, dtype),
                   r=jnp.zeros_like(observed), bread=zero_blocks, meat=zero_blocks,
                   history=jnp.full((rounds, options.max_steps + 1), jnp.nan, dtype),
                   alpha=jnp.zeros((P if per_pixel else 0, 3), dtype), albedo_bread=zero_albedo,
                   albedo_meat=zero_albedo)
    s = jax.lax.while_loop(lambda s: s.round <= rounds, body, state)
    A, B, C, _, _ = s.bread
    Am, Bm, Cm, _, _ = s.meat
    bread, meat = _block_dense(A, B, C), _block_dense(Am, Bm, Cm)
    if per_pixel:
        # the lights' and material's block of the sandwich H^-1 M H^-1 with the albedo a nuisance:
        # H^-1's rows for them are S^-1 [I, -U^T D^-1] (S the Schur complement of the albedo's block D)
        d, U, _ = s.albedo_bread
        dm, Um, _ = s.albedo_meat
        held = jnp.repeat(~support, 3)
        dm = jnp.where(held, 0.0, dm)
        V = U / d[:, None]  # D^-1 U
        bread = bread - U.T @ V
        meat = meat - Um.T @ V - V.T @ Um + V.T @ (dm[:, None] * V)
    bread_inv = jnp.linalg.pinv(bread, rtol=1e-10)
    covariance = bread_inv @ meat @ bread_inv
    chi2 = jnp.sum(jnp.where(valid, s.r * s.r, 0.0))
    albedo = jnp.exp(s.alpha)
    return s.anchor, chi2, covariance, s.sigma, s.steps, s.converged, s.history, albedo, support


# A pixel counts as lit in an image (for the per-pixel albedo's support) where N.L exceeds this.
_LIT_COSINE = 0.1


def albedo_support(normals: np.ndarray, directions: np.ndarray, usable: np.ndarray,
                   min_lit: int) -> np.ndarray:
    """The pixels ``(P,)`` whose albedo the photos determine: lit (``N.L`` above `_LIT_COSINE`) in at least
    ``min_lit`` images where they are usable. ``normals (P, 3)``, ``directions (K, 3)`` (the lights' starts),
    ``usable (K, P)``. A pixel lit in fewer images would spend as many parameters as it has useful
    residuals and tell nothing about the lights: the per-pixel fit leaves it out."""
    lit = usable & (np.asarray(directions) @ np.asarray(normals).T > _LIT_COSINE)
    return lit.sum(axis=0) >= min_lit


def _albedo_gauge(anchor: _Anchor, alpha, support, effects: Effects):
    """The per-pixel log albedo ``alpha (P, 3)`` with its mean over ``support`` moved into the intensities
    (module docstring, **Per-pixel albedo**: the gauge), the model unchanged: with a specular lobe one mean
    over the channels (the lobe's color is ``ks``'s, so ``E`` scales it too: ``ks`` takes the inverse),
    else one per channel."""
    on = support[:, None].astype(alpha.dtype)
    count = jnp.maximum(jnp.sum(on), 1.0)
    mean = jnp.sum(alpha * on, axis=0) / count  # (3,)
    if effects.specular:
        mean = jnp.full(3, jnp.mean(mean), alpha.dtype)
    material = anchor.material
    if effects.specular:
        material = Material(ka=material.ka, kd=material.kd, ks=material.ks * jnp.exp(-mean[0]),
                            shininess=material.shininess)
    return (_Anchor(anchor.direction, anchor.intensity * jnp.exp(mean), material),
            jnp.where(support[:, None], alpha - mean, 0.0))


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
    if options.albedo == "per_pixel":
        supported = albedo_support(np.asarray(gbuffer.surface.normal), initial[0],
                                   np.asarray(valid.all(axis=-1)), options.min_lit_images)
        valid = valid & jnp.asarray(supported)[None, :, None]
        weights = jnp.where(valid, weights, 0.0)
    anchor = _Anchor(jnp.asarray(initial[0], dtype), jnp.asarray(initial[1], dtype),
                     jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), material))
    anchor, chi2, covariance, sigma, steps, converged, history, albedo, support = _program(
        anchor, observed, weights, valid, gbuffer, effects, options, bool(noise_known))
    albedo = np.where(np.asarray(support)[:, None], np.asarray(albedo, np.float64), np.nan) \
        if options.albedo == "per_pixel" else None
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
    if albedo is not None:
        fitted = int(np.count_nonzero(np.asarray(support)))
        gauge = "over the channels together (the specular lobe fixes their ratio)" if effects.specular \
            else "per channel"
        held = (f"albedo: a diffuse multiplier per pixel and channel, fitted with the lights at the {fitted} "
                f"of {pixels} pixels lit in >= {options.min_lit_images} images (the others left out); its "
                f"geometric mean is 1 {gauge}; the covariance treats it as a nuisance",) + held
    history = np.asarray(history, np.float64).reshape(-1)
    return PerImageResult(
        directions=np.asarray(anchor.direction, np.float64), intensities=intensities,
        direction_std_deg=np.degrees(np.sqrt(np.maximum(local[:, 0] + local[:, 1], 0.0))),
        intensity_std=intensities * np.sqrt(np.maximum(local[:, 2:5], 0.0)), material=material_out,
        ks_scale=ks_scale, ks_scale_std=ks_scale_std, shininess=shininess, shininess_std=shininess_std,
        covariance=covariance, chi2=float(chi2), ndata=int(np.count_nonzero(np.asarray(valid))),
        sigma=float(sigma), steps=int(steps), converged=bool(converged), time_s=time.perf_counter() - start,
        held=held, noise_known=bool(noise_known), robust=options.robust, specular=bool(effects.specular),
        history=history[np.isfinite(history)], albedo=albedo,
        albedo_parameters=3 * int(np.count_nonzero(np.asarray(support))))


def capture_per_image_inputs(capture, *, pixel_stride: int = 1, edge_band: int = 1):
    """The shared compacted G-buffer ``(P,)``, observed ``(K, P, 3)`` linear values over the exposure, and
    weights ``(K, P, 3)`` of a one-camera capture (a normal map, or a mesh seen by one camera), with every
    ``pixel_stride``-th foreground pixel (raster order) kept and the silhouette band of ``edge_band`` pixels
    left out. Saturated and masked-out pixels get weight 0. Returns ``(gbuffer, observed, weights,
    noise_known, index)``, ``index (P,)`` the kept pixels' flat indices in the images' ``(H, W)`` grid."""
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
        noise is not None, index


def fit_capture_per_image(capture, *, options: PerImageOptions = PerImageOptions(), pixel_stride: int = 1,
                          edge_band: int = 1) -> PerImageResult:
    """`fit_per_image_lights` of a capture with ``rig.per_image`` (one directional light per image), its
    material's ``kd`` held, ``ks`` / ``shininess`` fitted when the capture fits them (``fit.ks``) or has
    ``ks > 0``, with its ``specular_model``."""
    if capture.rig_kinds != ("directional",):
        raise InvalidSceneError(f"per-image fit: the rig must be one directional light per image, got "
                                f"{capture.rig_kinds}")
    gbuffer, observed, weights, noise_known, index = capture_per_image_inputs(
        capture, pixel_stride=pixel_stride, edge_band=edge_band)
    specular = bool(capture.fit_ks or np.any(np.asarray(capture.material.ks) > 0))
    material = capture.material
    if specular and not np.any(np.asarray(material.ks) > 0):
        material = Material(ka=material.ka, kd=material.kd, ks=0.1, shininess=material.shininess)
    effects = Effects(light_kinds=("directional",), ambient=False, specular=specular,
                      specular_model=capture.specular_model, shading="pixel", albedo="constant")
    result = fit_per_image_lights(gbuffer, observed, weights, material, effects, options=options,
                                  noise_known=noise_known)
    if result.albedo is None:
        return result
    camera = capture.views[0].camera
    image = np.full((camera.height * camera.width, 3), np.nan)
    image[index] = result.albedo
    return dataclasses.replace(result, albedo_image=image.reshape(camera.height, camera.width, 3))


def per_image_fit_result(result: PerImageResult, view_names, *, precision: str = "f32",
                         accept_chi2: float | None = None):
    """The per-image fit as a `lightfit.result.FitResult`, so that `lightfit.report` and the command's
    outputs serve it: ``rig.lights[k]`` is image ``k``'s light (``light_views[k]`` its name), the ambient is
    0 (none traced), the material the shared fitted one.

    Entries (``names``): per image ``lights[k].direction.u/.v`` (tilts, value 0, std in degrees) and
    ``lights[k].intensity.r/g/b``; then ``material.ks_scale`` and ``material.shininess`` when a specular lobe
    is fitted. ``covariance`` is `PerImageResult.covariance` (local units: tilts in radians, log intensities,
    log ks scale, log n). **Verdict**, as the engine's (`lightfit.options.FitOptions.accept_chi2`): a success
    when every LM solve stopped on its tolerance and, with a noise model and no robust loss, the reduced
    chi-square is within the 99.9% point of its degrees of freedom (or ``accept_chi2``); under the robust
    loss or without a noise model the chi-square is reported, not judged.
    """
    from lightfit.options import FitOptions
    from lightfit.result import FitResult
    from lightfit.scene import AmbientLight, LightRig
    from lightfit.uncertainty import correlation_of, shininess_flag

    names_of_views = tuple(str(name) for name in view_names)
    K = result.directions.shape[0]
    if len(names_of_views) != K:
        raise InvalidSceneError(f"per-image fit: {K} lights but {len(names_of_views)} view names")
    names, values, std = [], [], []
    local = np.sqrt(np.maximum(np.diagonal(result.covariance), 0.0))
    for k in range(K):
        names += [f"lights[{k}].direction.u", f"lights[{k}].direction.v"]
        values += [0.0, 0.0]
        std += list(np.degrees(local[5 * k:5 * k + 2]))
        names += [f"lights[{k}].intensity.{c}" for c in "rgb"]
        values += list(result.intensities[k])
        std += list(result.intensity_std[k])
    if result.specular:
        names += ["material.ks_scale", "material.shininess"]
        values += [result.ks_scale, result.shininess]
        std += [result.ks_scale_std, result.shininess_std]
    std = np.asarray(std, np.float64)
    constrained = np.isfinite(std) & (np.diagonal(result.covariance) > 0)
    nvarys = len(names)
    nfree = max(result.ndata - nvarys - result.albedo_parameters, 1)
    reduced = result.chi2 / nfree
    options = FitOptions(accept_chi2=accept_chi2)
    limit = float(options.reduced_chi2_limit(nfree))
    judged = result.noise_known and result.robust is None
    flags = []
    shininess = shininess_flag(result.shininess, result.shininess_std, constrained[-1]) \
        if result.specular else None
    if shininess is not None:
        flags.append(shininess)
    loose = [name for name, ok in zip(names, constrained, strict=True) if not ok and "shininess" not in name]
    if loose:
        flags.append("not constrained by the data: " + ", ".join(loose))
    if result.noise_known and reduced > limit:
        flags.append(f"reduced chi-square is {reduced:.2f} with a known noise model: the model does not "
                     "explain the photos (a non-Phong surface, interreflection, miscalibrated normals?)")
    if not result.converged:
        status, success = "stopped at max_steps without converging", False
    elif judged and reduced > limit:
        status, success = (f"inadequate: reduced chi-square {reduced:.3g} with a known noise model (accepted "
                           f"up to {limit:.3g}): the data contradict the fitted lights and material"), False
    else:
        status, success = "converged", True
    held = result.held + (
        "one directional light per image (rig.per_image): lights[k] lights image k only; the material is "
        "shared by every image; no ambient term",)
    if result.robust is not None:
        held += (f"robust loss {result.robust}: residuals beyond {result.sigma:.3g} x the robust scale are "
                 "down-weighted (chi-square and covariance are the plain chi-square and the sandwich "
                 "estimate)",)
    rig = LightRig([DirectionalLight(d, e) for d, e in zip(result.directions, result.intensities,
                                                           strict=True)], AmbientLight(0.0))
    return FitResult(
        rig=rig, material=result.material, names=tuple(names), values=np.asarray(values, np.float64),
        std=std, constrained=constrained, covariance=result.covariance,
        correlation=correlation_of(result.covariance),
        direction_std_deg=tuple(float(s) for s in result.direction_std_deg), cost=0.5 * result.chi2,
        chi2=result.chi2, reduced_chi2=reduced, ndata=result.ndata, nfree=nfree, status=status,
        success=success, steps=result.steps, starts=1, flags=tuple(flags), held=held, time_s=result.time_s,
        solver="lm (block-arrow Schur complement, per-image lights)", linear_solver="lu", precision=precision,
        noise_known=result.noise_known, history=result.history,
        misfit_ratio=reduced if result.noise_known else float("nan"), light_views=names_of_views,
        albedo=result.albedo_image)
