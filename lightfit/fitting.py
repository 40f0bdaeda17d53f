"""Fitting entry points: a capture, observations, one built problem or many, all through the one engine.

``fit`` (a capture folder), ``fit_observations`` (photos and cameras), ``fit_problem`` (a built `Problem`)
and ``fit_batch`` / ``fit_captures`` (many) build the same per-member inputs (`lightfit.engine.EngineInput`:
the problem, a template rig, whether it is a user's start, the noise calibration) and run them through
`lightfit.engine.fit_program`: a single fit is a batch of one, so every path shares one start construction,
one re-weighting and one template handling. Members are grouped by static structure (light kinds, effects,
free parameters, precision, pixel bucket); each group is one compiled, vmapped program (its batch padded to a
power of two, and sharded over the given devices), and the host turns the numbers into `FitResult` words.

**Devices.** With several local devices a group's batch is split evenly across them
(`lightfit.engine.fit_on_devices`: each device fits its own members, no communication). Across hosts, start
every process with ``jax.distributed.initialize()``, give each process its own slice of the captures and
call `fit_batch` there.

**Failures stay per member.** optimistix runs with ``throw=False`` and every member keeps its own status; a
group whose program raises is re-run member by member, and a member that still raises gets its exception in
place of a result, so one bad capture never costs the others.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from lightfit.effects import Effects
from lightfit.engine import EngineInput, NoiseParameters, fit_on_devices
from lightfit.options import FitOptions
from lightfit.params import FreeParameters
from lightfit.problem import Observation, Problem, build_problem
from lightfit.result import FitResult
from lightfit.scene import (
    DEFAULT_AREA_SAMPLES,
    LIGHT_KINDS,
    AmbientLight,
    AreaLight,
    DirectionalLight,
    InvalidSceneError,
    LightRig,
    Material,
    Mesh,
    PointLight,
)
from lightfit.sensor import NoiseModel, Sensor
from lightfit.uncertainty import result_from_output

# ------------------------------------------------------------------------------------------ set-up


def free_parameters(kinds, *, ambient: bool = True, shininess: bool = True, ks: bool = False,
                    albedo_scale: bool = False, effects: Effects) -> tuple[FreeParameters, tuple[str, ...]]:
    """The free parameters a fit can support with these effects, and what is held and why (in words)."""
    kinds = tuple(kinds)
    for index, kind in enumerate(kinds):
        if kind not in LIGHT_KINDS:
            raise InvalidSceneError(f"rig.lights[{index}].kind: unknown light kind {kind!r}; "
                                    f"expected one of {sorted(LIGHT_KINDS)}")
    held = []
    if shininess and not effects.specular:
        held.append("material.shininess: held (ks = 0, no specular term): shininess is not identifiable")
        shininess = False
    if ks and not effects.specular:
        held.append("material.ks_scale: held (ks = 0, no specular term)")
        ks = False
    free = FreeParameters(kinds, ambient=ambient, shininess=shininess, ks=ks, albedo_scale=albedo_scale)
    if free.held_intensity is not None:
        held.append(f"lights[{free.held_intensity}].intensity: held at its initial value (gauge: with the "
                    "albedo scale free only albedo x intensity is identifiable)")
    return free, tuple(held)


def prepare(mesh: Mesh | None, material: Material, *, kinds=None, initial_rig: LightRig | None = None,
            ambient: bool = True, fit_shininess: bool = True, fit_ks: bool = False,
            fit_albedo_scale: bool = False, shading: str = "pixel", specular_model: str = "phong",
            specular: bool | None = None
            ) -> tuple[Effects, FreeParameters, tuple[str, ...]]:
    """The effects to trace, the free parameters and what is held (in words) for a fit of this rig: the one
    place where both are derived for a fit. ``mesh`` is ``None`` for geometry without one (a normal map:
    constant albedo)."""
    if kinds is None:
        if initial_rig is None:
            raise InvalidSceneError("fit: give the light kinds to fit (kinds=...) or an initial_rig")
        kinds = initial_rig.kinds
    kinds = tuple(kinds)
    if initial_rig is not None and initial_rig.kinds != kinds:
        raise InvalidSceneError(f"fit: initial_rig has lights {initial_rig.kinds}, kinds says {kinds}")
    if specular is None:
        specular = bool(np.any(np.asarray(material.ks) > 0)) or fit_ks
    fixed_ambient = initial_rig is not None and bool(np.any(np.asarray(initial_rig.ambient.intensity) > 0))
    effects = Effects(light_kinds=kinds, ambient=ambient or fixed_ambient, specular=specular,
                      specular_model=specular_model, shading=shading,
                      albedo="constant" if mesh is None else mesh.albedo_source)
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


def template_rig(kinds, *, initial_rig: LightRig | None = None, templates: tuple | None = None) -> LightRig:
    """The engine's template for a rig of ``kinds``: the initial rig when given (its geometry is then the
    first start), else per light ``templates[i]`` (a light whose fixed attributes are kept) or
    `default_light`; the ambient is the initial rig's (held when the ambient is not free) or zero."""
    kinds = tuple(kinds)
    if initial_rig is not None:
        return initial_rig
    templates = tuple(templates) if templates is not None else (None,) * len(kinds)
    if len(templates) != len(kinds):
        raise InvalidSceneError(f"fit: {len(templates)} light templates for {len(kinds)} lights")
    lights = []
    for index, (kind, template) in enumerate(zip(kinds, templates, strict=True)):
        if template is not None and template.kind != kind:
            raise InvalidSceneError(f"fit: lights[{index}] is {kind}, its template is {template.kind}")
        lights.append(template if template is not None else default_light(kind))
    return LightRig(lights, AmbientLight(0.0))


def engine_input(problem: Problem, free: FreeParameters, *, initial_rig: LightRig | None = None,
                 templates: tuple | None = None, noise: NoiseModel | None = None) -> EngineInput:
    """One member's engine input."""
    rig = template_rig(free.kinds, initial_rig=initial_rig, templates=templates)
    dtype = problem.observed.dtype
    rig = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype,
                                                                                    jnp.floating) else x, rig)
    return EngineInput(problem, rig, jnp.asarray(initial_rig is not None), NoiseParameters.of(noise, dtype))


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
    return treedef, tuple((np.shape(leaf), str(jnp.asarray(leaf).dtype)) for leaf in leaves), free


def _batch_size(count: int, devices: int) -> int:
    """Members padded to a power of two (and a multiple of the device count), so batch sizes compile once."""
    size = 1 << max(count - 1, 0).bit_length()
    return -(-size // devices) * devices


def _run_group(members: list[EngineInput], free: FreeParameters, options: FitOptions, devices) -> dict:
    """One compiled call for a group: host NumPy leaves of the real members' `EngineOutput` (and centers)."""
    size = _batch_size(len(members), len(devices))
    padded = members + [members[0]] * (size - len(members))
    if size == 1:
        stacked = jax.tree_util.tree_map(lambda x: jnp.expand_dims(x, 0), padded[0])
    else:
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *padded)
    out = jax.device_get(fit_on_devices(stacked, free, options.for_engine(), devices))
    out = jax.tree_util.tree_map(lambda x: np.asarray(x)[:len(members)], out)
    return dict(out=out, centers=[np.asarray(m.problem.center) for m in members])


def fit_batch(problems: list[Problem], free: FreeParameters | list[FreeParameters], *,
              options: FitOptions = FitOptions(), initial_rigs: list[LightRig | None] | None = None,
              templates: list[tuple | None] | None = None, noises: list[NoiseModel | None] | None = None,
              helds: list[tuple[str, ...]] | None = None, devices=None, progress=None
              ) -> tuple[list[FitResult | Exception], BatchStats]:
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
                numbers[index] = (dict(vars(leaves), center=run["centers"][position]), share)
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
    return outcomes, stats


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
                     specular: bool | None = None, templates: tuple | None = None) -> FitResult:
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
    """
    start = time.perf_counter()
    effects, free, held = prepare(mesh, material, kinds=kinds, initial_rig=initial_rig, ambient=ambient,
                                  fit_shininess=fit_shininess, fit_ks=fit_ks,
                                  fit_albedo_scale=fit_albedo_scale, shading=shading,
                                  specular_model=specular_model, specular=specular)
    sensor = Sensor() if sensor is None else sensor
    problem, _ = build_problem(mesh, material, observations, effects, sensor, noise,
                               pixel_fraction=options.pixel_fraction, seed=options.seed,
                               edge_band=options.edge_band)
    result = fit_problem(problem, free, options=options, initial_rig=initial_rig, noise=noise,
                         templates=templates, held=held)
    return dataclasses.replace(result, time_s=time.perf_counter() - start)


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
                specular_model=capture.specular_model)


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
    effects, free, held = prepare(capture.mesh, capture.material, **settings)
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
                  noise=noise, held=held)
    return problems, member


def fit_captures(captures, *, kinds=None, options: FitOptions = FitOptions(), per_image: bool = False,
                 devices=None, progress=None) -> list:
    """Fit many captures (one shared rig each, or one per image), batched by static structure. A capture
    that cannot be set up (bad input) yields its exception in its place; the others are still fitted.

    Returns:
        Per capture: a `FitResult` (a list of them, one per image, with ``per_image``) or an exception.
    """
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
    if problems:
        results, _ = fit_batch(problems, [s["free"] for s in settings], options=options,
                               initial_rigs=[s["initial_rig"] for s in settings],
                               templates=[s["templates"] for s in settings],
                               noises=[s["noise"] for s in settings],
                               helds=[s["held"] for s in settings], devices=devices, progress=progress)
        for position in sorted(set(owners)):
            mine = [result for owner, result in zip(owners, results, strict=True) if owner == position]
            failed = next((result for result in mine if isinstance(result, Exception)), None)
            outcomes[position] = mine if per_image else mine[0]
            if failed is not None and not per_image:
                outcomes[position] = failed
    return outcomes


def fit(capture, *, kinds=None, options: FitOptions = FitOptions(), per_image: bool = False):
    """Fit a `lightfit.capture.Capture`: one rig shared by all its images, or with ``per_image=True`` one
    independent fit per image, solved together as a batch (a list of results, in image order).

    ``kinds`` overrides the capture's rig kinds (its initial guesses are then not used).

    Raises:
        the exception of a fit that failed (bad input raises `ValueError` subclasses naming the field).
    """
    start = time.perf_counter()
    (outcome,) = fit_captures([capture], kinds=kinds, options=options, per_image=per_image)
    if isinstance(outcome, Exception):
        raise outcome
    if per_image:
        failed = next((result for result in outcome if isinstance(result, Exception)), None)
        if failed is not None:
            raise failed
        return outcome
    return dataclasses.replace(outcome, time_s=time.perf_counter() - start)
