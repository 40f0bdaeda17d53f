"""Fitting entry points: a capture, observations, one built problem or many, all through the one engine.

``fit`` (a capture folder), ``fit_observations`` (photos and cameras), ``fit_problem`` (a built `Problem`)
and ``fit_batch`` / ``fit_captures`` (many) build the same per-member inputs (`lightfit.engine.EngineInput`:
the problem, a template rig, whether it is a user's start, the noise calibration) and run them through
the engine (`lightfit.engine.fit_member`): a single fit is a batch of one, so every path shares one start
construction, one re-weighting and one template handling. Members are grouped by static structure (light
kinds, effects, free parameters, precision, pixel bucket); each group is one compiled, vmapped program
(`lightfit.engine.fit_program`: its batch padded to a power of two, and sharded over the given devices; a
group of one member on one device is `lightfit.engine.fit_one`, the same function given the member
unstacked), and the host turns the numbers into `FitResult` words.

**Devices.** With several local devices a group's batch is split evenly across them
(`lightfit.engine.fit_on_devices`: each device fits its own members, no communication; with the default
solver one program compiled once for all of them). Across hosts, start
every process with ``jax.distributed.initialize()``, give each process its own slice of the captures and
call `fit_batch` there.

**Failures stay per member.** optimistix runs with ``throw=False`` and every member keeps its own status; a
group whose program raises is re-run member by member, and a member that still raises gets its exception in
place of a result, so one bad capture never costs the others.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lightfit.compiler import jit
from lightfit.effects import Effects, shadows_for
from lightfit.engine import EngineInput, NoiseParameters, fit_on_devices, fit_one
from lightfit.numerics import chi2_quantile_999
from lightfit.options import FitOptions
from lightfit.params import FreeParameters, Parameterization
from lightfit.problem import (
    Observation,
    Problem,
    build_problem,
    model_values,
    residuals_and_jacobian,
    whiten,
    whitened,
)
from lightfit.result import FitResult
from lightfit.scene import (
    DEFAULT_AREA_SAMPLES,
    LIGHT_KINDS,
    MAX_AREA_SAMPLES,
    AmbientLight,
    AreaLight,
    DirectionalLight,
    InvalidSceneError,
    LightRig,
    Material,
    Mesh,
    PointLight,
    SHLight,
)
from lightfit.sensor import NoiseModel, Sensor
from lightfit.shading import shade_light
from lightfit.shadows import boundary_mask, rig_visibility
from lightfit.uncertainty import result_from_output

# ------------------------------------------------------------------------------------------ set-up


def free_parameters(kinds, *, ambient: bool = True, shininess: bool = True, ks: bool = False,
                    albedo_scale: bool = False, effects: Effects) -> tuple[FreeParameters, tuple[str, ...]]:
    """The free parameters a fit can support with these effects, and what is held and why (in words).

    With an SH environment (``effects.environment``) its coefficients are free and the constant ambient is
    not: the ambient is the environment's band 0 (one gauge), held at its initial value (zero unless the
    capture gives one)."""
    kinds = tuple(kinds)
    for index, kind in enumerate(kinds):
        if kind not in LIGHT_KINDS:
            raise InvalidSceneError(f"rig.lights[{index}].kind: unknown light kind {kind!r}; "
                                    f"expected one of {sorted(LIGHT_KINDS)}")
    held = []
    if effects.environment is not None:
        held.append("ambient.intensity: not fitted separately (gauge: the constant ambient is the SH "
                    "environment's band 0, environment.L[0,0]); held at its initial value")
        ambient = False
    if shininess and not effects.specular:
        held.append("material.shininess: held (ks = 0, no specular term): shininess is not identifiable")
        shininess = False
    if ks and not effects.specular:
        held.append("material.ks_scale: held (ks = 0, no specular term)")
        ks = False
    free = FreeParameters(kinds, ambient=ambient, shininess=shininess, ks=ks, albedo_scale=albedo_scale,
                          environment=effects.environment)
    if free.held_intensity is not None:
        held.append(f"lights[{free.held_intensity}].intensity: held at its initial value (gauge: with the "
                    "albedo scale free only albedo x intensity is identifiable)")
    return free, tuple(held)


def prepare(mesh: Mesh | None, material: Material, *, kinds=None, initial_rig: LightRig | None = None,
            ambient: bool = True, fit_shininess: bool = True, fit_ks: bool = False,
            fit_albedo_scale: bool = False, shading: str = "pixel", specular_model: str = "phong",
            specular: bool | None = None, shadows: bool | None = None, environment: int | None = None
            ) -> tuple[Effects, FreeParameters, tuple[str, ...]]:
    """The effects to trace, the free parameters and what is held (in words) for a fit of this rig: the one
    place where both are derived for a fit. ``mesh`` is ``None`` for geometry without one (a normal map:
    constant albedo, no cast shadows). ``shadows`` forces cast shadows on/off (default: on for a
    non-convex mesh or several objects, `lightfit.effects.shadows_for`). ``environment`` is the SH order (0,
    1, 2) of an environment to fit, or ``None`` (default: the initial rig's, if any); with one the ambient is
    not free (see `free_parameters`)."""
    if kinds is None:
        if initial_rig is None:
            raise InvalidSceneError("fit: give the light kinds to fit (kinds=...) or an initial_rig")
        kinds = initial_rig.kinds
    kinds = tuple(kinds)
    if initial_rig is not None and initial_rig.kinds != kinds:
        raise InvalidSceneError(f"fit: initial_rig has lights {initial_rig.kinds}, kinds says {kinds}")
    if specular is None:
        specular = bool(np.any(np.asarray(material.ks) > 0)) or fit_ks
    if environment is None and initial_rig is not None:
        environment = initial_rig.environment_order
    if initial_rig is not None and initial_rig.environment_order != environment:
        raise InvalidSceneError(f"fit: initial_rig's SH environment has order "
                                f"{initial_rig.environment_order}, environment says {environment}")
    fixed_ambient = initial_rig is not None and bool(np.any(np.asarray(initial_rig.ambient.intensity) > 0))
    if environment is not None:
        ambient_traced = fixed_ambient  # the ambient is held (gauge): traced only when it is not zero
    else:
        ambient_traced = ambient or fixed_ambient
    effects = Effects(light_kinds=kinds, ambient=ambient_traced, specular=specular,
                      specular_model=specular_model, shading=shading,
                      albedo="constant" if mesh is None else mesh.albedo_source,
                      shadows=False if mesh is None else shadows_for(mesh, shadows), environment=environment)
    free, held = free_parameters(kinds, ambient=ambient, shininess=fit_shininess, ks=fit_ks,
                                 albedo_scale=fit_albedo_scale, effects=effects)
    return effects, free, held


def default_light(kind: str, samples_per_side: int = DEFAULT_AREA_SAMPLES):
    """A template light of ``kind`` with the defaults a fit holds when nothing else is known: inverse-square
    fall-off for point lights; a 1 x 1 area light facing the object (zero normal) with
    ``samples_per_side``."""
    if kind == "directional":
        return DirectionalLight((0.0, 0.0, 1.0))
    if kind == "point":
        return PointLight((0.0, 0.0, 0.0))
    if kind == "area":
        return AreaLight(center=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 0.0), size=(1.0, 1.0),
                         samples_per_side=samples_per_side)
    raise InvalidSceneError(f"unknown light kind {kind!r}; expected one of {sorted(LIGHT_KINDS)}")


def template_rig(kinds, *, initial_rig: LightRig | None = None, templates: tuple | None = None,
                 environment: int | None = None) -> LightRig:
    """The engine's template for a rig of ``kinds``: the initial rig when given (its geometry is then the
    first start), else per light ``templates[i]`` (a light whose fixed attributes are kept) or
    `default_light`; the ambient is the initial rig's (held when the ambient is not free) or zero; an SH
    environment of order ``environment`` (zero coefficients: the closed form solves them) when given."""
    kinds = tuple(kinds)
    if initial_rig is not None:
        if initial_rig.environment_order != environment:
            raise InvalidSceneError(f"fit: initial_rig's SH environment has order "
                                    f"{initial_rig.environment_order}, the fit expects {environment}")
        return initial_rig
    templates = tuple(templates) if templates is not None else (None,) * len(kinds)
    if len(templates) != len(kinds):
        raise InvalidSceneError(f"fit: {len(templates)} light templates for {len(kinds)} lights")
    lights = []
    for index, (kind, template) in enumerate(zip(kinds, templates, strict=True)):
        if template is not None and template.kind != kind:
            raise InvalidSceneError(f"fit: lights[{index}] is {kind}, its template is {template.kind}")
        lights.append(template if template is not None else default_light(kind))
    return LightRig(lights, AmbientLight(0.0), None if environment is None else SHLight.zeros(environment))


def engine_input(problem: Problem, free: FreeParameters, *, initial_rig: LightRig | None = None,
                 templates: tuple | None = None, noise: NoiseModel | None = None) -> EngineInput:
    """One member's engine input.

    Raises:
        InvalidSceneError: the problem traces cast shadows but its surface carries no visibility (the
            visibility depends on the lights: `fit_shadowed` computes it round by round).
    """
    if problem.effects.shadows and problem.gbuffer.surface.visibility is None:
        raise InvalidSceneError("fit: the problem traces cast shadows (a non-convex mesh or several objects) "
                                "but carries no visibility; fit it with lightfit.fitting.fit_shadowed(mesh, "
                                "problem, ...) (lf.fit and lf.fit_observations do), or build it with "
                                "shadows off")
    dtype = problem.observed.dtype
    if initial_rig is None and (templates is None or all(t is None for t in templates)):
        rig = _default_template(tuple(free.kinds), free.environment, np.dtype(dtype))
    else:
        rig = _host_floats(template_rig(free.kinds, initial_rig=initial_rig, templates=templates,
                                        environment=free.environment), dtype)
    return EngineInput(problem, rig, np.asarray(initial_rig is not None), NoiseParameters.of(noise, dtype))


def _host_floats(tree, dtype):
    """Float leaves as host arrays (NumPy) of ``dtype``: the program's call transfers them with the problem,
    no eager dispatch per leaf."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x, dtype) if np.issubdtype(_dtype_of(x), np.floating)
                                  else x, tree)


@functools.lru_cache(maxsize=64)
def _default_template(kinds: tuple[str, ...], environment: int | None, dtype: np.dtype) -> LightRig:
    """`template_rig` of ``kinds`` without a guess or templates, as host arrays: the same for every member of
    a batch, so made once (building lights dispatches a few device operations per leaf: ~0.5 ms a member on
    a CPU, more on a GPU). Modules are immutable: sharing one is safe."""
    return _host_floats(template_rig(kinds, environment=environment), dtype)


# ------------------------------------------------------------------------------------------ batches


@dataclasses.dataclass(frozen=True)
class BatchStats:
    """How a batch was run: groups (compiled programs), members, padded pixel fraction, devices, wall times
    (``solve_s``: the compiled programs, compilation included; ``assess_s``: the host's words)."""

    groups: int
    members: int
    padding_fraction: float
    devices: int
    solve_s: float
    assess_s: float


def _group_key(member: EngineInput, free: FreeParameters) -> tuple:
    """Members with equal keys stack into one program: same structure and shapes."""
    leaves, treedef = jax.tree_util.tree_flatten(member)
    return treedef, tuple((np.shape(leaf), str(_dtype_of(leaf))) for leaf in leaves), free


def _dtype_of(x) -> np.dtype:
    """A leaf's dtype without converting it (a JAX array stays on its device)."""
    return np.dtype(x.dtype) if hasattr(x, "dtype") else np.dtype(jnp.result_type(x))


def _batch_size(count: int, devices: int) -> int:
    """Members padded to a power of two (and a multiple of the device count), so batch sizes compile once."""
    size = 1 << max(count - 1, 0).bit_length()
    return -(-size // devices) * devices


@jax.jit  # data movement only: no use for lightfit's compiler options or its program store
def _stack(members: list[EngineInput]) -> EngineInput:
    """The members stacked along a new leading axis, in one dispatch (``jnp.stack`` leaf by leaf dispatches
    once per member and leaf: 45 vs 6 ms for 64 members of 64², 2-core CPU)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *members)


@functools.partial(jax.jit, static_argnames=("count",))  # data movement only, as `_stack`
def _unstack(tree, count: int) -> list:
    """The first ``count`` members of a stacked tree, each its own tree of device arrays, in one dispatch
    (putting host copies back on the device cost ~0.7 ms a member on a 2-core CPU, most of the words)."""
    return [jax.tree_util.tree_map(lambda x, i=i: x[i], tree) for i in range(count)]


def _run_group(members: list[EngineInput], free: FreeParameters, options: FitOptions, devices) -> dict:
    """One compiled call for a group: host NumPy leaves of the real members' `EngineOutput`, their centers,
    and each member's solution ``(rig, material)`` as device arrays (for its `FitResult`)."""
    size = _batch_size(len(members), len(devices))
    if size == 1:  # a batch of one: the member as it is (stacking it would dispatch once per leaf)
        device_out = fit_one(members[0], free, options.for_engine())  # (with a batch axis of 1)
    else:
        padded = members + [members[0]] * (size - len(members))
        device_out = fit_on_devices(_stack(padded), free, options.for_engine(), devices)
    solutions = _unstack((device_out.rig, device_out.material), size)[:len(members)]
    out = jax.tree_util.tree_map(lambda x: np.asarray(x)[:len(members)], jax.device_get(device_out))
    return dict(out=out, centers=[np.asarray(m.problem.center) for m in members], solutions=solutions)


def fit_batch(problems: list[Problem], free: FreeParameters | list[FreeParameters], *,
              options: FitOptions = FitOptions(), initial_rigs: list[LightRig | None] | None = None,
              templates: list[tuple | None] | None = None, noises: list[NoiseModel | None] | None = None,
              helds: list[tuple[str, ...]] | None = None, devices=None, progress=None, _area_round: int = 0,
              _search_round: int = 0) -> tuple[list[FitResult | Exception], BatchStats]:
    """Fit many independent problems, grouped by static structure, each group one compiled vmapped program.

    Args:
        problems: built problems (`lightfit.build_problem`), one per capture (or per image).
        free: the free parameters, one for all or one per problem.
        options: solver settings (the same for all; ``n_starts``, re-weighting and history as in a single
            fit).
        initial_rigs: optional per-problem starting rigs.
        templates: optional per-problem light templates (see `template_rig`).
        noises: per-problem noise models (re-weighting with shot noise; all fits are whitened by the problem's
            own weights).
        helds: per-problem "held" words to carry into the results.
        devices: devices to shard each group's batch axis over (default all local devices).
        progress: optional ``callback(done, total)`` after each member's result is made.

    Returns:
        One `FitResult` per problem in input order (or the exception that member raised), and `BatchStats`.
    """
    count = len(problems)
    frees = list(free) if isinstance(free, (list, tuple)) else [free] * count
    initial_rigs = list(initial_rigs) if initial_rigs is not None else [None] * count
    templates = list(templates) if templates is not None else [None] * count
    noises = list(noises) if noises is not None else [None] * count
    helds = list(helds) if helds is not None else [()] * count
    devices = jax.local_devices() if devices is None else list(devices)
    outcomes: list = [None] * count
    groups: dict[tuple, list[int]] = {}
    members: dict[int, EngineInput] = {}
    for index in range(count):
        try:
            members[index] = engine_input(problems[index], frees[index], initial_rig=initial_rigs[index],
                                          templates=templates[index], noise=noises[index])
        except ValueError as error:  # InvalidSceneError and CaptureError are ValueErrors
            outcomes[index] = error
            continue
        groups.setdefault(_group_key(members[index], frees[index]), []).append(index)

    numbers: dict[int, tuple[dict, float]] = {}
    solve_start = time.perf_counter()
    for indices in groups.values():
        started = time.perf_counter()
        try:
            runs = [(indices, _run_group([members[i] for i in indices], frees[indices[0]], options, devices))]
        except Exception as error:  # a program that raises is re-run member by member: the others get results
            if len(indices) == 1:
                outcomes[indices[0]] = error
                continue
            runs = []
            for index in indices:
                try:
                    runs.append(([index], _run_group([members[index]], frees[index], options, devices)))
                except Exception as error:  # noqa: BLE001 -- reported in the member's place
                    outcomes[index] = error
        share = (time.perf_counter() - started) / max(len(indices), 1)
        for run_indices, run in runs:
            for position, index in enumerate(run_indices):
                leaves = jax.tree_util.tree_map(lambda x, at=position: x[at], run["out"])
                numbers[index] = (dict(vars(leaves), center=run["centers"][position],
                                       solution=run["solutions"][position]), share)
    solve_s = time.perf_counter() - solve_start

    assess_start = time.perf_counter()
    done = 0
    for index in range(count):
        if index in numbers:
            started = time.perf_counter()
            values, share = numbers[index]
            problem = problems[index]
            try:
                result = result_from_output(values, frees[index], options=options,
                                            noise_known=problem.noise_known,
                                            precision=str(np.dtype(problem.observed.dtype)), time_s=0.0,
                                            held=tuple(helds[index]))
                outcomes[index] = dataclasses.replace(result, time_s=share + time.perf_counter() - started)
            except Exception as error:  # noqa: BLE001 -- one member's words must not cost the others
                outcomes[index] = error
        done += 1
        if progress is not None:
            progress(done, count)
    padded = sum(problems[i].num_pixels for i in members)
    used = sum(problems[i].num_used for i in members)
    stats = BatchStats(groups=len(groups), members=count, padding_fraction=1.0 - used / max(padded, 1),
                       devices=len(devices), solve_s=solve_s, assess_s=time.perf_counter() - assess_start)
    if _search_round == 0:
        outcomes = _turned_searches(outcomes, problems, frees, options, initial_rigs, templates, noises,
                                    helds, devices)
    outcomes = _refine_area_grids(outcomes, problems, frees, options, noises, helds, devices, _area_round)
    return outcomes, stats


# ------------------------------------------------------------------------------------------ searches again

# `FitOptions.search_turns`: a fit without a guess that is not a success is fitted again with the search's
# direction grid turned (``FitOptions.seed`` + 1, + 2, ...: the Fibonacci set turned about the camera-side
# axis, so its directions fall between the first grid's), each time while it still fails. Of the 8 convex
# scenes of the recovery draw that missed the global basin at seed 0, 5 reached it at seed 1 and all 8 at
# seed 2 on a 16-core Xeon; with these turns 7 of 8 did on the 2-core EPYC (the machines' rounding differs;
# `benchmarks/results/recovery_cpu-s21.md`). A light whose basin one grid straddles is found by another.
# Each turn is its own compiled program (the grid is static): a failing fit pays its compilation.


def _turned_searches(outcomes: list, problems: list[Problem], frees: list[FreeParameters],
                     options: FitOptions, initial_rigs: list, templates: list, noises: list, helds: list,
                     devices) -> list:
    """`fit_batch`'s step after the engine: members fitted without a guess (and without cast shadows, whose
    fits have their own second attempt, `fit_shadowed`) that are not a success are fitted again with the
    search's grid turned, up to ``options.search_turns`` times while they still fail; each keeps the better
    of its fits (`_better_attempt`) and says so in its ``held`` words."""
    for turn in range(1, options.search_turns + 1):
        failing = [index for index, outcome in enumerate(outcomes)
                   if isinstance(outcome, FitResult) and not outcome.success and initial_rigs[index] is None
                   and not problems[index].effects.shadows]
        if not failing:
            break
        # (the kept fits' area-light grids are refined after all turns, `_refine_area_grids`)
        turned = dataclasses.replace(options, seed=options.seed + turn, area_grid_bias=None)
        again, _ = fit_batch([problems[i] for i in failing], [frees[i] for i in failing], options=turned,
                             templates=[templates[i] for i in failing], noises=[noises[i] for i in failing],
                             helds=[helds[i] for i in failing], devices=devices, _search_round=turn)
        for index, retry in zip(failing, again, strict=True):
            if isinstance(retry, FitResult):
                outcomes[index] = _better_attempt(outcomes[index], retry, f"grid turned (seed {turned.seed})")
    return outcomes


def _better_attempt(first: FitResult, second: FitResult, how: str) -> FitResult:
    """Of two fits of one problem (the same rows), the one to keep, with words in its ``held``: a success,
    unless the other's chi-square is lower by more than the 99.9% quantile (of a chi-square with as many
    degrees of freedom as parameters): that basin contradicts it, and neither is a success; else the lower
    chi-square."""
    result, take_second = _kept_attempt(first, second, first.chi2, second.chi2, "")
    words = (f"search: fitted again with the {how} after '{first.status}': the "
             f"{'second' if take_second else 'first'} is kept (chi-square {second.chi2:.6g} against "
             f"{first.chi2:.6g})",)
    return dataclasses.replace(result, held=tuple(result.held) + words, time_s=first.time_s + second.time_s)


def _kept_attempt(first: FitResult, second: FitResult, first_chi2: float, second_chi2: float, where: str
                  ) -> tuple[FitResult, bool]:
    """Which of two fits of one problem to keep, given chi-squares comparable between them (``where``: on
    which rows, in words, or empty), and whether it is the second (`_better_attempt`'s rule)."""
    margin = float(chi2_quantile_999(len(second.names)))
    take_second = second_chi2 < first_chi2
    if second.success != first.success:  # the success, unless the other basin beats it clearly
        take_second = (second_chi2 <= first_chi2 + margin) if second.success \
            else (first_chi2 > second_chi2 + margin)
    result, kept, other = (second, second_chi2, first_chi2) if take_second \
        else (first, first_chi2, second_chi2)
    if result.success and kept > other + margin:
        result = dataclasses.replace(result, success=False, status=(
            f"inadequate: another basin (another attempt) reaches a chi-square {kept - other:.4g} "
            f"lower{where} (more than the 99.9% quantile, {margin:.4g})"))
    return result, take_second


# ------------------------------------------------------------------------------------------ area-light grids

# An area light is shaded as a grid of point samples (the midpoint rule; its error falls as 1 / n^2 with n
# samples per side). The capture states a grid for a 0.5% irradiance error
# (`lightfit.scene.area_samples_for`), which with many pixels is a bias of several standard errors (the area
# light at 512²: 5, `benchmarks/results/accuracy_vs_time_cpu-s20.md`). After a fit the grid's bias on the
# fitted parameters is estimated (`area_grid_bias`); above ``FitOptions.area_grid_bias`` standard errors
# (when set: the check and its refits cost time) the fit is solved again from its solution on a finer grid,
# at most `AREA_GRID_ROUNDS` times.
AREA_GRID_ROUNDS = 2


def with_area_grid(rig: LightRig, scale: float) -> LightRig:
    """``rig`` with every area light's ``samples_per_side`` multiplied by ``scale`` (rounded up, at most
    `MAX_AREA_SAMPLES`)."""
    lights = []
    for light in rig.lights:
        if isinstance(light, AreaLight):
            n = int(np.ceil(light.samples_per_side * scale))
            light = AreaLight(light.center, light.normal, light.size, light.intensity,
                              samples_per_side=int(min(max(n, 1), MAX_AREA_SAMPLES)))
        lights.append(light)
    return LightRig(lights, rig.ambient, rig.environment)


@functools.partial(jit, static_argnames=("free",))
def area_grid_bias(problem: Problem, free: FreeParameters, coarse: LightRig, fine: LightRig,
                   material: Material) -> jax.Array:
    """The largest ``|bias| / standard error`` over the fitted parameters that ``coarse``'s area-light
    grids cause at the solution ``coarse``, ``material``, against ``fine`` (the same rig on finer grids).

    The midpoint rule's error falls as ``1 / n^2``: the coarse model's error is about ``4/3 (m_fine -
    m_coarse)`` on grids twice as fine (Richardson). Its whitened image ``e`` moves the least-squares
    solution by ``(J^T J)^+ J^T e`` (linearized at the solution), against the standard errors ``sqrt(diag
    (J^T J)^+)`` (known noise; the ratio does not depend on the noise's scale)."""
    param = Parameterization.anchored(coarse, material, free, problem.length_scale)
    residual, jacobian = residuals_and_jacobian(param.zeros(), problem, param)
    error = 4.0 / 3.0 * (whitened(problem, model_values(problem, fine, material), None, 0.0) - residual)
    inverse = jnp.linalg.pinv(jacobian.T @ jacobian, rtol=1e-7, hermitian=True)
    std = jnp.sqrt(jnp.maximum(jnp.diagonal(inverse), 0.0))
    shift = inverse @ (jacobian.T @ error)
    return jnp.max(jnp.where(std > 0, jnp.abs(shift) / jnp.where(std > 0, std, 1.0), 0.0))


def _grid_words(rig: LightRig, bias: float, short: bool) -> str:
    """The ``held`` words of a checked area-light grid; ``short``: still above the asked limit."""
    sides = sorted({light.samples_per_side for light in rig.lights if isinstance(light, AreaLight)})
    grid = "/".join(f"{n}x{n}" for n in sides)
    if short:
        return (f"area light grid: {grid} samples, as fine as the fit refines it; its quadrature still moves "
                f"the fitted parameters by up to {bias:.2g} standard errors")
    return f"area light grid: {grid} samples (its quadrature moves no fitted parameter by more than " \
           f"{bias:.2g} standard errors)"


def _refine_area_grids(outcomes: list, problems: list[Problem], frees: list[FreeParameters],
                       options: FitOptions, noises: list, helds: list, devices, area_round: int) -> list:
    """`fit_batch`'s last step with ``options.area_grid_bias`` set: each fitted member with area lights (and
    no cast shadows: their visibility is traced on the grid) whose grid biases it by more than that many
    standard errors is solved again from its solution on a grid refined by the 1 / n^2 law; every checked
    member's ``held`` words say the grid and its bias."""
    limit = options.area_grid_bias
    if limit is None:
        return outcomes
    again: dict[int, LightRig] = {}
    for index, outcome in enumerate(outcomes):
        if not isinstance(outcome, FitResult) or "area" not in frees[index].kinds \
                or problems[index].effects.shadows or not np.all(np.isfinite(outcome.values)):
            continue
        rig = outcome.rig
        try:
            bias = float(area_grid_bias(problems[index], frees[index], rig, with_area_grid(rig, 2.0),
                                        outcome.material))
        except Exception:  # noqa: BLE001 -- the check is advice: a fit keeps its result without it
            continue
        sides = [light.samples_per_side for light in rig.lights if isinstance(light, AreaLight)]
        capped = all(n >= MAX_AREA_SAMPLES for n in sides)
        if bias > limit and not capped and area_round < AREA_GRID_ROUNDS:
            again[index] = with_area_grid(rig, max(np.sqrt(bias / limit), 1.25))
        else:
            outcomes[index] = dataclasses.replace(outcome, held=outcome.held + (
                _grid_words(rig, bias, bias > limit),))
    if not again:
        return outcomes
    order = sorted(again)
    refined, _ = fit_batch([problems[i] for i in order], [frees[i] for i in order], options=options,
                           initial_rigs=[again[i] for i in order], noises=[noises[i] for i in order],
                           helds=[helds[i] for i in order], devices=devices, _area_round=area_round + 1)
    for index, result in zip(order, refined, strict=True):
        if isinstance(result, FitResult):
            outcomes[index] = dataclasses.replace(result, time_s=outcomes[index].time_s + result.time_s)
    return outcomes


# ------------------------------------------------------------------------------------------ single fits


def fit_problem(problem: Problem, free: FreeParameters, *, options: FitOptions = FitOptions(),
                initial_rig: LightRig | None = None, noise: NoiseModel | None = None,
                templates: tuple | None = None, held: tuple[str, ...] = ()) -> FitResult:
    """Fit ``free`` parameters to a built `Problem`: a batch of one. See `fit_observations` for the arguments.

    Raises:
        whatever the engine raised for this problem (bad structure, a failing compilation).
    """
    start = time.perf_counter()
    (outcome,), _ = fit_batch([problem], free, options=options, initial_rigs=[initial_rig],
                              templates=[templates], noises=[noise], helds=[held])
    if isinstance(outcome, Exception):
        raise outcome
    return dataclasses.replace(outcome, time_s=time.perf_counter() - start)


def fit_observations(mesh: Mesh, material: Material, observations: list[Observation], *, kinds=None,
                     initial_rig: LightRig | None = None, sensor: Sensor | None = None,
                     noise: NoiseModel | None = None, ambient: bool = True, fit_shininess: bool = True,
                     fit_ks: bool = False, fit_albedo_scale: bool = False, shading: str = "pixel",
                     specular_model: str = "phong", options: FitOptions = FitOptions(),
                     specular: bool | None = None, templates: tuple | None = None,
                     environment: int | None = None) -> FitResult:
    """Fit one light rig shared by all ``observations`` (a joint multi-view fit).

    Args:
        mesh, material: the known object; ``material.shininess`` is the initial ``n`` when it is fitted.
        observations: photos with their cameras (`lightfit.problem.Observation`).
        kinds: light kinds to fit, e.g. ``("directional", "point")``; taken from ``initial_rig`` if omitted.
        initial_rig: a starting guess (its kinds define the rig); without it the closed-form init is used.
        sensor: exposure and encoding of the photos (default linear, exposure 1).
        noise: the camera's noise model; enables whitening (and calibrated error bars). Without one all
            residuals weigh 1 and error bars are scaled by the reduced chi-square.
        ambient, fit_shininess, fit_ks, fit_albedo_scale: what is free (see `FreeParameters`).
        shading, specular_model: as in `Effects`.
        options: solver settings.
        specular: force the specular term on/off (default: on when ``material.ks > 0`` or ``fit_ks``).
        templates: per light, a light (or ``None``) whose fixed attributes the fit keeps (point attenuation;
            area size, normal and samples); default the initial rig's lights.
        environment: SH order (0, 1 or 2) of an environment to fit with the lights (its 3 (order + 1)^2
            coefficients free, the constant ambient then not fitted: it is the band 0), or ``None``.
    """
    start = time.perf_counter()
    effects, free, held = prepare(mesh, material, kinds=kinds, initial_rig=initial_rig, ambient=ambient,
                                  fit_shininess=fit_shininess, fit_ks=fit_ks,
                                  fit_albedo_scale=fit_albedo_scale, shading=shading,
                                  specular_model=specular_model, specular=specular, shadows=options.shadows,
                                  environment=environment)
    sensor = Sensor() if sensor is None else sensor
    problem, _ = build_problem(mesh, material, observations, effects, sensor, noise,
                               pixel_fraction=options.pixel_fraction, seed=options.seed,
                               edge_band=options.edge_band)
    fitter = functools.partial(fit_shadowed, mesh) if effects.shadows else fit_problem
    result = fitter(problem, free, options=options, initial_rig=initial_rig, noise=noise,
                    templates=templates, held=held)
    return dataclasses.replace(result, time_s=time.perf_counter() - start)


# ------------------------------------------------------------------------------------------ shadows


def with_shadow_state(problem: Problem, visibility: tuple, keep: np.ndarray) -> Problem:
    """``problem`` with per-light visibility ``(P, S_k)`` on its pixels and only the rows ``keep`` counted
    (the others get ``valid`` False and weight 0: padding, and shadow-boundary pixels). ``visibility`` may
    be ``(pixel visibility, vertex visibility)`` for per-vertex shading (`shadow_state`)."""
    keep = np.asarray(keep, bool)
    dtype = problem.observed.dtype
    vertex = None
    if len(visibility) == 2 and isinstance(visibility[0], tuple):
        visibility, vertex = visibility
    weights = jnp.where(jnp.asarray(keep)[:, None], problem.weights, 0.0)
    problem = eqx.tree_at(lambda p: (p.gbuffer.surface.visibility, p.valid, p.weights), problem,
                          (tuple(jnp.asarray(v, dtype) for v in visibility), jnp.asarray(keep), weights),
                          is_leaf=lambda x: x is None)
    if vertex is not None:
        problem = eqx.tree_at(lambda p: p.gbuffer.vertex_surface.visibility, problem,
                              tuple(jnp.asarray(v, dtype) for v in vertex), is_leaf=lambda x: x is None)
    return problem


def shadow_state(mesh: Mesh, problem: Problem, rig: LightRig, valid: np.ndarray, margin_deg: float
                 ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Visibility of ``rig``'s lights ``(P, S_k)`` at the problem's real pixels (ones on padding) and the
    rows to keep: real pixels whose visibility does not flip within ``margin_deg`` (`boundary_mask`)."""
    surface = problem.gbuffer.surface
    rows = np.flatnonzero(valid)
    position = np.asarray(surface.position)[rows]
    normal = np.asarray(surface.normal)[rows]
    seen = rig_visibility(mesh, position, normal, rig)
    boundary = boundary_mask(mesh, position, normal, rig, seen, margin_deg=margin_deg)
    visibility = []
    for part in seen:
        full = np.ones((len(valid), part.shape[1]), part.dtype)
        full[rows] = part
        visibility.append(full)
    keep = np.zeros(len(valid), bool)
    keep[rows[~boundary]] = True
    if problem.effects.shading == "vertex":  # Gouraud: the vertices' visibility is what is shaded
        vertex = problem.gbuffer.vertex_surface
        return (tuple(visibility), rig_visibility(mesh, np.asarray(vertex.position),
                                                  np.asarray(vertex.normal), rig)), keep
    return tuple(visibility), keep


#: A pixel whose chi-square (3 channels) at a solution exceeds this, and which flipping one light's visibility
#: would explain better, is excluded from the next solve (`disputed_pixels`); ~1e-5 false alarms per pixel.
DISPUTE_CHI2 = 25.0


def disputed_pixels(problem: Problem, rig: LightRig, material: Material) -> np.ndarray:
    """``(P,)`` bool: pixels the photo says are misclassified: their chi-square at ``rig`` exceeds
    `DISPUTE_CHI2` and is lower with one (directional or point) light's visibility flipped. Such pixels sit
    in the band between the true and the current shadow edge, where a solve holding visibility fixed has no
    gradient to move the edge; left in, they pull the light toward a wrong, self-consistent lit set.
    (One compiled program per structure, `_disputed`: op by op, its ~100 small operations were each
    dispatched, and in a fresh process each looked up in the compilation cache, ~0.5 s a call.)"""
    return np.asarray(_disputed(problem, rig, material))


@jit
def _disputed(problem: Problem, rig: LightRig, material: Material) -> jax.Array:
    model = model_values(problem, rig, material)
    chi2 = jnp.sum(whiten(problem, model, None, 0.0) ** 2, axis=1)
    plain = dataclasses.replace(problem.effects, shadows=False)
    better = jnp.zeros(chi2.shape, bool)
    for index, light in enumerate(rig.lights):
        if light.kind == "area":
            continue  # soft shadows: no single flip to test
        unshadowed = problem.exposure * shade_light(problem.gbuffer, light, material, plain)
        seen = problem.gbuffer.surface.visibility[index]  # (P, 1)
        flipped = model + (1.0 - 2.0 * seen) * unshadowed
        better |= jnp.sum(whiten(problem, flipped, None, 0.0) ** 2, axis=1) < chi2
    return (chi2 > DISPUTE_CHI2) & better & problem.valid


def _pixel_part(visibility: tuple) -> tuple:
    return visibility[0] if len(visibility) == 2 and isinstance(visibility[0], tuple) else visibility


#: Distances (object radii) of the point lights whose shadows a second attempt's first round avoids
#: (`unshadowed_pixels`), with point or area lights in the rig: the near rungs of
#: `lightfit.init.DISTANCE_LADDER`, where a light's shadows differ most from a directional light's (the
#: far rungs cast nearly the directional candidates' shadows).
UNSHADOWED_RUNGS = (1.5, 2.5)
#: At most this many pixels are traced for `unshadowed_pixels` (evenly spaced among the real ones): the
#: rays are pixels x candidate lights, and a start needs no more pixels than the search scores.
UNSHADOWED_MAX_PIXELS = 4096
#: A second attempt runs only when its first round keeps at least this many pixels per fitted parameter.
UNSHADOWED_MIN_PIXELS_PER_PARAMETER = 10


def unshadowed_pixels(mesh: Mesh, problem: Problem, kinds: tuple[str, ...], count: int, seed: int = 0
                      ) -> np.ndarray:
    """``(P,)`` bool: real pixels of ``problem`` that no candidate light of the search shadows: directional
    lights toward the search's grid of ``count`` directions at ``seed`` (`lightfit.init.search_grid`) and,
    when ``kinds`` has point or area lights,
    point lights at `UNSHADOWED_RUNGS` radii toward the same directions (an area light by its center).
    On those pixels the shading without cast shadows is exact for every candidate rig the search scores,
    whatever the lights' visibility. At most `UNSHADOWED_MAX_PIXELS` of them are traced (evenly spaced);
    the others are left out. Host NumPy (ray casting, `lightfit.shadows.never_shadowed`)."""
    from lightfit.init import search_grid
    from lightfit.shadows import never_shadowed

    valid = np.asarray(problem.valid)
    real = np.flatnonzero(valid)
    traced = real[np.linspace(0, len(real) - 1, UNSHADOWED_MAX_PIXELS).astype(int)] \
        if len(real) > UNSHADOWED_MAX_PIXELS else real
    surface = problem.gbuffer.surface
    directions = np.asarray(search_grid(problem, count, seed), np.float64)
    lights = [DirectionalLight(direction=d) for d in directions]
    if any(kind in ("point", "area") for kind in kinds):
        center, radius = np.asarray(problem.center, np.float64), float(problem.length_scale)
        lights += [PointLight(position=center + rung * radius * d) for rung in UNSHADOWED_RUNGS
                   for d in directions]
    free = np.zeros(len(valid), bool)
    free[traced] = never_shadowed(mesh, np.asarray(surface.position)[traced],
                                  np.asarray(surface.normal)[traced], lights)
    return free


def _unit_visibility(problem: Problem, template: LightRig) -> tuple:
    """Every light fully visible at every pixel (and vertex, for per-vertex shading)."""
    count = np.shape(problem.valid)[0]
    samples = [light.samples_per_side ** 2 if light.kind == "area" else 1 for light in template.lights]
    visibility = tuple(np.ones((count, s)) for s in samples)
    if problem.effects.shading == "vertex":
        vertices = problem.gbuffer.vertex_surface.position.shape[0]
        visibility = (visibility, tuple(np.ones((vertices, s)) for s in samples))
    return visibility


def _shadow_rounds(mesh: Mesh, problem: Problem, free: FreeParameters, options: FitOptions, start,
                   visibility: tuple, keep: np.ndarray, fit_kwargs: dict, *, min_solves: int = 1
                   ) -> tuple[FitResult, int, np.ndarray, bool]:
    """`fit_shadowed`'s rounds from ``start`` (a rig or ``None``) with the first round's ``visibility`` and
    rows ``keep``: the last result, the solves run, the rows its solve used and whether the lit set was
    stable. At least ``min_solves`` solves run (a first round on a subset of the rows is followed by one on
    all of them, even where its own rows are stable)."""
    valid = np.asarray(problem.valid)
    stable = False
    solves = 0
    for _ in range(options.shadow_rounds):
        solves += 1
        current = with_shadow_state(problem, visibility, keep)
        result = fit_problem(current, free, options=options, initial_rig=start, **fit_kwargs)
        if not np.all(np.isfinite(result.values)):
            break
        new_visibility, new_keep = shadow_state(mesh, problem, result.rig, valid, options.shadow_margin_deg)
        disputed = disputed_pixels(with_shadow_state(problem, new_visibility, new_keep), result.rig,
                                   result.material) & new_keep
        changed = np.zeros(len(valid), bool)
        for old, new in zip(_pixel_part(visibility), _pixel_part(new_visibility), strict=True):
            changed |= np.any(old != new, axis=1)
        stable = not np.any(keep & (changed | disputed)) and solves >= min_solves
        if stable:
            break
        visibility, keep, start = new_visibility, new_keep & ~disputed, result.rig
    return result, solves, keep, stable


def fit_shadowed(mesh: Mesh, problem: Problem, free: FreeParameters, *, options: FitOptions = FitOptions(),
                 initial_rig: LightRig | None = None, noise: NoiseModel | None = None,
                 templates: tuple | None = None, held: tuple[str, ...] = ()) -> FitResult:
    """`fit_problem` with cast shadows: visibility is piecewise constant in the lights, so each solve holds
    it fixed and an outer loop recomputes it at the solved lights.

    Round 0 uses the initial rig's visibility (all lights fully visible without one); round ``k + 1``
    starts from round ``k``'s lights with the visibility (and boundary exclusion, see
    `lightfit.shadows.boundary_mask`) at them, less the pixels the photo contradicts (`disputed_pixels`).
    **Rule:** stop when the lit set is unchanged, i.e. no pixel a solve used has, at its solution, another
    visibility of any light sample, or is disputed; at most ``options.shadow_rounds`` solves. The result's
    ``held`` words say how many solves ran and how many pixels were excluded; a lit set still changing at the
    cap is flagged, and such a fit is not a success (`_unsettled`). Every solve is the same compiled program
    (same shapes: only visibility and weights change).

    **Second attempt.** Without an initial rig, round 0's search scores every candidate without shadows, so
    where the object shadows itself the true rig can score worse than a wrong one (it predicts light in the
    shadows), and the rounds then refine a wrong basin. When that fit is not a success, the rounds run again
    from a round 0 on only the pixels that no candidate light of the search shadows (`unshadowed_pixels`:
    there the search's scores are exact) and the better outcome is kept (`_second_attempt`: compared on the
    same pixels, each with its own visibility; a success unless the other basin is clearly lower). Of the 20
    shadowed recovery scenes (tori, one blob; 2-4 lights) that the first attempt left outside the global
    basin, 14 reached it this way (`benchmarks/results/recovery_cpu-s21.md`). It can still fail where those
    pixels do not tell the lights apart (a light that mostly lights the parts that can be shadowed).
    """
    if not problem.effects.shadows:
        raise InvalidSceneError("fit_shadowed: the problem's effects have shadows off")
    began = time.perf_counter()
    valid = np.asarray(problem.valid)
    template = template_rig(free.kinds, initial_rig=initial_rig, templates=templates)
    fit_kwargs = dict(noise=noise, templates=templates, held=held)
    if initial_rig is not None:
        visibility, keep = shadow_state(mesh, problem, initial_rig, valid, options.shadow_margin_deg)
    else:
        visibility, keep = _unit_visibility(problem, template), valid
    result, solves, keep, stable = _shadow_rounds(mesh, problem, free, options, initial_rig, visibility, keep,
                                                  fit_kwargs)
    result = _unsettled(result, solves, stable)
    second = ""
    if initial_rig is None and not result.success:
        result, keep, solves, second = _second_attempt(mesh, problem, free, options, template, fit_kwargs,
                                                       result, keep, solves)
    excluded = int(np.count_nonzero(valid & ~keep))
    words = (f"shadows: visibility held fixed per solve, {solves} solve(s); {excluded} pixels of "
             f"{int(valid.sum())} excluded (visibility flips within {options.shadow_margin_deg:g} deg, or "
             f"the photo contradicts it){second}",)
    return dataclasses.replace(result, held=tuple(result.held) + words, time_s=time.perf_counter() - began)


def _second_attempt(mesh: Mesh, problem: Problem, free: FreeParameters, options: FitOptions,
                    template: LightRig, fit_kwargs: dict, first: FitResult, first_keep: np.ndarray,
                    first_solves: int) -> tuple[FitResult, np.ndarray, int, str]:
    """`fit_shadowed`'s second attempt (its docstring) after ``first`` failed: the result kept, its rows,
    the solves of both attempts and the words for ``held``. The attempts are compared on the same pixels
    (`common_chi2`); a success whose chi-square there is above the other's by more than the 99.9% quantile
    (of a chi-square with as many degrees of freedom as parameters) is contradicted by that basin and is
    not kept as a success (recovery scene 45)."""
    rows = unshadowed_pixels(mesh, problem, free.kinds, options.n_candidates, options.seed)
    used = int(np.count_nonzero(rows))
    if used < UNSHADOWED_MIN_PIXELS_PER_PARAMETER * free.size:
        return first, first_keep, first_solves, (
            f"; no second attempt: only {used} pixels are unshadowed by every candidate light (fewer than "
            f"{UNSHADOWED_MIN_PIXELS_PER_PARAMETER} per fitted parameter)")
    second, solves, keep, stable = _shadow_rounds(mesh, problem, free, options, None,
                                                  _unit_visibility(problem, template), rows, fit_kwargs,
                                                  min_solves=min(2, options.shadow_rounds))
    second = _unsettled(second, solves, stable)
    first_chi2, second_chi2, common = common_chi2(mesh, problem, first, second, options.shadow_margin_deg)
    result, take_second = _kept_attempt(first, second, first_chi2, second_chi2,
                                        f" on the same {common} pixels")
    words = (f"; a second attempt ({solves} solve(s)) started on the {used} pixels no candidate light "
             f"shadows, after the first ({first_solves} solve(s)) ended '{first.status}': the "
             f"{'second' if take_second else 'first'} is kept (chi-square {second_chi2:.6g} against "
             f"{first_chi2:.6g} on the {common} pixels both keep)")
    return result, keep if take_second else first_keep, first_solves + solves, words


@jit
def _plain_chi2(problem: Problem, rig: LightRig, material: Material) -> jax.Array:
    """The chi-square of ``rig``/``material`` on ``problem``'s rows and weights (no robust loss)."""
    return jnp.sum(whitened(problem, model_values(problem, rig, material), None, 0.0) ** 2)


def common_chi2(mesh: Mesh, problem: Problem, first: FitResult, second: FitResult, margin_deg: float
                ) -> tuple[float, float, int]:
    """The plain chi-squares of two shadowed fits' solutions on the same rows, each shaded with its own
    lights' visibility, with the problem's weights (the same for both), and how many rows: the real pixels
    neither solution's shadow edges (visibility flipping within ``margin_deg``) leave out. Their own
    chi-squares are not comparable: each was taken on its own rows, without the pixels its own
    shadows disputed."""
    values = []
    scored = on_common_rows(mesh, problem, first.rig, second.rig, margin_deg)
    for on_rows, result in zip(scored, (first, second), strict=True):
        chi2 = float(_plain_chi2(on_rows, result.rig, result.material))
        values.append(chi2 if np.isfinite(chi2) else float("inf"))  # a non-finite solution loses
    return values[0], values[1], int(np.count_nonzero(np.asarray(scored[0].valid)))


def on_common_rows(mesh: Mesh, problem: Problem, first: LightRig, second: LightRig, margin_deg: float
                   ) -> tuple[Problem, Problem]:
    """``problem`` twice, shaded with ``first``'s and with ``second``'s lights' visibility, on the same rows:
    the real pixels where neither rig's visibility flips within ``margin_deg`` (`shadow_state`). Visibility
    is binary, so a pixel on a shadow edge that a tiny move flips adds its whole lit intensity to a
    chi-square: scoring two rigs on all pixels, or each on its own rows, compares neither fairly."""
    valid = np.asarray(problem.valid)
    first_visibility, first_keep = shadow_state(mesh, problem, first, valid, margin_deg)
    second_visibility, second_keep = shadow_state(mesh, problem, second, valid, margin_deg)
    keep = first_keep & second_keep
    return (with_shadow_state(problem, first_visibility, keep),
            with_shadow_state(problem, second_visibility, keep))


def _unsettled(result: FitResult, solves: int, stable: bool) -> FitResult:
    """``result`` of `_shadow_rounds` with the verdict on its lit set: when it still changed at the last
    solve, that solve's visibility is not its own solution's, and the rounds alternate between states; such a
    fit is flagged and is not a success (recovery scene 45: a torus with four lights, a rig 126 deg off whose
    reduced chi-square of 1.02 passed, with its lit set still changing after six solves)."""
    if stable:
        return result
    flags = tuple(result.flags) + (f"shadows: the lit set still changed after {solves} solve(s) "
                                   "(shadow_rounds)",)
    if not result.success:
        return dataclasses.replace(result, flags=flags)
    status = (f"inadequate: the lit set of the cast shadows still changed after {solves} solve(s) "
              "(shadow_rounds): the solution's own visibility was never fitted")
    return dataclasses.replace(result, flags=flags, status=status, success=False)


# ------------------------------------------------------------------------------------------ captures


def capture_noise(capture) -> NoiseModel | None:
    """The capture's noise model when it is calibrated (shot or read noise given), else ``None``."""
    noise = capture.noise
    return noise if noise.gain > 0 or noise.read_sigma > 0 else None


def capture_settings(capture, kinds=None) -> dict:
    """Keyword arguments of `fit_observations` / `prepare` that a capture folder specifies."""
    kinds = tuple(kinds) if kinds is not None else tuple(capture.rig_kinds)
    same_rig = kinds == tuple(capture.rig_kinds)
    return dict(kinds=kinds, initial_rig=capture.initial_rig if same_rig else None, ambient=capture.ambient,
                fit_shininess=capture.fit_shininess, fit_ks=capture.fit_ks,
                fit_albedo_scale=capture.fit_albedo_scale, shading=capture.shading,
                specular_model=capture.specular_model, environment=capture.environment)


def capture_templates(capture, kinds=None) -> tuple | None:
    """Per light of the capture's rig, its initial guess or a template with the capture's fixed attributes
    (an area light's ``samples_per_side``); ``None`` when ``kinds`` overrides the capture's rig."""
    kinds = tuple(kinds) if kinds is not None else tuple(capture.rig_kinds)
    if kinds != tuple(capture.rig_kinds):
        return None
    return tuple(spec.init if spec.init is not None else default_light(spec.kind, spec.samples_per_side)
                 for spec in capture.rig_spec)


def capture_geometry(capture):
    """The capture's normal-map `GBuffer` ``(H, W)`` (shared by its views), or ``None`` for a mesh capture
    (each view is rasterized)."""
    return None if capture.normal_map is None else capture.normal_map.gbuffer()


def capture_observations(capture) -> list[Observation]:
    return [Observation(view.camera, view.pixels, view.mask, view.saturated, view.name)
            for view in capture.views]


def _capture_members(capture, kinds, options: FitOptions, per_image: bool):
    """The problems and per-member settings of one capture (one shared rig, or one per image)."""
    if capture.per_image_lights and not per_image:
        raise InvalidSceneError(
            f"{capture.root}: rig.per_image: every image has its own light; fit it with "
            "lightfit.photometric.fit_capture_per_image (shared material), or per_image=True / --per-image "
            "(independent fits)")
    settings = capture_settings(capture, kinds)
    shadows = options.shadows if options.shadows is not None else capture.shadows
    effects, free, held = prepare(capture.mesh, capture.material, shadows=shadows, **settings)
    noise = capture_noise(capture)
    observations = capture_observations(capture)
    groups = [[view] for view in observations] if per_image else [observations]
    geometry = capture_geometry(capture)
    problems = [build_problem(capture.mesh, capture.material, group, effects, capture.sensor, noise,
                              pixel_fraction=options.pixel_fraction, seed=options.seed,
                              edge_band=options.edge_band,
                              gbuffers=None if geometry is None else [geometry] * len(group))[0]
                for group in groups]
    member = dict(free=free, initial_rig=settings["initial_rig"], templates=capture_templates(capture, kinds),
                  noise=noise, held=held, mesh=capture.mesh if effects.shadows else None)
    return problems, member


def fit_captures(captures, *, kinds=None, options: FitOptions = FitOptions(), per_image: bool = False,
                 devices=None, progress=None) -> list:
    """Fit many captures (one shared rig each, or one per image), batched by static structure. A capture
    that cannot be set up (bad input) yields its exception in its place; the others are still fitted.

    Returns:
        Per capture: a `FitResult` (a list of them, one per image, with ``per_image``) or an exception.
    """
    if isinstance(kinds, str) and kinds == "auto":  # one selection per capture (each is several fits)
        outcomes = []
        for capture in captures:
            try:
                outcomes.append(fit(capture, kinds="auto", options=options, per_image=per_image))
            except ValueError as error:
                outcomes.append(error)
        return outcomes
    outcomes: list = [None] * len(captures)
    problems, settings, owners = [], [], []
    for position, capture in enumerate(captures):
        try:
            members, member = _capture_members(capture, kinds, options, per_image)
        except ValueError as error:  # InvalidSceneError and CaptureError are ValueErrors
            outcomes[position] = error
            continue
        problems.extend(members)
        settings.extend([member] * len(members))
        owners.extend([position] * len(members))
    shadowed = [i for i, s in enumerate(settings) if s["mesh"] is not None]
    if shadowed:  # an outer loop per member around the same program (visibility is recomputed between solves)
        results = [None] * len(problems)
        for i in shadowed:
            s = settings[i]
            try:
                results[i] = fit_shadowed(s["mesh"], problems[i], s["free"], options=options,
                                          initial_rig=s["initial_rig"], noise=s["noise"],
                                          templates=s["templates"], held=s["held"])
            except Exception as error:  # noqa: BLE001 -- reported in the member's place
                results[i] = error
        rest = [i for i in range(len(problems)) if settings[i]["mesh"] is None]
        if rest:
            batch, _ = fit_batch([problems[i] for i in rest], [settings[i]["free"] for i in rest],
                                 options=options, initial_rigs=[settings[i]["initial_rig"] for i in rest],
                                 templates=[settings[i]["templates"] for i in rest],
                                 noises=[settings[i]["noise"] for i in rest],
                                 helds=[settings[i]["held"] for i in rest], devices=devices)
            for i, result in zip(rest, batch, strict=True):
                results[i] = result
        _collect(outcomes, owners, results, per_image)
    elif problems:
        results, _ = fit_batch(problems, [s["free"] for s in settings], options=options,
                               initial_rigs=[s["initial_rig"] for s in settings],
                               templates=[s["templates"] for s in settings],
                               noises=[s["noise"] for s in settings],
                               helds=[s["held"] for s in settings], devices=devices, progress=progress)
        _collect(outcomes, owners, results, per_image)
    return outcomes


def _collect(outcomes: list, owners: list, results: list, per_image: bool) -> None:
    for position in sorted(set(owners)):
        mine = [result for owner, result in zip(owners, results, strict=True) if owner == position]
        failed = next((result for result in mine if isinstance(result, Exception)), None)
        outcomes[position] = mine if per_image else mine[0]
        if failed is not None and not per_image:
            outcomes[position] = failed


#: Light kinds `choose_rig` tries by default. (An area light is told from a point light only close to the
#: object: ask for it by name.)
AUTO_KINDS = ("directional", "point")
#: The most lights `choose_rig` adds by default.
AUTO_MAX_LIGHTS = 4
_KIND_ORDER = {"directional": 0, "point": 1, "area": 2}


def choose_rig(capture, *, options: FitOptions = FitOptions(), kinds: tuple[str, ...] = AUTO_KINDS,
               max_lights: int = AUTO_MAX_LIGHTS) -> FitResult:
    """Choose how many lights, and of which kinds, the data support, and fit that rig (``kinds="auto"``).

    Forward selection by likelihood ratio: each round fits the current rig plus one light of every kind in
    ``kinds`` (whole fits, no guess) and keeps the best; that light is kept when it lowers the chi-square by
    more than the 99.9% point of a chi-square with as many degrees of freedom as the light adds (2 for a
    direction or 3 for a position, and 3 intensities), counted in noise units with a noise model and in
    units of the larger rig's reduced chi-square without one (an F-like test). The first light is always
    kept. Selection stops at the first light that is not detected or at ``max_lights``; the result's
    ``rig_evidence`` says, in words, what each added light gained and why the next was not added.

    Cost: up to ``max_lights * len(kinds)`` whole fits (each new rig structure compiles once).
    """
    if max_lights < 1 or not kinds:
        raise InvalidSceneError("fit: choose_rig needs max_lights >= 1 and at least one light kind")
    for kind in kinds:
        if kind not in LIGHT_KINDS:
            raise InvalidSceneError(f"fit: unknown light kind {kind!r}; expected one of "
                                    f"{sorted(LIGHT_KINDS)}")
    evidence: list[str] = []
    current: tuple[str, ...] = ()
    best: FitResult | None = None
    while len(current) < max_lights:
        trials = []
        for kind in kinds:
            trial_kinds = tuple(sorted(current + (kind,), key=_KIND_ORDER.get))
            trials.append((kind, fit(capture, kinds=trial_kinds, options=options)))
        kind, trial = min(trials, key=lambda item: item[1].chi2)
        number = len(current) + 1
        if best is None:
            evidence.append(f"light {number} ({kind}): kept (a rig has at least one light); chi-square "
                            f"{trial.chi2:.6g}")
        else:
            scale = 1.0 if trial.noise_known else max(trial.reduced_chi2, 1e-30)
            gain = (best.chi2 - trial.chi2) / scale
            dof = 5 if kind == "directional" else 6
            limit = float(chi2_quantile_999(dof))
            units = "" if trial.noise_known else " (in units of the reduced chi-square)"
            if not gain > limit:
                evidence.append(f"light {number} not detected: the best addition ({kind}) lowers chi-square "
                                f"by {gain:.3g}{units}, below {limit:.3g}, the 99.9% point for its {dof} "
                                f"parameters; the rig keeps {len(current)} light(s)")
                break
            evidence.append(f"light {number} ({kind}): kept, chi-square {best.chi2:.6g} -> {trial.chi2:.6g} "
                            f"(gain {gain:.3g}{units} > {limit:.3g})")
        current, best = tuple(trial.rig.kinds), trial
    else:
        evidence.append(f"stopped at the maximum of {max_lights} light(s)")
    return dataclasses.replace(best, rig_evidence=tuple(evidence))


def fit(capture, *, kinds=None, options: FitOptions = FitOptions(), per_image: bool = False):
    """Fit a `lightfit.capture.Capture`: one rig shared by all its images, or with ``per_image=True`` one
    independent fit per image, solved together as a batch (a list of results, in image order).

    ``kinds`` overrides the capture's rig kinds (its initial guesses are then not used); ``"auto"`` chooses
    the number and kinds of lights from the data (`choose_rig`; not with ``per_image``).

    Raises:
        the exception of a fit that failed (bad input raises `ValueError` subclasses naming the field).
    """
    start = time.perf_counter()
    if isinstance(kinds, str) and kinds == "auto":
        if per_image:
            raise InvalidSceneError("fit: kinds='auto' chooses one rig per capture; it cannot be used with "
                                    "per_image")
        return dataclasses.replace(choose_rig(capture, options=options), time_s=time.perf_counter() - start)
    (outcome,) = fit_captures([capture], kinds=kinds, options=options, per_image=per_image)
    if isinstance(outcome, Exception):
        raise outcome
    if per_image:
        failed = next((result for result in outcome if isinstance(result, Exception)), None)
        if failed is not None:
            raise failed
        return outcome
    return dataclasses.replace(outcome, time_s=time.perf_counter() - start)
