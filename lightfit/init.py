"""Initial guesses without a user guess: closed-form solves and candidate scoring, all on the device.

1. **Linear Lambertian solve.** For known normals and albedo, lit pixels of a diffuse object are linear in
   the ambient term and in ``b = I * L`` (intensity times direction): ``y = ka Ia a + a (N . b)``. A few
   rounds of weighted least squares, each restricted to pixels the current estimate lights (``N . L > 0``)
   and trimmed of the brightest residuals (highlights), give the dominant light's direction.
2. **Highlight peak.** The pixel the Lambertian model under-predicts most is taken as a specular peak; for
   Phong the light is then the mirror of the view direction, ``L = 2 (N . V) N - V``.
3. **Search.** Candidate lights on a grid: the two closed-form directions and a Fibonacci set over the
   camera side of the sphere (point and area lights at every rung of a distance ladder, from just above the
   surface to 100 radii), crossed with a few shininess values. For fixed geometry and shininess the image
   is linear in every intensity, the ambient term and an SH environment's coefficients (signed: not
   clamped), per channel, so each candidate rig is scored exactly by a small least-squares solve,
   non-negative in the intensities (`nonnegative_solve`). Rigs are built light by light (`search_starts`:
   matching pursuit with a beam of distinct basins); the best few start the nonlinear solver, with n free
   each at the best shininess of a finer scan (`SHININESS_SCAN`) for its geometry.
4. **Exchange moves.** From a solved rig with lights of different kinds, the rigs with two of them swapped
   (`exchange_moves`), scored the same way: the engine solves from them (`lightfit.engine`).

Everything here is jit- and vmap-able over a batch of problems; padding rows (``problem.valid`` False) carry
no weight and are left out of every quantile.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lightfit.numerics import (
    dot,
    fixed_loop,
    positive_part,
    safe_normalize,
    small_spd_solve,
    unroll_fixed_loops,
)
from lightfit.problem import Problem
from lightfit.scene import AmbientLight, AreaLight, DirectionalLight, LightRig, Material, PointLight, SHLight
from lightfit.shading import environment_basis, shade_ambient, shade_light

_LIT_THRESHOLD = 0.05  # N.L below which a pixel is not used by the Lambertian solve (terminator, shadow)
_TRIM_QUANTILE = 0.9  # residuals above this quantile are treated as highlights and dropped
_LAMBERTIAN_ROUNDS = 4
# Distances from the object center, in object radii, at which point and area light candidates are placed:
# from just above the surface (1.1) to nearly directional (100).
DISTANCE_LADDER = (1.1, 1.5, 2.5, 5.0, 20.0, 100.0)
# Shininess values crossed with every candidate geometry when n is free and there is a specular term.
SHININESS_LADDER = (8.0, 64.0, 512.0)
# With n free, starts of the search are re-scored at these shininess values too and keep the best
# (`search_starts`): n - 1 log-spaced by ~1.9x from 0.1 to below the ladder's lowest rung, where the ladder
# has none although log(n - 1) spans as much as the whole ladder (recovery scene 94, two lights, n = 1.4:
# the rungs' closed-form costs were 60-80% above the scan's, and started at a rung the fit stopped 70 above
# the true rig's chi-square and called it a success). Not above: a grid start's lights sit up to ~12 deg off,
# and a sharper lobe hides a misplaced highlight, so the closed form prefers n = 1000 over the rungs by
# 0.2-12% for every start of a three-light rig with n = 59 (scene 13), which then lost its global basin.
SHININESS_SCAN = tuple(float(1.0 + x) for x in np.geomspace(0.1, 1000.0, 15)
                       if 1.0 + x < SHININESS_LADDER[0] / 1.25)
# Candidate light directions lie within this angle of the camera side (a light further behind the object
# lights too little of what the camera sees to be found by a grid).
SEARCH_CONE_DEG = 150.0
# Two candidate lights of one kind closer than this (and within one distance rung) are one basin.
BASIN_DEG = 20.0
# Coordinate-descent sweeps after the active-set removal of `nonnegative_solve`.
_NNLS_SWEEPS = 4
# Candidates are scored in chunks of this many (bounded memory: chunk x materials x lights images at once);
# on accelerators (`lightfit.numerics.unroll_fixed_loops`) in chunks of `_SCORE_CHUNK_ACCELERATOR`: each
# chunk is a loop iteration of its own there, a few kernel launches, and the memory is plentiful (a batch of
# 1024 64² captures holds ~2 GB of candidate images at once).
_SCORE_CHUNK = 8
_SCORE_CHUNK_ACCELERATOR = 32


def masked_quantile(values: jnp.ndarray, use: jnp.ndarray, q: float) -> jnp.ndarray:
    """The ``q`` quantile (lower, no interpolation) of ``values[use]`` ``(P,)``; ``+inf`` when nothing is
    used.

    Only the ``k`` values on the near side of the quantile are ordered (`jax.lax.top_k`, ``k`` static: at
    most ``min(q, 1 - q) * P + 2``): a full sort of ~2000 values was ~7x slower on the CPU, and the search
    takes five quantiles per fit."""
    size = values.shape[0]
    count = jnp.sum(use)
    position = jnp.floor(q * (count - 1)).astype(jnp.int32)  # ascending rank among the used values
    if q <= 0.5:  # the smallest ``k``, ascending
        k = min(size, int(np.floor(q * (size - 1))) + 1)
        ordered = -jax.lax.top_k(jnp.where(use, -values, -jnp.inf), k)[0]
        value = ordered[jnp.clip(position, 0, k - 1)]
    else:  # the largest ``k``, descending: rank ``position`` is ``count - 1 - position`` from the top
        k = min(size, int(np.ceil((1.0 - q) * (size - 1))) + 1)
        ordered = jax.lax.top_k(jnp.where(use, values, -jnp.inf), k)[0]
        value = ordered[jnp.clip(count - 1 - position, 0, k - 1)]
    return jnp.where(count > 0, value, jnp.inf)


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


def fibonacci_directions(count: int, around: jnp.ndarray, max_angle_deg: float = 100.0,
                         turn: float = 0.0) -> jnp.ndarray:
    """``count`` near-uniform unit directions ``(count, 3)`` within ``max_angle_deg`` of unit ``around``,
    turned about it by ``turn`` full turns."""
    around = safe_normalize(jnp.asarray(around))
    dtype = around.dtype
    i = jnp.arange(count, dtype=dtype) + 0.5
    cos_max = np.cos(np.radians(max_angle_deg))
    cos_theta = 1.0 - (1.0 - cos_max) * i / count
    sin_theta = jnp.sqrt(jnp.clip(1.0 - cos_theta ** 2, 0.0, None))
    phi = np.pi * (1.0 + 5 ** 0.5) * i + 2.0 * np.pi * turn
    local = jnp.stack([sin_theta * jnp.cos(phi), sin_theta * jnp.sin(phi), cos_theta], axis=1)
    helper = jnp.where(jnp.abs(around[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], dtype),
                       jnp.array([0.0, 1.0, 0.0], dtype))
    e1 = safe_normalize(helper - jnp.dot(helper, around) * around)
    e2 = jnp.cross(around, e1)
    return local @ jnp.stack([e1, e2, around])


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


def search_grid(problem: Problem, count: int, seed: int) -> jnp.ndarray:
    """The search's ``(count, 3)`` grid directions: a Fibonacci set within `SEARCH_CONE_DEG` of the camera
    side (the mean view direction of the problem's real pixels), turned about it by ``0.618 seed`` turns."""
    camera_side = safe_normalize(jnp.sum(problem.gbuffer.surface.view_dir * problem.valid[:, None], axis=0))
    return fibonacci_directions(count, camera_side, SEARCH_CONE_DEG, turn=0.618034 * seed)


def light_direction_table(problem: Problem, count: int, seed: int, mirrored: bool = False) -> jnp.ndarray:
    """``(2 + count, 3)`` unit directions from the object toward candidate lights: the two closed-form
    directions, then a Fibonacci set of ``count`` within `SEARCH_CONE_DEG` of the camera side, turned about
    the camera-side axis by a ``seed``-dependent angle (so another seed samples between the same rings).

    ``mirrored`` (an SH environment of order >= 1 is fitted) appends every direction's opposite, twice the
    rows: band 1 is any linear function of the normal, and ``max(N.L, 0) = max(-N.L, 0) + N.L``, so a light
    and its antipode make the same diffuse image once the environment takes the difference; only
    highlights (and shadows) tell them apart, and a search over one side would miss the true one half of
    the time."""
    lambertian, highlight = closed_form_directions(problem)
    table = jnp.concatenate([jnp.stack([lambertian, highlight]), search_grid(problem, count, seed)])
    return jnp.concatenate([table, -table]) if mirrored else table


def nonnegative_solve(gram: jnp.ndarray, rhs: jnp.ndarray, signed: np.ndarray | None = None) -> jnp.ndarray:
    """Approximately ``argmin_x 0.5 x^T G x - x^T r`` subject to ``x >= 0`` (except where the static bool
    mask ``signed (n,)`` says a column is free of sign: an SH environment's coefficients), batched over
    leading axes of ``gram (..., n, n)`` and ``rhs (..., n)``, for small ``n`` (the intensities of a few
    lights, the ambient term, an environment's coefficients).

    Active-set removal (solve on the active columns with `lightfit.numerics.small_spd_solve`, drop those
    that came out negative; ``n`` rounds), then `_NNLS_SWEEPS` sweeps of exact coordinate descent, which
    put back a column removal dropped wrongly (within 1% of SciPy's NNLS cost on random designs, tested).
    Columns are equilibrated first (a light 100 radii away at unit intensity gives a column ~1e4 times
    smaller than the ambient one; in float32 the raw normal equations, condition ~1e8, returned garbage),
    and a zero column (a light that reaches no pixel) keeps scale 1 and is driven to 0 by a small ridge.
    """
    n = gram.shape[-1]
    signed = np.zeros(n, bool) if signed is None else np.asarray(signed, bool)
    diagonal = jnp.diagonal(gram, axis1=-2, axis2=-1)
    scale = jnp.where(diagonal > 0, jnp.sqrt(jnp.where(diagonal > 0, diagonal, 1.0)), 1.0)
    unit = gram / (scale[..., :, None] * scale[..., None, :])
    b = rhs / scale
    eye = jnp.eye(n, dtype=gram.dtype)
    active = jnp.ones(rhs.shape, bool)
    x = jnp.zeros_like(rhs)
    for _ in range(n):
        a = active.astype(gram.dtype)
        system = unit * a[..., :, None] * a[..., None, :] + eye * (1.0 - a)[..., None, :] + 1e-6 * eye
        x = jnp.where(active, small_spd_solve(system, b * a), 0.0)
        active = active & ((x > 0) | signed)
    # Removal alone can drop a column the optimum needs (seen: 7% above the optimum on random designs);
    # exact coordinate-descent sweeps from there put it back.
    x = jnp.where(jnp.all(jnp.isfinite(x), axis=-1, keepdims=True), x, 0.0)
    system = unit + 1e-6 * eye

    # The sweeps in a `fixed_loop`: rolled on the CPU (the search calls this at several sites; unrolled, its
    # n * _NNLS_SWEEPS coordinate steps were ~10% of the engine program's code), unrolled on a GPU.
    def sweep(_, x):  # one pass over the coordinates (n static updates)
        for i in range(n):
            step = (jnp.einsum("...j,...j->...", system[..., i, :], x) - b[..., i]) / system[..., i, i]
            x = x.at[..., i].set(x[..., i] - step if signed[i] else positive_part(x[..., i] - step))
        return x

    x = fixed_loop(0, _NNLS_SWEEPS, sweep, x)
    return jnp.where(signed, x, positive_part(x)) / scale


def _quadratic_cost(gram, rhs, target_square, x):
    """``0.5 |A x - y|^2`` from ``G = A^T A``, ``r = A^T y`` and ``|y|^2`` (summed over the last axis of
    ``x``)."""
    return 0.5 * (target_square - 2.0 * jnp.sum(x * rhs, -1) + jnp.einsum("...i,...ij,...j->...", x, gram, x))


class _Beam(eqx.Module):
    """The search's partial rigs (leading axis: beam element). ``step`` lights are chosen so far."""

    material: jnp.ndarray  # (B,) index into the stacked materials
    remaining: jnp.ndarray  # (B, number of distinct kinds) lights of each kind still to place
    kind: jnp.ndarray  # (B, K) kind index of the light chosen at each step (-1: not yet)
    direction: jnp.ndarray  # (B, K, 3) its direction from the object center
    rung: jnp.ndarray  # (B, K) its rung of DISTANCE_LADDER (0 for directional lights)
    images: jnp.ndarray  # (B, P, 3, K + 1 [+ E]) weighted unit images of the chosen lights, the ambient,
    #                      the environment's basis
    cost: jnp.ndarray  # (B,) closed-form cost of the partial rig (inf: element not in use)


def search_starts(problem: Problem, template: LightRig, materials: Material, usable: jnp.ndarray,
                  fit_ambient: bool, beam: int, directions: int, seed: int, scan_shininess: int = 0):
    """Greedy light-by-light search (matching pursuit with a beam) for starts of the nonlinear solve.

    Every candidate light is one of `light_direction_table`'s directions (positioned kinds: at every rung of
    `DISTANCE_LADDER`). Step ``s`` adds one light of a kind the rig still needs to each of the ``beam``
    partial rigs, scores every addition exactly with closed-form non-negative intensities of *all* its
    lights and the ambient term (the image is linear in them), and keeps the ``beam`` best additions that
    are distinct basins (no two rigs whose lights all lie within `BASIN_DEG` and one distance rung of each
    other). Step 0 starts from one empty rig per material (shininess rung) in ``materials`` (``usable``
    marks the ones to use). ``scan_shininess`` (static; n is free): the best that many rigs found are then
    scored at every `SHININESS_SCAN` value too, and start at the best of those and their own rung.

    Why it works: for fixed geometry the best intensities are a small linear solve, so a light's basin is
    found without any nonlinear search if a grid direction falls inside it (the grid spacing, ~20 degrees
    at 64 directions, is well inside the basins of smooth shading); adding lights one at a time on what the
    others leave unexplained finds a second light that one pass over pairs would need the square of the
    grid to find. Where it can fail: two lights whose images are nearly collinear (same side, a few degrees
    apart) are one basin to the grid and only the nonlinear solve can split them; a light whose image is
    much fainter than the misfit of a grid-quantized brighter light is added in the wrong place at first
    (the beam and the nonlinear solves of several starts are the remedy); shading that the model does not
    have (cast shadows without the shadows effect) can make the truth score worse than a wrong rig.

    Returns:
        rigs stacked ``(beam,)`` (closed-form intensities, the template's fixed attributes), their materials
        stacked ``(beam,)`` and the closed-form cost ``(beam,)`` (``inf`` where fewer distinct rigs exist).
    """
    dtype = problem.observed.dtype
    kinds = template.kinds
    num_lights = len(kinds)
    environment = template.environment
    table = light_direction_table(problem, directions, seed,
                                  mirrored=environment is not None and environment.order >= 1)
    distinct_kinds = tuple(dict.fromkeys(kinds))
    # The first template of each kind stands for every light of that kind while searching.
    # (With cast shadows it is shaded with that light's visibility: the current round's, see
    # `lightfit.fitting.fit_shadowed`.)
    proxy_slots = [kinds.index(kind) for kind in distinct_kinds]
    proxies = [template.lights[slot] for slot in proxy_slots]
    ladder = jnp.asarray(DISTANCE_LADDER, dtype)
    rungs = len(DISTANCE_LADDER)
    counts = [table.shape[0] * (1 if kind == "directional" else rungs) for kind in distinct_kinds]
    offsets = np.cumsum([0] + counts)
    # Per candidate: kind index, direction and rung (host-known layout, device values; none without lights:
    # an environment alone has only its closed-form coefficients, one start per material).
    cand_kind = jnp.asarray(np.concatenate([np.full(c, k) for k, c in enumerate(counts)] + [np.zeros(0)]),
                            jnp.int32)
    cand_dir = jnp.concatenate([table if kind == "directional" else jnp.repeat(table, rungs, 0)
                                for kind in distinct_kinds] + [jnp.zeros((0, 3), dtype)])
    cand_rung = np.concatenate([np.zeros(c, np.int32) if kind == "directional" else np.tile(np.arange(rungs),
                                                                                               c // rungs)
                                for kind, c in zip(distinct_kinds, counts, strict=True)] + [np.zeros(0)])
    cand_rung = jnp.asarray(cand_rung, jnp.int32)
    w = problem.weights
    if fit_ambient:
        target = problem.observed
    else:
        target = problem.observed - basis_images(problem, LightRig((), template.ambient),
                                                 _take(materials, 0))[..., 0] * template.ambient.intensity
    y = target * w
    target_square = jnp.sum(y * y, axis=0)  # (3,)

    def candidate_image(index, material_index):
        """Weighted unit image ``(P, 3)`` of candidate ``index`` (any kind: computed for each, selected)
        under material ``material_index``."""
        material = _take(materials, material_index)
        images = []
        for slot, proxy in zip(proxy_slots, proxies, strict=True):
            light = place_light(proxy, cand_dir[index], ladder[cand_rung[index]] * problem.length_scale,
                                problem.center)
            images.append(problem.exposure * shade_light(problem.gbuffer, light, material, problem.effects,
                                                         slot))
        picked = jnp.stack(images)[jnp.clip(cand_kind[index], 0, len(proxies) - 1)]
        return picked * w

    def kind_images(k, indices, material):
        light = jax.vmap(lambda d, r: place_light(proxies[k], d, r * problem.length_scale, problem.center))(
            cand_dir[indices], ladder[cand_rung[indices]])
        return jax.vmap(lambda li: problem.exposure * shade_light(problem.gbuffer, li, material,
                                                                  problem.effects, proxy_slots[k]))(light) * w

    ambient_image = jax.vmap(lambda m: problem.exposure * shade_ambient(
        problem.gbuffer, AmbientLight(jnp.ones(3, dtype)), m, problem.effects))(materials) * w  # (M, P, 3)
    if not fit_ambient:
        ambient_image = jnp.zeros_like(ambient_image)
    # Fixed columns of every partial rig: its lights (filled step by step), the ambient, and an environment's
    # basis (signed coefficients); the candidate's column is appended last.
    # The partial rigs before the first step: one empty rig per material. With one light to place, the only
    # step scores additions to those alone (the beam it keeps is wider); with several, the loop's carry has
    # the beam's width from the start (elements past the materials unused), as every step must.
    parents = usable.shape[0] if num_lights == 1 else beam
    m0 = jnp.arange(parents) % usable.shape[0]
    images0 = jnp.zeros((parents,) + problem.observed.shape + (num_lights + 1,), dtype)
    images0 = images0.at[..., num_lights].set(ambient_image[m0])
    if environment is not None:
        environment_images = jax.vmap(lambda m: problem.exposure * environment_basis(
            problem.gbuffer, m, problem.effects, environment.order))(materials) * w[..., None]  # (M, P, 3, E)
        images0 = jnp.concatenate([images0, environment_images[m0]], axis=-1)
    signed = np.arange(images0.shape[-1] + 1) > num_lights
    signed[-1] = False
    empty_cost = jnp.where((jnp.arange(parents) < usable.shape[0]) & usable[m0],
                           0.5 * jnp.sum(target_square), jnp.inf)
    state = _Beam(material=m0, remaining=jnp.tile(jnp.asarray([kinds.count(k) for k in distinct_kinds],
                                                              jnp.int32), (parents, 1)),
                  kind=jnp.full((parents, num_lights), -1, jnp.int32),
                  direction=jnp.zeros((parents, num_lights, 3), dtype),
                  rung=jnp.zeros((parents, num_lights), jnp.int32),
                  images=images0, cost=empty_cost)

    def step(s, state):
        # Every product over pixels is a batched matrix product with the pixel axis minor in both operands:
        # XLA's CPU reductions over the strided pixel axis of (P, 3) images were most of the search's time.
        parents, fixed = state.images.shape[0], state.images.shape[-1]
        target_rows = jnp.broadcast_to(y.T[None, :, None, :], (parents, 3, 1, y.shape[0]))
        rows = jnp.concatenate([jnp.moveaxis(state.images, 1, -1), target_rows], axis=2)  # (B, 3, K+2, P)
        products = jnp.einsum("bcip,bcjp->bcij", rows, rows)  # (B, 3, K+2, K+2)
        fixed_gram, fixed_rhs = products[..., :fixed, :fixed], products[..., :fixed, fixed]
        costs = []
        for k in range(len(proxies)):
            count = int(offsets[k + 1] - offsets[k])

            def chunk_costs(chunk, k=k):
                # these candidates' images under every material, then each beam element's own
                imgs = jax.vmap(lambda m: kind_images(k, chunk, m))(materials)  # (M, chunk, P, 3)
                imgs = jnp.transpose(imgs, (0, 3, 1, 2))  # (M, 3, chunk, P)
                if num_lights > 1:  # (B, 3, chunk, P); with one light the parents are the materials in order
                    imgs = imgs[state.material]
                with_fixed = jnp.einsum("bcnp,bcip->nbci", imgs, rows)  # (chunk, B, 3, K+2)
                cross, rhs_c = with_fixed[..., :fixed], with_fixed[..., fixed]
                own = jnp.moveaxis(jnp.sum(imgs * imgs, axis=-1), -1, 0)  # (chunk, B, 3)
                top = jnp.concatenate([jnp.broadcast_to(fixed_gram, cross.shape[:1] + fixed_gram.shape),
                                       cross[..., :, None]], axis=-1)
                bottom = jnp.concatenate([cross, own[..., None]], axis=-1)[..., None, :]
                gram = jnp.concatenate([top, bottom], axis=-2)  # (chunk, B, 3, K+2, K+2)
                rhs = jnp.concatenate([jnp.broadcast_to(fixed_rhs, cross.shape), rhs_c[..., None]], -1)
                x = nonnegative_solve(gram, rhs, signed=signed)
                return jnp.sum(_quadratic_cost(gram, rhs, target_square, x), axis=-1)  # (chunk, B)

            # Whole chunks: the last is padded with copies of the last candidate, whose costs are dropped
            # (66 candidates were scored one at a time, 66 small serial iterations, when the count was not a
            # multiple of the chunk).
            width = min(_SCORE_CHUNK_ACCELERATOR if unroll_fixed_loops() else _SCORE_CHUNK, count)
            padded = np.minimum(np.arange(-(-count // width) * width), count - 1) + offsets[k]
            chunks = jnp.asarray(padded.reshape(-1, width), jnp.int32)
            costs.append(jax.lax.map(chunk_costs, chunks).reshape(-1, state.cost.shape[0])[:count])
        costs = jnp.concatenate(costs).T  # (parents, C)
        allowed = (jnp.take_along_axis(state.remaining, cand_kind[None, :], axis=1) > 0) \
            & jnp.isfinite(state.cost)[:, None]
        costs = jnp.where(allowed & jnp.isfinite(costs), costs, jnp.inf)
        return _select_distinct(s, state, costs, cand_kind, cand_dir, cand_rung, candidate_image, beam)

    if num_lights == 1:
        state = step(0, state)
    elif num_lights:
        state = jax.lax.fori_loop(0, num_lights, step, state)
    return _beam_rigs(problem, template, materials, state, kinds, distinct_kinds, fit_ambient, scan_shininess)


def _select_distinct(s, state: _Beam, costs, cand_kind, cand_dir, cand_rung, candidate_image,
                     beam: int) -> _Beam:
    """The ``beam`` best additions ``costs (parents, C)`` to the partial rigs ``state`` that are distinct
    basins (see `search_starts`): a `_Beam` of ``beam`` elements."""
    cos_basin = np.cos(np.radians(BASIN_DEG))
    filled = jnp.arange(state.kind.shape[1]) < s  # (K,) slots chosen before this step

    def near(kind_a, dir_a, rung_a, kind_b, dir_b, rung_b):
        return (kind_a == kind_b) & (jnp.sum(dir_a * dir_b, -1) > cos_basin) & (jnp.abs(rung_a - rung_b) <= 1)

    # Each partial rig keeps at most its share of the beam: otherwise the best partial rig's children fill
    # it (a first light placed between two true ones, plus junk), and the partial rigs that hold a true
    # light, whose quantized completions score worse, are lost.
    parents = jnp.sum(jnp.isfinite(state.cost))
    share = jnp.maximum(1, -(-beam // jnp.maximum(parents, 1)))

    def pick(i, carry):
        costs, children, new = carry
        flat = jnp.argmin(costs)
        parent, c = flat // costs.shape[1], flat % costs.shape[1]
        cost = costs[parent, c]
        ok = jnp.isfinite(cost)
        children = children.at[parent].add(1)
        kind = state.kind[parent].at[s].set(cand_kind[c])
        direction = state.direction[parent].at[s].set(cand_dir[c])
        rung = state.rung[parent].at[s].set(cand_rung[c])
        # Suppress every addition whose rig lies within one basin of the picked rig (itself included).
        chosen = jnp.arange(kind.shape[0]) <= s

        def covered(kinds_x, dirs_x, rungs_x):  # (..., ) each light (kind, dir, rung) near a picked light
            return jnp.any(near(kinds_x[..., None], dirs_x[..., None, :], rungs_x[..., None], kind, direction,
                                rung) & chosen, axis=-1)
        parent_near = jnp.all(covered(state.kind, state.direction, state.rung) | ~filled, axis=1)  # (B,)
        candidate_near = covered(cand_kind, cand_dir, cand_rung)  # (C,)
        costs = jnp.where(parent_near[:, None] & candidate_near[None, :], jnp.inf, costs)
        costs = jnp.where((children >= share)[:, None], jnp.inf, costs)
        material = state.material[parent]
        image = candidate_image(c, material)
        remaining = state.remaining[parent].at[cand_kind[c]].add(-1)
        element = (material, remaining, kind, direction, rung,
                   state.images[parent].at[..., s].set(image), jnp.where(ok, cost, jnp.inf))
        new = jax.tree_util.tree_map(lambda store, value: store.at[i].set(value), new, element)
        return costs, children, new

    # (every element is written by a pick: unfilled ones with an infinite cost)
    new = jax.tree_util.tree_map(lambda x: jnp.zeros((beam,) + x.shape[1:], x.dtype),
                                 (state.material, state.remaining, state.kind, state.direction, state.rung,
                                  state.images, state.cost))
    _, _, new = fixed_loop(0, beam, pick, (costs, jnp.zeros(costs.shape[0], jnp.int32), new))
    return _Beam(*new)

def _take(tree, index):
    return jax.tree_util.tree_map(lambda x: x[index], tree)


def exchange_pairs(kinds: tuple[str, ...]) -> tuple[tuple[int, int], ...]:
    """The pairs ``(i, j)``, ``i < j``, of a rig's lights that `exchange_moves` swaps (static): lights of
    different kinds, and two point or two area lights, whose fixed attributes (attenuation; size, normal and
    samples) can differ. Two directional lights have nothing to exchange."""
    return tuple((i, j) for i in range(len(kinds)) for j in range(i + 1, len(kinds))
                 if kinds[i] != kinds[j] or kinds[i] in ("point", "area"))


def _same_fixed_attributes(a, b) -> jnp.ndarray:
    """Whether two lights of one positioned kind have the same fixed attributes (swapping their places then
    only relabels them). Jit-able."""
    if isinstance(a, PointLight):
        return jnp.all(a.attenuation == b.attenuation)
    return jnp.asarray(a.samples_per_side == b.samples_per_side) & jnp.all(a.size == b.size) \
        & jnp.all(a.normal == b.normal)


def exchange_moves(problem: Problem, rig: LightRig, material: Material, fit_ambient: bool
                   ) -> tuple[LightRig, jnp.ndarray]:
    """Starts that exchange the places of two lights in a fitted ``rig``: per pair of `exchange_pairs`, the
    rig with light ``i`` moved to light ``j``'s direction from the object center and ``j`` to ``i``'s, each
    keeping its own fixed attributes, and closed-form intensities of every light (`solve_intensities`).
    Between two positioned lights the positions are exchanged; a positioned light that takes a directional
    light's place goes to the rung of `DISTANCE_LADDER` whose closed-form cost is lowest. A swap of two
    lights of one kind with the same fixed attributes only relabels them: its cost is ``inf`` (not solved).

    Why: a rig's kinds are known but not which light plays which part, and a fit can settle with the parts
    dealt wrong: a point or area light run out to a hundred radii does a directional light's work (far
    lights look parallel) while the directional light, left with no part, sits dim in a corner; or a point
    and an area light each take the other's place; or two area lights of different sizes and orientations
    each sit at the other's place (seen: the randomized recovery suite's scene 293, 0.15 degrees from the
    true directions and its chi-square 287 above the true rig's, reported adequate). Each is a local minimum
    the solver cannot leave (the lights would have to pass through each other), and the search, which places
    lights on the grid one at a time, does not see it. Exchanging the two is one step to the right basin.
    Where it falls short: where the wrong deal also merged two true lights into one (two area lights 15
    degrees apart covered by one, the other doing the directional light's work), the exchanged light must
    also be moved to the merged pair, which takes a search over its place, not a swap.

    Returns:
        the moved rigs stacked ``(M,)`` for the ``M`` pairs, and their closed-form costs ``(M,)``. Jit-able.
    """
    dtype = problem.observed.dtype
    center, ladder = problem.center, jnp.asarray(DISTANCE_LADDER, dtype) * problem.length_scale
    toward = jnp.stack([unit_direction_toward(light, center) for light in rig.lights])  # (K, 3)
    distance = jnp.stack([jnp.zeros((), dtype) if light.kind == "directional" else _distance(light, center)
                          for light in rig.lights])  # (K,) (unused for directional lights)
    # Every option (pair, rung) as per-light directions and distances, so one vmapped solve scores them all:
    # a positioned light that takes a directional light's place at each rung, two positioned lights once.
    directions, distances, first, relabel = [], [], [], []
    for i, j in exchange_pairs(rig.kinds):
        swap = np.arange(len(rig.lights))
        swap[[i, j]] = j, i
        first.append(len(directions))
        same = rig.kinds[i] == rig.kinds[j]
        relabel.append(_same_fixed_attributes(rig.lights[i], rig.lights[j]) if same else jnp.asarray(False))
        if "directional" in (rig.kinds[i], rig.kinds[j]):
            for r in range(len(DISTANCE_LADDER)):
                directions.append(toward[swap])
                distances.append(distance[swap].at[np.array([i, j])].set(ladder[r]))
        else:
            directions.append(toward[swap])
            distances.append(distance[swap])
    directions, distances = jnp.stack(directions), jnp.stack(distances)  # (options, K, 3), (options, K)

    def placed(direction, distance):
        lights = [place_light(light, direction[k], distance[k], center) for k, light in enumerate(rig.lights)]
        return solve_intensities(problem, LightRig(lights, rig.ambient, rig.environment), material,
                                 fit_ambient)

    options, costs = jax.vmap(placed)(directions, distances)
    bounds = first + [costs.shape[0]]
    best = jnp.stack([start + jnp.argmin(costs[start:end])
                      for start, end in zip(bounds[:-1], bounds[1:], strict=True)])
    return _take(options, best), jnp.where(jnp.stack(relabel), jnp.inf, costs[best])


def _distance(light, center: jnp.ndarray) -> jnp.ndarray:
    """Distance of a positioned light from ``center``."""
    return jnp.linalg.norm((light.position if isinstance(light, PointLight) else light.center) - center)


def _beam_rigs(problem: Problem, template: LightRig, materials: Material, state: _Beam, kinds, distinct_kinds,
               fit_ambient: bool, scan_shininess: int):
    """The beam's rigs in the template's light order (the ``r``-th light of a kind is the ``r``-th one of
    that kind the search chose), their materials (the best ``scan_shininess`` at `_best_shininess`), with
    closed-form intensities and costs from the residuals themselves."""
    ladder = jnp.asarray(DISTANCE_LADDER, problem.observed.dtype)
    lights = []
    for index, light in enumerate(template.lights):
        rank = kinds[:index].count(kinds[index])
        is_kind = state.kind == distinct_kinds.index(kinds[index])  # (B, K)
        slot = jnp.argmax(is_kind & (jnp.cumsum(is_kind, axis=1) - 1 == rank), axis=1)  # (B,)
        direction = jnp.take_along_axis(state.direction, slot[:, None, None], axis=1)[:, 0]
        rung = jnp.take_along_axis(state.rung, slot[:, None], axis=1)[:, 0]
        lights.append(jax.vmap(lambda d, r, light=light: place_light(
            light, safe_normalize(d), ladder[r] * problem.length_scale, problem.center))(direction, rung))
    beam = state.cost.shape[0]
    ambient, environment = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (beam,) + x.shape),
                                                  (template.ambient, template.environment))
    starts = _take(materials, state.material)
    geometry = LightRig(lights, ambient, environment)
    rigs, cost = jax.vmap(lambda rig, material: solve_intensities(problem, rig, material, fit_ambient))(
        geometry, starts)
    cost = jnp.where(jnp.isfinite(state.cost), cost, jnp.inf)
    if scan_shininess:
        top = jnp.argsort(cost)[:min(scan_shininess, beam)]
        scanned = jax.vmap(lambda rig, material: _best_shininess(problem, rig, material, fit_ambient))(
            _take(geometry, top), _take(starts, top))
        rigs, cost, starts = jax.tree_util.tree_map(
            lambda all_, best: all_.at[top].set(jnp.where(
                jnp.isfinite(cost[top]).reshape((-1,) + (1,) * (best.ndim - 1)), best, all_[top])),
            (rigs, cost, starts), scanned)
    return rigs, starts, cost


def _best_shininess(problem: Problem, rig: LightRig, material: Material, fit_ambient: bool):
    """``rig``'s closed-form intensities and cost at the best of ``material``'s shininess and
    `SHININESS_SCAN`, and that material (its own on ties)."""
    own = material.shininess
    shininess = jnp.concatenate([own[None], jnp.asarray(SHININESS_SCAN, own.dtype)])
    rigs, costs = jax.vmap(lambda n: solve_intensities(
        problem, rig, eqx.tree_at(lambda m: m.shininess, material, n), fit_ambient))(shininess)
    best = jnp.argmin(costs)
    return _take(rigs, best), costs[best], eqx.tree_at(lambda m: m.shininess, material, shininess[best])


def basis_images(problem: Problem, rig: LightRig, material: Material) -> jnp.ndarray:
    """``(P, 3, K + 1)`` exposed model images of each light at unit intensity, and the ambient term (at unit
    ambient intensity; zeros when the effects trace no ambient) last."""
    columns = []
    for index, light in enumerate(rig.lights):
        unit = eqx.tree_at(lambda li: li.intensity, light, jnp.ones_like(light.intensity))
        columns.append(shade_light(problem.gbuffer, unit, material, problem.effects, index))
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
    # (3, K+1 [+E] + 1, P): the weighted columns and the target, the pixel axis minor, so that the products
    # over pixels are one batched matrix product (see `search_starts`).
    rows = jnp.moveaxis(jnp.concatenate([basis, target[..., None]], axis=-1) * w[..., None], 0, -1)
    products = jnp.einsum("ckp,clp->ckl", rows, rows)
    gram, rhs = products[:, :-1, :-1], products[:, :-1, -1]
    signed = np.arange(basis.shape[-1]) >= clamped
    solution = nonnegative_solve(gram, rhs, signed=signed)  # (3, K[+1][+E]): environment columns signed
    model = jnp.einsum("pck,ck->pc", basis, solution) + fixed_ambient
    cost = 0.5 * jnp.sum(((model - problem.observed) * w) ** 2)
    cost = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
    lights = [eqx.tree_at(lambda li: li.intensity, light, solution[:, index])
              for index, light in enumerate(rig.lights)]
    ambient = AmbientLight(solution[:, clamped - 1]) if fit_ambient else rig.ambient
    environment = None if rig.environment is None else SHLight(solution[:, clamped:].T)
    return LightRig(lights, ambient, environment), cost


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
