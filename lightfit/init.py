"""Initial guesses without a user guess: closed-form solves and candidate scoring, all on the device.

1. **Linear Lambertian solve.** For known normals and albedo, lit pixels of a diffuse object are linear in
   the ambient term and in ``b = I * L`` (intensity times direction): ``y = ka Ia a + a (N . b)``. A few
   rounds of weighted least squares, each restricted to pixels the current estimate lights (``N . L > 0``)
   and trimmed of the brightest residuals (highlights), give the dominant light's direction.
2. **Highlight peak.** The pixel the Lambertian model under-predicts most is taken as a specular peak; for
   Phong the light is then the mirror of the view direction, ``L = 2 (N . V) N - V``.
3. **Candidate geometries.** Those directions plus a Fibonacci set over the camera side of the sphere (point
   and area lights placed along them at distances from just above the surface to 100 radii; the first light
   tries every distance along both closed-form directions), combined over lights by a seeded plan
   (`candidate_plan`, host data), and crossed with a few shininess values.
4. **Closed-form intensities.** For fixed geometry and shininess the image is linear in every intensity,
   the ambient term and an SH environment's coefficients (signed: not clamped), per channel, so each candidate
   gets its best intensities from a small weighted least-squares solve; all candidates are scored inside the
   compiled fit (`score_candidates`), and the best few start the nonlinear solver.

Everything here is jit- and vmap-able over a batch of problems; padding rows (``problem.valid`` False) carry
no weight and are left out of every quantile.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lightfit.numerics import dot, positive_part, safe_normalize
from lightfit.problem import Problem
from lightfit.scene import AmbientLight, AreaLight, DirectionalLight, LightRig, Material, PointLight, SHLight
from lightfit.shading import environment_basis, shade_ambient, shade_light

_LIT_THRESHOLD = 0.05  # N.L below which a pixel is not used by the Lambertian solve (terminator, shadow)
_TRIM_QUANTILE = 0.9  # residuals above this quantile are treated as highlights and dropped
_LAMBERTIAN_ROUNDS = 4
# Distances from the object center, in object radii, at which point and area light candidates are placed:
# from just above the surface (1.1) to nearly directional (100).
DISTANCE_LADDER = (1.1, 1.5, 2.5, 5.0, 20.0, 100.0)
# Lights after the first draw random directions; at the ladder's extremes most of those are useless.
SECONDARY_DISTANCES = (2.5, 5.0)
# Shininess values crossed with every candidate geometry when n is free and there is a specular term.
SHININESS_LADDER = (8.0, 64.0, 512.0)
# Candidates are scored in chunks of this many (bounded memory: chunk x materials x lights images at once).
_SCORE_CHUNK = 8


def masked_quantile(values: jnp.ndarray, use: jnp.ndarray, q: float) -> jnp.ndarray:
    """The ``q`` quantile (lower, no interpolation) of ``values[use]``; ``+inf`` when nothing is used."""
    ordered = jnp.sort(jnp.where(use, values, jnp.inf))
    count = jnp.sum(use)
    position = jnp.clip(jnp.floor(q * (count - 1)).astype(jnp.int32), 0, values.shape[0] - 1)
    return jnp.where(count > 0, ordered[position], jnp.inf)


def closed_form_directions(problem: Problem) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Dominant light direction (unit, world) from the linear Lambertian model, and the highlight-peak
    direction (module docstring, steps 1-2). Works on luminance (channel mean) with the problem's weights."""
    surface = problem.gbuffer.surface
    dtype = problem.observed.dtype
    valid = problem.valid
    normal = surface.normal
    albedo = jnp.mean(problem.material.kd * surface.albedo, axis=1)
    ambient_albedo = jnp.mean(problem.material.ka * surface.albedo, axis=1)
    y = jnp.mean(problem.observed, axis=1) / problem.exposure
    w = jnp.mean(problem.weights, axis=1)
    design = jnp.concatenate([ambient_albedo[:, None], albedo[:, None] * normal], axis=1)  # (P, 4)
    use = valid & (y > masked_quantile(y, valid, 0.25))  # start from the brighter pixels: likely lit
    b = jnp.array([0.0, 0.0, 0.0, 1.0], dtype)
    for _ in range(_LAMBERTIAN_ROUNDS):
        enough = jnp.sum(use) >= 8
        a = design * (w * use)[:, None]
        gram = a.T @ a + 1e-9 * jnp.trace(a.T @ a) * jnp.eye(4, dtype=dtype)
        solution = jnp.linalg.solve(gram, a.T @ (y * w * use))
        b = jnp.where(enough & jnp.all(jnp.isfinite(solution)), solution, b)
        direction = safe_normalize(b[1:])
        residual = y - design @ b
        lit = valid & (dot(normal, direction) > _LIT_THRESHOLD)
        cut = masked_quantile(jnp.abs(residual), lit, _TRIM_QUANTILE)
        use = jnp.where(enough, lit & (jnp.abs(residual) <= cut), use)
    camera_side = safe_normalize(jnp.sum(surface.view_dir * valid[:, None], axis=0))
    direction = safe_normalize(b[1:])
    direction = jnp.where(jnp.linalg.norm(b[1:]) > 0, direction, camera_side)
    residual = jnp.where(valid, y - design @ b, -jnp.inf)
    peak = jnp.argmax(residual)
    n, v = normal[peak], surface.view_dir[peak]
    highlight = safe_normalize(2.0 * jnp.dot(n, v) * n - v)
    return direction, jnp.where(jnp.linalg.norm(highlight) > 0, highlight, camera_side)


def fibonacci_directions(count: int, around: jnp.ndarray, max_angle_deg: float = 100.0) -> jnp.ndarray:
    """``count`` near-uniform unit directions ``(count, 3)`` within ``max_angle_deg`` of unit ``around``."""
    around = safe_normalize(jnp.asarray(around))
    dtype = around.dtype
    i = jnp.arange(count, dtype=dtype) + 0.5
    cos_max = np.cos(np.radians(max_angle_deg))
    cos_theta = 1.0 - (1.0 - cos_max) * i / count
    sin_theta = jnp.sqrt(jnp.clip(1.0 - cos_theta ** 2, 0.0, None))
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    local = jnp.stack([sin_theta * jnp.cos(phi), sin_theta * jnp.sin(phi), cos_theta], axis=1)
    helper = jnp.where(jnp.abs(around[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], dtype),
                       jnp.array([0.0, 1.0, 0.0], dtype))
    e1 = safe_normalize(helper - jnp.dot(helper, around) * around)
    e2 = jnp.cross(around, e1)
    return local @ jnp.stack([e1, e2, around])


def closed_form_slots(kinds: tuple[str, ...]) -> int:
    """How many entries of the direction table come from the closed form (two directions, each at every
    rung of the distance ladder when light 0 has a position)."""
    return 2 * (len(DISTANCE_LADDER) if kinds and kinds[0] != "directional" else 1)


@functools.lru_cache(maxsize=64)
def candidate_plan(kinds: tuple[str, ...], count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Host data of the candidate set: per candidate and light, an index into the direction table
    (closed-form slots, then ``count`` Fibonacci directions) and a rung of that light's distance ladder.

    Light 0 tries the closed-form directions first (each at every rung when it has a position: the solver
    cannot walk a point light from 2.5 radii to just above the surface or out to 100 radii, but the
    closed-form intensities score each rung); later lights draw seeded random directions at the secondary
    distances.
    """
    slots = closed_form_slots(kinds) + count
    rng = np.random.default_rng(seed)
    picks = np.zeros((count, len(kinds)), np.int32)
    rungs = np.zeros((count, len(kinds)), np.int32)
    for candidate in range(count):
        for index in range(len(kinds)):
            picks[candidate, index] = (candidate if index == 0 else int(rng.integers(slots))) % slots
            ladder = DISTANCE_LADDER if index == 0 else SECONDARY_DISTANCES
            rungs[candidate, index] = candidate % len(ladder)
    return picks, rungs


def place_light(template, direction: jnp.ndarray, distance: jnp.ndarray, center: jnp.ndarray):
    """A light like ``template`` (its kind and fixed attributes: attenuation, area size, samples and normal)
    toward unit ``direction`` from ``center`` at ``distance`` (positioned kinds), at unit intensity. An area
    template whose normal is zero faces the object."""
    ones = jnp.ones(3, direction.dtype)
    if isinstance(template, DirectionalLight):
        return DirectionalLight(direction=direction, intensity=ones)
    position = center + distance * direction
    if isinstance(template, PointLight):
        return PointLight(position=position, intensity=ones, attenuation=template.attenuation)
    facing = jnp.linalg.norm(template.normal) > 0
    normal = jnp.where(facing, template.normal, -direction)
    return AreaLight(center=position, normal=normal, size=template.size, intensity=ones,
                     samples_per_side=template.samples_per_side)


def candidate_rigs(problem: Problem, template: LightRig, count: int, seed: int) -> LightRig:
    """``count`` candidate rigs stacked along a leading axis (unit intensities, ``template``'s ambient and
    environment): module docstring, steps 1-3.

    With an SH environment of order >= 1 in the template there are ``2 count``: each candidate and its
    mirror (every light toward the opposite direction). Band 1 is any linear function of the normal, and
    ``max(N.L, 0) = max(-N.L, 0) + N.L``, so a light and its antipode make the same diffuse image once the
    environment takes the difference; only specular highlights (and shadows) tell them apart, and a search
    over one hemisphere of directions would miss the true one half of the time."""
    kinds = template.kinds
    lambertian, highlight = closed_form_directions(problem)
    valid = problem.valid[:, None]
    camera_side = safe_normalize(jnp.sum(problem.gbuffer.surface.view_dir * valid, axis=0))
    repeat = closed_form_slots(kinds) // 2
    table = jnp.concatenate([jnp.repeat(jnp.stack([lambertian, highlight]), repeat, axis=0),
                             fibonacci_directions(count, camera_side)])
    picks, rungs = candidate_plan(kinds, count, seed)
    mirrored = template.environment is not None and template.environment.order >= 1
    lights = []
    for index, light in enumerate(template.lights):
        ladder = np.asarray(DISTANCE_LADDER if index == 0 else SECONDARY_DISTANCES)
        distances = jnp.asarray(ladder[rungs[:, index]], table.dtype) * problem.length_scale
        directions = table[picks[:, index]]
        if mirrored:
            directions = jnp.concatenate([directions, -directions])
            distances = jnp.concatenate([distances, distances])
        lights.append(jax.vmap(lambda d, r, light=light: place_light(light, d, r, problem.center))(directions,
                                                                                                    distances))
    total = 2 * count if mirrored else count
    ambient, environment = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (total,) + x.shape),
                                                  (template.ambient, template.environment))
    return LightRig(lights, ambient, environment)


def basis_images(problem: Problem, rig: LightRig, material: Material) -> jnp.ndarray:
    """``(P, 3, K + 1)`` exposed model images of each light at unit intensity, and the ambient term (at unit
    ambient intensity; zeros when the effects trace no ambient) last."""
    columns = []
    for light in rig.lights:
        unit = eqx.tree_at(lambda li: li.intensity, light, jnp.ones_like(light.intensity))
        columns.append(shade_light(problem.gbuffer, unit, material, problem.effects))
    columns.append(shade_ambient(problem.gbuffer, AmbientLight(jnp.ones(3, problem.observed.dtype)), material,
                                 problem.effects))
    return problem.exposure * jnp.stack(columns, axis=-1)


def solve_intensities(problem: Problem, rig: LightRig, material: Material, fit_ambient: bool
                      ) -> tuple[LightRig, jnp.ndarray]:
    """Best non-negative-clamped intensities (per channel) for fixed geometry, and the resulting cost
    ``0.5 * sum(weighted residual^2)``. Without a free ambient term the rig's ambient is held. A rig with an
    SH environment gets its coefficients solved too (appended columns, signed, not clamped). Jit- and
    vmap-able."""
    basis = basis_images(problem, rig, material)  # (P, 3, K+1)
    if not fit_ambient:
        fixed_ambient = basis[..., -1] * rig.ambient.intensity
        target = problem.observed - fixed_ambient
        basis = basis[..., :-1]
    else:
        fixed_ambient = 0.0
        target = problem.observed
    clamped = basis.shape[-1]  # intensity (and ambient) columns; environment columns follow, unclamped
    if rig.environment is not None:
        basis = jnp.concatenate([basis, problem.exposure * environment_basis(
            problem.gbuffer, material, problem.effects, rig.environment.order)], axis=-1)
    w = problem.weights
    A = basis * w[..., None]
    b = target * w
    gram = jnp.einsum("pck,pcl->ckl", A, A)
    rhs = jnp.einsum("pck,pc->ck", A, b)
    # Equilibrate before solving: a light 100 radii away at unit intensity gives a column ~1e4 times smaller
    # than the ambient one, and in float32 the raw normal equations (condition ~1e8) returned garbage
    # intensities, so the candidates nearest the truth scored worst. A column the light never reaches (zero)
    # keeps scale 1 and the ridge sends its intensity to 0.
    diagonal = jnp.diagonal(gram, axis1=1, axis2=2)  # (3, K[+1])
    scale = jnp.where(diagonal > 0, jnp.sqrt(jnp.where(diagonal > 0, diagonal, 1.0)), 1.0)
    unit_gram = gram / (scale[:, :, None] * scale[:, None, :])
    ridge = 1e-6 * jnp.eye(gram.shape[-1], dtype=gram.dtype)
    solution = jnp.linalg.solve(unit_gram + ridge, (rhs / scale)[..., None])[..., 0] / scale  # (3, K[+1])
    solution = jnp.concatenate([positive_part(solution[:, :clamped]), solution[:, clamped:]], axis=1)
    model = jnp.einsum("pck,ck->pc", basis, solution) + fixed_ambient
    cost = 0.5 * jnp.sum(((model - problem.observed) * w) ** 2)
    cost = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
    lights = [eqx.tree_at(lambda li: li.intensity, light, solution[:, index])
              for index, light in enumerate(rig.lights)]
    ambient = AmbientLight(solution[:, clamped - 1]) if fit_ambient else rig.ambient
    environment = None if rig.environment is None else SHLight(solution[:, clamped:].T)
    return LightRig(lights, ambient, environment), cost


def score_candidates(problem: Problem, rigs: LightRig, materials: Material, fit_ambient: bool
                     ) -> tuple[LightRig, jnp.ndarray]:
    """Closed-form intensities and cost for every (rig, material) pair: ``rigs`` stacked ``(C, ...)``,
    ``materials`` stacked ``(M, ...)``; returns rigs ``(C, M, ...)`` and costs ``(C, M)``. Candidates are
    processed in chunks (bounded memory)."""
    def one(rig):
        return jax.vmap(lambda material: solve_intensities(problem, rig, material, fit_ambient))(materials)

    return jax.lax.map(one, rigs, batch_size=_SCORE_CHUNK)


def unit_direction_toward(light, point: jnp.ndarray) -> jnp.ndarray:
    """Unit direction from ``point`` toward ``light`` (any kind)."""
    if isinstance(light, DirectionalLight):
        return safe_normalize(light.direction)
    target = light.position if isinstance(light, PointLight) else light.center
    return safe_normalize(target - point)


def lit_fraction(problem: Problem, light) -> jnp.ndarray:
    """Fraction of the problem's real pixels whose normal faces ``light`` (``N . L > 0``). Jit-able."""
    surface = problem.gbuffer.surface
    to_light = unit_direction_toward(light, surface.position)
    lit = (dot(surface.normal, to_light) > 0) & problem.valid
    return jnp.sum(lit) / jnp.maximum(jnp.sum(problem.valid), 1)
