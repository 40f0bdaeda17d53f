"""Batch fitting: many independent captures per compiled, ``vmap``-ped solve, sharded across devices.

``fit_batch`` groups problems of the same static shape (same rig kinds, effects, mesh size and precision;
pixel counts padded up to a bucket with zero-weight pixels), solves each group as one jit-compiled,
``vmap``-ped program and returns one `FitResult` per problem, in input order. Failures are per element:
optimistix runs with ``throw=False`` and every member keeps its own status, so one bad capture never fails the
batch.

A vmapped while-loop runs until its slowest member converges. Members are therefore grouped by pixel bucket
(which also bounds padding waste) and the step cap ``FitOptions.max_steps`` bounds the slowest; the
``steps`` of each result are its own.

**Devices.** With several local devices the batch axis is sharded over a 1-D `jax.sharding.Mesh` named
``"batch"`` (`NamedSharding` with ``PartitionSpec("batch")``); the group is padded to a multiple of the
device count. Across hosts, start every process with ``jax.distributed.initialize()`` (JAX's own runtime:
coordinator address, process count and id from the launcher or environment), give each process its own
slice of the captures and call `fit_batch` there: the local devices of each host work on its slice.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh as DeviceMesh
from jax.sharding import NamedSharding, PartitionSpec

from lightfit import init as initial
from lightfit.fit import (
    FitOptions,
    _solve_one,
    capture_noise,
    capture_observations,
    capture_settings,
    jacobi_scaled,
    prepare,
)
from lightfit.params import FreeParameters, Parameterization
from lightfit.problem import Problem, build_problem, model_values
from lightfit.result import FitResult
from lightfit.scene import LightRig
from lightfit.sensor import NoiseModel
from lightfit.uncertainty import assess

# Pixel counts are padded to a multiple of this, so captures of similar size share a compiled program.
PIXEL_BUCKET = 1024


def padded_size(num_pixels: int, bucket: int = PIXEL_BUCKET) -> int:
    return -(-num_pixels // bucket) * bucket


def pad_pixels(problem: Problem, size: int) -> Problem:
    """``problem`` with its pixel axis padded to ``size`` by zero-weight copies of its first pixel."""
    extra = size - problem.num_pixels
    if extra < 0:
        raise ValueError(f"pad_pixels: problem has {problem.num_pixels} pixels, more than {size}")
    if extra == 0:
        return problem

    def pad(x):
        return jnp.concatenate([x, jnp.repeat(x[:1], extra, axis=0)])

    gbuffer = problem.gbuffer
    per_pixel = (gbuffer.mask, gbuffer.depth, gbuffer.triangle_id, gbuffer.barycentrics, gbuffer.vertex_ids,
                 gbuffer.front_facing, gbuffer.surface, problem.observed, problem.view_index)
    padded = jax.tree_util.tree_map(pad, per_pixel)
    problem = eqx.tree_at(lambda p: (p.gbuffer.mask, p.gbuffer.depth, p.gbuffer.triangle_id, p.gbuffer.barycentrics,
                                     p.gbuffer.vertex_ids, p.gbuffer.front_facing, p.gbuffer.surface, p.observed,
                                     p.view_index), problem, padded)
    weights = jnp.concatenate([problem.weights, jnp.zeros((extra, 3), problem.weights.dtype)])
    return problem.with_weights(weights)


def stack(trees):
    """Stack pytrees of equal structure along a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def unstack(tree, index: int):
    return jax.tree_util.tree_map(lambda x: x[index], tree)


def _solve_scaled(problem: Problem, param: Parameterization, options: FitOptions):
    param = jacobi_scaled(problem, param, options)
    theta, cost, status, steps = _solve_one(problem, param, options)
    return param, theta, cost, status, steps


@functools.partial(jax.jit, static_argnames=("options",))
def solve_many(problems: Problem, params: Parameterization, options: FitOptions):
    """Independent solves of a stacked batch of problems, each from its own anchor (leading axes).

    Returns per member: the scaled parameterization, ``theta``, cost, status index and steps.
    """
    return jax.vmap(_solve_scaled, in_axes=(0, 0, None))(problems, params, options)


def _solve_group(problems: list[Problem], anchors: list[Parameterization], size: int, options: FitOptions,
                 devices) -> tuple:
    """Pad, stack (filling up to a multiple of the device count), shard and solve one group; host arrays of
    the real members only."""
    batch = [pad_pixels(problem, size) for problem in problems]
    params = list(anchors)
    filler = (-len(batch)) % len(devices) if len(devices) > 1 else 0  # an even split across devices
    batch += [batch[0]] * filler
    params += [params[0]] * filler
    sharding = batch_sharding(len(batch), devices)
    out = solve_many(shard_batch(stack(batch), sharding), shard_batch(stack(params), sharding), options)
    return tuple(jax.tree_util.tree_map(lambda x: np.asarray(x)[:len(problems)], item) for item in jax.device_get(out))


def batch_sharding(batch_size: int, devices=None) -> NamedSharding | None:
    """A sharding of the leading (batch) axis over ``devices`` (default: all local devices), or ``None``
    with a single device or a batch that does not divide evenly."""
    devices = jax.local_devices() if devices is None else list(devices)
    if len(devices) < 2 or batch_size % len(devices):
        return None
    return NamedSharding(DeviceMesh(np.asarray(devices), ("batch",)), PartitionSpec("batch"))


def shard_batch(tree, sharding: NamedSharding | None):
    """Place every leaf of a stacked pytree with its leading axis split by ``sharding``."""
    if sharding is None:
        return tree
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


def _group_key(problem: Problem, free: FreeParameters) -> tuple:
    """Problems with equal keys stack into one program: same structure and, once padded, same shapes."""
    shapes = jax.eval_shape(functools.partial(pad_pixels, size=padded_size(problem.num_pixels)), problem)
    leaves, treedef = jax.tree_util.tree_flatten(shapes)
    return treedef, tuple((leaf.shape, str(leaf.dtype)) for leaf in leaves), free


@dataclasses.dataclass(frozen=True)
class BatchStats:
    """How a batch was run: groups (compiled programs), padded pixel fraction, devices, wall times."""

    groups: int
    members: int
    padding_fraction: float
    devices: int
    init_s: float
    solve_s: float
    assess_s: float


def initial_anchor(problem: Problem, free: FreeParameters, options: FitOptions,
                   initial_rig: LightRig | None) -> Parameterization:
    """The best closed-form start (or the given rig) as an anchored parameterization."""
    if initial_rig is not None:
        return Parameterization.anchored(initial_rig, problem.material, free, problem.length_scale)
    candidates = initial.candidate_rigs(problem, free.kinds, count=options.n_candidates, seed=options.seed)
    (rig, material, _), = initial.best_starts(problem, candidates, [problem.material], free.ambient, 1)
    return Parameterization.anchored(rig, material, free, problem.length_scale)


def fit_batch(problems: list[Problem], free: FreeParameters | list[FreeParameters], *,
              options: FitOptions = FitOptions(), initial_rigs: list[LightRig | None] | None = None,
              devices=None, assess_results: bool = True, progress=None,
              noises: list[NoiseModel | None] | None = None) -> tuple[list[FitResult | None], BatchStats]:
    """Fit many independent problems, grouped by static shape, each group one vmapped solve.

    Args:
        problems: built problems (`lightfit.build_problem`), one per capture (or per image).
        free: the free parameters, one for all or one per problem.
        options: solver settings (``n_starts`` is 1 per member here: the best closed-form start).
        initial_rigs: optional per-problem starting rigs.
        devices: devices to shard each group's batch axis over (default all local devices).
        assess_results: compute covariance and flags per member (skip for pure throughput).
        progress: optional ``callback(done, total)`` after each member is assessed.
        noises: per-problem noise models; with shot noise (and ``options.reweight``) the weights are recomputed
            at each member's fitted model and the group is solved again, as `lightfit.fit_problem` does.

    Returns:
        Results in input order (``None`` for members not assessed) and `BatchStats`.
    """
    count = len(problems)
    problems = list(problems)
    frees = list(free) if isinstance(free, (list, tuple)) else [free] * count
    noises = list(noises) if noises is not None else [None] * count
    initial_rigs = list(initial_rigs) if initial_rigs is not None else [None] * count
    devices = jax.local_devices() if devices is None else list(devices)

    start = time.perf_counter()
    anchors = [initial_anchor(p, f, options, r) for p, f, r in zip(problems, frees, initial_rigs)]
    init_s = time.perf_counter() - start

    groups: dict[tuple, list[int]] = {}
    for index, (problem, f) in enumerate(zip(problems, frees)):
        groups.setdefault(_group_key(problem, f), []).append(index)

    solved: dict[int, tuple] = {}
    padded_pixels = real_pixels = 0
    start = time.perf_counter()
    for members in groups.values():
        size = padded_size(max(problems[i].num_pixels for i in members))
        real_pixels += sum(problems[i].num_pixels for i in members)
        padded_pixels += size * len(members)
        out = _solve_group([problems[i] for i in members], [anchors[i] for i in members], size, options, devices)
        reweight = [i for i in members if options.reweight and noises[i] is not None and noises[i].gain > 0]
        if reweight:  # shot noise depends on the signal: weights from the fitted model, then solve again
            steps_before = {i: int(out[4][members.index(i)]) for i in members}
            anchors_again = []
            for position, index in enumerate(members):
                param = jax.tree_util.tree_map(jnp.asarray, unstack(out[0], position))
                rig, material = param.unpack(jnp.asarray(out[1][position]))
                if index in reweight:
                    model = model_values(problems[index], rig, material)
                    problems[index] = problems[index].with_weights(1.0 / jnp.sqrt(noises[index].linear_variance(model)))
                anchors_again.append(Parameterization.anchored(rig, material, frees[index], problems[index].length_scale))
            out = _solve_group([problems[i] for i in members], anchors_again, size, options, devices)
            out = out[:4] + (out[4] + np.asarray([steps_before[i] for i in members]),)
        for position, index in enumerate(members):
            solved[index] = tuple(unstack(item, position) for item in out)
    solve_s = time.perf_counter() - start

    results: list[FitResult | None] = [None] * count
    start = time.perf_counter()
    share = (init_s + solve_s) / max(count, 1)  # each member's time_s: its share of init + solve, + its assessment
    if assess_results:
        for done, index in enumerate(range(count), start=1):
            param, theta, _, status, steps = solved[index]
            param = jax.tree_util.tree_map(jnp.asarray, param)
            rig, material = param.unpack(jnp.asarray(theta))
            results[index] = assess(problems[index], frees[index], rig, material, options=options,
                                    status_index=int(status), steps=int(steps), starts=1,
                                    start_time=time.perf_counter() - share)
            if progress is not None:
                progress(done, count)
    assess_s = time.perf_counter() - start
    stats = BatchStats(groups=len(groups), members=count,
                       padding_fraction=1.0 - real_pixels / max(padded_pixels, 1), devices=len(devices),
                       init_s=init_s, solve_s=solve_s, assess_s=assess_s)
    return results, stats


def fit_per_image(capture, settings: dict, *, options: FitOptions = FitOptions()) -> list[FitResult]:
    """One independent fit per image of a capture, solved as one batch (see `fit_batch`)."""
    effects, free, held = prepare(capture.mesh, capture.material, **settings)
    noise = capture_noise(capture)
    problems = [build_problem(capture.mesh, capture.material, [observation], effects, capture.sensor, noise,
                              pixel_fraction=options.pixel_fraction, seed=options.seed)[0]
                for observation in capture_observations(capture)]
    initial_rigs = [settings["initial_rig"]] * len(problems)
    results, _ = fit_batch(problems, free, options=options, initial_rigs=initial_rigs,
                           noises=[noise] * len(problems))
    return [dataclasses.replace(result, held=held + result.held) for result in results]


def fit_captures(captures, *, kinds=None, options: FitOptions = FitOptions(), devices=None, progress=None
                 ) -> list[FitResult | Exception]:
    """Fit many captures, one shared rig each, batched by static shape. A capture that cannot be set up
    (bad input) yields its exception in its place; the others are still fitted."""
    outcomes: list[FitResult | Exception | None] = [None] * len(captures)
    problems, frees, helds, rigs, noises, positions = [], [], [], [], [], []
    for position, capture in enumerate(captures):
        try:
            settings = capture_settings(capture, kinds)
            effects, free, held = prepare(capture.mesh, capture.material, **settings)
            problem, _ = build_problem(capture.mesh, capture.material, capture_observations(capture), effects,
                                       capture.sensor, capture_noise(capture),
                                       pixel_fraction=options.pixel_fraction, seed=options.seed)
        except ValueError as error:  # InvalidSceneError and CaptureError are ValueErrors
            outcomes[position] = error
            continue
        problems.append(problem)
        frees.append(free)
        helds.append(held)
        rigs.append(settings["initial_rig"])
        noises.append(capture_noise(capture))
        positions.append(position)
    if problems:
        results, _ = fit_batch(problems, frees, options=options, initial_rigs=rigs, devices=devices,
                               progress=progress, noises=noises)
        for position, held, result in zip(positions, helds, results):
            outcomes[position] = dataclasses.replace(result, held=held + result.held)
    return outcomes
