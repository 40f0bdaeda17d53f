"""Initial guesses without a user guess: closed-form solves and a vmapped multi-start.

1. **Linear Lambertian solve.** For known normals and albedo, lit pixels of a diffuse object are linear in
   the ambient term and in ``b = I * L`` (intensity times direction): ``y = ka Ia a + a (N . b)``. A few
   rounds of weighted least squares, each restricted to pixels the current estimate lights (``N . L > 0``)
   and trimmed of the brightest residuals (highlights), give the dominant light's direction.
2. **Highlight peak.** The pixel the Lambertian model under-predicts most is taken as a specular peak; for
   Phong the light is then the mirror of the view direction, ``L = 2 (N . V) N - V``.
3. **Candidate geometries.** Those directions plus a Fibonacci set over the camera side of the sphere (point
   and area lights placed along them at distances from just above the surface to 100 radii; the first light
   tries every distance along both closed-form directions), combined over lights with a seeded generator, and
   crossed with a few shininess values.
4. **Closed-form intensities.** For fixed geometry and shininess the image is linear in every intensity and
   the ambient term, per channel, so each candidate gets its best intensities from a small weighted
   least-squares solve; all candidates are scored at once with ``vmap``, and the best few start the
   nonlinear solver.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lightfit.numerics import dot, positive_part, safe_normalize
from lightfit.problem import Problem
from lightfit.scene import AmbientLight, AreaLight, DirectionalLight, LightRig, Material, PointLight
from lightfit.shading import shade

_LIT_THRESHOLD = 0.05  # N.L below which a pixel is not used by the Lambertian solve (terminator, shadow)
_TRIM_QUANTILE = 0.9  # residuals above this quantile are treated as highlights and dropped
# Distances from the object center, in object radii, at which point and area light candidates are placed:
# from just above the surface (1.1) to nearly directional (100).
_DISTANCE_LADDER = (1.1, 1.5, 2.5, 5.0, 20.0, 100.0)
# Lights after the first draw random directions; at the ladder's extremes most of those are useless.
_SECONDARY_DISTANCES = (2.5, 5.0)


def _lambertian_direction(problem: Problem, rounds: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Dominant light direction (unit, world) and the highlight-peak direction, from the linear model.

    Works on luminance (channel mean) with the problem's weights, on the host: it is a handful of 4x4 solves.
    """
    surface = problem.gbuffer.surface
    normal = np.asarray(surface.normal, np.float64)
    view = np.asarray(surface.view_dir, np.float64)
    albedo = np.asarray(problem.material.kd * surface.albedo, np.float64).mean(axis=1)
    ambient_albedo = np.asarray(problem.material.ka * surface.albedo, np.float64).mean(axis=1)
    exposure = float(problem.exposure)
    y = np.asarray(problem.observed, np.float64).mean(axis=1) / exposure
    w = np.asarray(problem.weights, np.float64).mean(axis=1)
    design = np.concatenate([ambient_albedo[:, None], albedo[:, None] * normal], axis=1)  # (P, 4)
    use = y > np.quantile(y, 0.25)  # start from the brighter pixels: likely lit
    b = np.array([0.0, 0.0, 0.0, 1.0])
    for _ in range(rounds):
        if use.sum() < 8:
            break
        A = design[use] * w[use, None]
        solution, *_ = np.linalg.lstsq(A, y[use] * w[use], rcond=None)
        b = solution
        direction = b[1:] / max(np.linalg.norm(b[1:]), 1e-12)
        residual = y - design @ b
        lit = normal @ direction > _LIT_THRESHOLD
        cut = np.quantile(np.abs(residual[lit]), _TRIM_QUANTILE) if lit.any() else np.inf
        use = lit & (np.abs(residual) <= cut)
    direction = b[1:] / max(np.linalg.norm(b[1:]), 1e-12)
    if not np.all(np.isfinite(direction)) or np.linalg.norm(b[1:]) == 0:
        direction = view.mean(axis=0)
    residual = y - design @ b
    peak = int(np.argmax(residual))
    n, v = normal[peak], view[peak]
    highlight = 2.0 * np.dot(n, v) * n - v
    return _unit(direction), _unit(highlight)


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v)
    return v / norm if norm > 0 else np.array([0.0, 0.0, 1.0])


def fibonacci_directions(count: int, around: np.ndarray, max_angle_deg: float = 100.0) -> np.ndarray:
    """``count`` near-uniform unit directions within ``max_angle_deg`` of ``around`` (host)."""
    around = _unit(np.asarray(around, np.float64))
    i = np.arange(count) + 0.5
    cos_max = np.cos(np.radians(max_angle_deg))
    cos_theta = 1.0 - (1.0 - cos_max) * i / count
    sin_theta = np.sqrt(np.clip(1.0 - cos_theta ** 2, 0.0, None))
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    local = np.stack([sin_theta * np.cos(phi), sin_theta * np.sin(phi), cos_theta], axis=1)
    helper = np.array([1.0, 0.0, 0.0]) if abs(around[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(helper - helper @ around * around)
    e2 = np.cross(around, e1)
    return local @ np.stack([e1, e2, around])


def _object_center(problem: Problem) -> np.ndarray:
    return np.asarray(problem.gbuffer.vertex_surface.position, np.float64).mean(axis=0)


def _light_at(kind: str, direction: np.ndarray, distance: float, center: np.ndarray, template):
    """A light of ``kind`` toward ``direction`` (unit intensity; the closed-form solve sets intensities)."""
    if kind == "directional":
        return DirectionalLight(direction=direction, intensity=1.0)
    position = center + distance * direction
    if kind == "point":
        attenuation = template.attenuation if template is not None else (0.0, 0.0, 1.0)
        return PointLight(position=position, intensity=1.0, attenuation=attenuation)
    size = template.size if template is not None else (1.0, 1.0)
    samples = template.samples_per_side if template is not None else 4
    normal = template.normal if template is not None else -direction
    return AreaLight(center=position, normal=normal, size=size, intensity=1.0, samples_per_side=samples)


def candidate_rigs(problem: Problem, kinds: tuple[str, ...], *, count: int = 48, seed: int = 0,
                   templates: tuple | None = None) -> list[LightRig]:
    """Candidate light geometries (unit intensities) for ``kinds``: see the module docstring, steps 1-3.

    ``templates``: per light, a light whose fixed attributes (attenuation, area size/normal/samples) are kept.
    """
    templates = templates or (None,) * len(kinds)
    lambertian, highlight = _lambertian_direction(problem)
    camera_side = _unit(np.asarray(problem.gbuffer.surface.view_dir, np.float64).mean(axis=0))
    center = _object_center(problem)
    radius = float(problem.length_scale)
    distances = tuple(factor * radius for factor in _DISTANCE_LADDER)
    closed_form = [lambertian, highlight]
    if kinds and kinds[0] != "directional":
        # Light 0 at every distance of the ladder along both closed-form directions: the solver cannot walk a
        # point light from 2.5 radii to just above the surface or out to 100 radii (it lands in a local minimum
        # or runs out of steps), but the closed-form intensities score each rung.
        closed_form = [d for d in closed_form for _ in distances]
    directions = np.concatenate([np.asarray(closed_form), fibonacci_directions(count, camera_side)])
    rng = np.random.default_rng(seed)
    rigs = []
    for candidate in range(count):
        lights = []
        for index, kind in enumerate(kinds):
            # Light 0 tries the closed-form directions first; the rest of the grid is shuffled per light.
            pick = candidate if index == 0 else int(rng.integers(len(directions)))
            # Only light 0 walks the whole ladder (paired with its closed-form directions).
            ladder = distances if index == 0 else tuple(factor * radius for factor in _SECONDARY_DISTANCES)
            distance = ladder[candidate % len(ladder)]
            lights.append(_light_at(kind, directions[pick % len(directions)], distance, center, templates[index]))
        rigs.append(LightRig(lights, AmbientLight(1.0)))
    return rigs


def _basis_images(problem: Problem, rig: LightRig, material: Material) -> jnp.ndarray:
    """``(P, 3, K + 1)`` model images of each light at unit intensity, and the ambient term last."""
    columns = []
    for index in range(len(rig.lights)):
        lights = [eqx.tree_at(lambda li: li.intensity, light, jnp.ones_like(light.intensity) * (i == index))
                  for i, light in enumerate(rig.lights)]
        columns.append(shade(problem.gbuffer, LightRig(lights, AmbientLight(0.0)), material, _no_ambient(problem)))
    surface = problem.gbuffer.surface
    columns.append(material.ka * surface.albedo)
    return problem.exposure * jnp.stack(columns, axis=-1)


def _no_ambient(problem: Problem):
    return dataclasses.replace(problem.effects, ambient=False)


def solve_intensities(problem: Problem, rig: LightRig, material: Material, fit_ambient: bool
                      ) -> tuple[LightRig, jnp.ndarray]:
    """Best non-negative-clamped intensities (per channel) for fixed geometry, and the resulting cost
    ``0.5 * sum(weighted residual^2)``. Jit- and vmap-able."""
    basis = _basis_images(problem, rig, material)  # (P, 3, K+1)
    if not fit_ambient:
        fixed_ambient = basis[..., -1] * rig.ambient.intensity
        target = problem.observed - fixed_ambient
        basis = basis[..., :-1]
    else:
        target = problem.observed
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
    solution = positive_part(solution)
    model = jnp.einsum("pck,ck->pc", basis, solution) + (0.0 if fit_ambient else fixed_ambient)
    cost = 0.5 * jnp.sum(((model - problem.observed) * w) ** 2)
    lights = [eqx.tree_at(lambda li: li.intensity, light, solution[:, index])
              for index, light in enumerate(rig.lights)]
    ambient = AmbientLight(solution[:, -1]) if fit_ambient else rig.ambient
    return LightRig(lights, ambient), cost


_solve_intensities_batch = jax.jit(jax.vmap(solve_intensities, in_axes=(None, 0, 0, None)), static_argnums=3)


def best_starts(problem: Problem, candidates: list[LightRig], materials: list[Material], fit_ambient: bool,
                keep: int) -> list[tuple[LightRig, Material, float]]:
    """Score every (candidate rig, material) pair with closed-form intensities; the ``keep`` best, best first."""
    pairs = [(rig, material) for material in materials for rig in candidates]
    rigs = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[rig for rig, _ in pairs])
    mats = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[material for _, material in pairs])
    solved, costs = _solve_intensities_batch(problem, rigs, mats, fit_ambient)
    costs = np.asarray(costs)
    costs = np.where(np.isfinite(costs), costs, np.inf)
    order = np.argsort(costs, kind="stable")[:keep]
    unstack = (lambda tree, i: jax.tree_util.tree_map(lambda x: x[i], tree))
    return [(unstack(solved, i), unstack(mats, i), float(costs[i])) for i in order]


def unit_direction_toward(light, point: jnp.ndarray) -> jnp.ndarray:
    """Unit direction from ``point`` toward ``light`` (any kind)."""
    if isinstance(light, DirectionalLight):
        return safe_normalize(light.direction)
    target = light.position if isinstance(light, PointLight) else light.center
    return safe_normalize(target - point)


def lit_fraction(problem: Problem, light) -> float:
    """Fraction of the problem's pixels whose normal faces ``light`` (``N . L > 0``)."""
    surface = problem.gbuffer.surface
    to_light = unit_direction_toward(light, surface.position)
    return float(jnp.mean(positive_part(dot(surface.normal, to_light)) > 0))
