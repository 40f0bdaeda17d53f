"""Randomized recovery suite: does the default pipeline, with no initial guess, reach the global basin, and is
a wrong answer ever reported as success?

Scenes are drawn from one seed (`draw_cases`): 1-4 lights of mixed kinds (directional, point, area), diffuse
only or Phong with ``n`` log-uniform in 1..1000, sphere / ellipsoid / torus / blob, 1-3 views, 8-bit sRGB or
16-bit linear files with shot and read noise; light placements uniform within 75 degrees of the camera,
and on purpose some near the terminator (80-88 degrees) and some on the same side as the light before them
(10-25 degrees apart). Each is rendered by data_synth and fitted by `lightfit.fit_problem` with the default
`FitOptions` and no guess; the material (kd, ks) and the area lights' size and orientation are known inputs
(a fit holds them), the shininess starts from 20.

Per scene it records the chi-square of the fit and of the true rig, both with weights from the noise model at
the true image (so they are comparable), and calls the fit *global* when ``chi2_fit - chi2_true`` is within
the 99.9% quantile of a chi-square with as many degrees of freedom as fitted parameters; errors are in units
of the reported standard errors. A *wrong success* is a fit reported as success that is not global. In scenes
with cast shadows both rigs are scored on the same rows, without the pixels on either rig's shadow edges
(``shadow_edge_pixels``; `_scored_problems` says why).

Torus and blob cast shadows that the model (without the shadows effect) does not simulate: their fits may be
honestly inadequate; they still count for the global-basin fraction (the true rig is scored by the same
model).

    python benchmarks/recovery.py --count 300 --workers 8 --out benchmarks/results/recovery_cpu
    python benchmarks/recovery.py --count 12 --quick          # a smoke run
    python benchmarks/recovery.py --indices 9,13,32 --workers 2  # chosen scenes of the same draw

Writes ``<out>.csv`` (one row per scene) and ``<out>.md`` (summary).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import json
import math
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SCENES = ("sphere", "ellipsoid", "torus", "blob")
KINDS = ("directional", "point", "area")
KIND_ORDER = {kind: index for index, kind in enumerate(KINDS)}


@dataclasses.dataclass(frozen=True)
class Case:
    """One randomized scene (plain data, so it can be sent to a worker process)."""

    index: int
    scene: str
    placements: tuple  # (kind, polar_deg, azimuth_deg, strength, distance_radii, size_radii) per light
    placement_notes: str
    specular: bool
    shininess: float
    ks: float
    views: int
    bits: int
    size: int
    noise: float
    seed: int


def draw_cases(count: int, seed: int, size: int = 64) -> list[Case]:
    """``count`` scenes drawn from ``seed`` (module docstring). Lights are listed by kind (directional,
    point, area): a rig's order does not change the fit, and fewer distinct orders compile fewer programs."""
    rng = np.random.default_rng(seed)
    cases = []
    for index in range(count):
        n_lights = int(rng.integers(1, 5))
        kinds = sorted((KINDS[int(rng.integers(0, 3))] for _ in range(n_lights)), key=KIND_ORDER.get)
        placements, notes = [], []
        for k, kind in enumerate(kinds):
            roll = rng.uniform()
            if k > 0 and roll < 0.25:  # same side as the light before: 10-25 degrees from it
                polar0, azimuth0 = placements[-1][1], placements[-1][2]
                offset, angle = rng.uniform(10, 25), rng.uniform(0, 2 * math.pi)
                polar = float(np.clip(polar0 + offset * math.cos(angle), 0.0, 88.0))
                sin_polar = max(math.sin(math.radians(max(polar, 5.0))), 0.2)
                azimuth = azimuth0 + offset * math.sin(angle) / sin_polar
                notes.append("same-side")
            elif roll < 0.45:
                polar, azimuth = rng.uniform(80, 88), rng.uniform(0, 360)
                notes.append("terminator")
            else:
                polar = math.degrees(math.acos(rng.uniform(math.cos(math.radians(75)), 1.0)))
                azimuth = rng.uniform(0, 360)
                notes.append("cone")
            strength = 1.0 if k == 0 else float(rng.uniform(0.3, 0.9))
            placements.append((kind, float(polar), float(azimuth), strength, float(rng.uniform(2.5, 6.0)),
                               float(rng.uniform(0.5, 1.0))))
        specular = bool(rng.uniform() < 0.5)
        shininess = float(np.exp(rng.uniform(0.0, math.log(1000.0)))) if specular else 1.0
        cases.append(Case(index=index, scene=SCENES[int(rng.integers(0, len(SCENES)))],
                          placements=tuple(placements), placement_notes=",".join(notes), specular=specular,
                          shininess=shininess, ks=float(rng.uniform(0.2, 0.5)) if specular else 0.0,
                          views=int(rng.integers(1, 4)), bits=8 if rng.uniform() < 0.5 else 16, size=size,
                          noise=0.005, seed=int(rng.integers(0, 2 ** 31))))
    return cases


def _spec(case: Case):
    from data_synth.suite import CaptureSpec, LightPlacement

    lights = tuple(LightPlacement(kind, polar, azimuth, strength, distance, size)
                   for kind, polar, azimuth, strength, distance, size in case.placements)
    return CaptureSpec(name=f"case{case.index}", scene=case.scene, lights=lights, ks=case.ks,
                       shininess=case.shininess, views=case.views, arc_degrees=90.0, size=case.size,
                       noise=case.noise, bit_depth=case.bits, srgb=case.bits == 8, seed=case.seed)


def _template(light):
    """What a fit knows of a light: its kind and fixed attributes (an area light's size, samples and
    orientation, which a fit holds), not its place."""
    import lightfit as lf

    if light.kind == "area":
        return lf.AreaLight(center=(0.0, 0.0, 0.0), normal=light.normal, size=light.size,
                            samples_per_side=light.samples_per_side)
    return None


def _toward(light, center: np.ndarray) -> np.ndarray:
    if light.kind == "directional":
        v = np.asarray(light.direction, np.float64)
    else:
        v = np.asarray(light.position if light.kind == "point" else light.center, np.float64) - center
    return v / np.linalg.norm(v)


def _matching(fitted, truth, center) -> tuple[int, ...]:
    """The permutation of fitted lights (within each kind) closest to the true ones."""
    best, best_cost = None, math.inf
    for order in itertools.permutations(range(len(truth))):
        if any(fitted[i].kind != truth[j].kind for j, i in enumerate(order)):
            continue
        cost = sum(math.acos(np.clip(_toward(fitted[i], center) @ _toward(truth[j], center), -1, 1))
                   for j, i in enumerate(order))
        if cost < best_cost:
            best, best_cost = order, cost
    return best


def _scored_problems(problem, mesh, truth_rig, fitted_rig, margin_deg: float):
    """The problems on which the true and the fitted rig are scored, and how many real pixels both leave
    out. Without cast shadows: ``problem`` twice. With them (non-convex scenes), each rig shaded with its own
    lights' visibility (`lightfit.fitting.shadow_state`), on the same rows: the pixels whose visibility
    flips within ``margin_deg`` of *either* rig are left out of both, as the fit leaves out its own
    rig's. Visibility is binary, so a pixel on a shadow edge that a 0.06 degree move flips adds its whole
    lit intensity to the chi-square (hundreds of noise variances): scored on every pixel, a fit within
    0.1 degree of the truth measured 1788 above it (scene 158)."""
    if not problem.effects.shadows:
        return problem, problem, 0
    from lightfit.fitting import on_common_rows

    truth, fitted = on_common_rows(mesh, problem, truth_rig, fitted_rig, margin_deg)
    return truth, fitted, int(np.asarray(problem.valid).sum() - np.asarray(truth.valid).sum())


@functools.cache
def _chi2_program():
    import jax.numpy as jnp

    from lightfit.compiler import jit
    from lightfit.params import SOLUTION_INTENSITY_FLOOR, Parameterization
    from lightfit.problem import model_values, whitened

    @functools.partial(jit, static_argnames="free")
    def chi2_at(problem, free, rig, material):
        param = Parameterization.anchored(rig, material, free, problem.length_scale, SOLUTION_INTENSITY_FLOOR)
        rig, material = param.unpack(param.zeros())  # as `lightfit.uncertainty.assess` anchors a solution
        return jnp.sum(whitened(problem, model_values(problem, rig, material), None, 0.0) ** 2)

    return chi2_at


def _chi2_at(problem, free, rig, material) -> float:
    """The plain chi-square of ``rig``/``material`` on ``problem`` (the weights it carries): the chi2 that
    `lightfit.uncertainty.assess` reports, without compiling its Jacobian and covariance."""
    return float(_chi2_program()(problem, free, rig, material))


def run_case(case: Case, options_overrides: dict | None = None, *, steady: bool = False) -> dict:
    """Render, fit and score one case; returns one CSV row. ``fit_s`` is the first fit (compilation
    included); with ``steady`` the same fit is run again and timed as ``steady_fit_s`` (compiled)."""
    import equinox as eqx

    import lightfit as lf
    from data_synth.suite import build
    from lightfit.engine import NoiseParameters
    from lightfit.fitting import fit_shadowed, prepare
    from lightfit.numerics import chi2_quantile_999

    synth = build(_spec(case))
    top = float(2 ** case.bits - 1)
    observations = [lf.Observation(camera, np.asarray(image, np.float32) / top)
                    for camera, image in zip(synth.cameras, synth.images, strict=True)]
    truth_rig, truth_material = synth.rig, synth.material
    material = truth_material
    if case.specular:  # the shininess is fitted: start it from 20, not from the truth
        material = eqx.tree_at(lambda m: m.shininess, truth_material, np.float32(20.0))
    kinds = truth_rig.kinds
    options = lf.FitOptions(**(options_overrides or {}))
    start = time.perf_counter()
    effects, free, held = prepare(synth.mesh, material, kinds=kinds, fit_shininess=case.specular)
    problem, _ = lf.build_problem(synth.mesh, material, observations, effects, synth.sensor, synth.noise)
    templates = tuple(_template(light) for light in truth_rig.lights)
    # A non-convex scene traces cast shadows: its fit recomputes the visibility round by round.
    solve = functools.partial(fit_shadowed, synth.mesh) if problem.effects.shadows else lf.fit_problem
    result = solve(problem, free, options=options, noise=synth.noise, templates=templates, held=held)
    fit_s = time.perf_counter() - start
    steady_fit_s = math.nan
    if steady:
        again = time.perf_counter()
        solve(problem, free, options=options, noise=synth.noise, templates=templates, held=held)
        steady_fit_s = time.perf_counter() - again
    # Both chi-squares with the weights of the noise model at the true image, on the same rows; with cast
    # shadows (non-convex scenes) each rig is shaded with its own lights' visibility, as the fit shades its
    # solution, and the shadow-edge pixels of either rig are left out of both (`_scored_problems`).
    truth_problem, fitted_problem, edge_pixels = _scored_problems(problem, synth.mesh, truth_rig, result.rig,
                                                                  options.shadow_margin_deg)
    weights = NoiseParameters.of(synth.noise, problem.observed.dtype).weights_at(truth_problem, truth_rig,
                                                                                  truth_material)
    chi2_true = _chi2_at(truth_problem.with_weights(weights), free, truth_rig, truth_material)
    chi2_fit = _chi2_at(fitted_problem.with_weights(weights), free, result.rig, result.material)
    p = len(result.names)
    threshold = float(chi2_quantile_999(p))
    global_basin = bool(chi2_fit - chi2_true <= threshold)
    center = np.asarray(problem.center, np.float64)
    order = _matching(result.rig.lights, truth_rig.lights, center)
    angle_errors, sigma_errors = [], []
    for j, i in enumerate(order):
        fitted, true = result.rig.lights[i], truth_rig.lights[j]
        angle = math.degrees(math.acos(np.clip(_toward(fitted, center) @ _toward(true, center), -1, 1)))
        angle_errors.append(angle)
        if fitted.kind == "directional" and result.direction_std_deg[i]:
            sigma_errors.append(angle / max(result.direction_std_deg[i], 1e-12))
        elif fitted.kind != "directional":
            block = [result.names.index(f"lights[{i}].position.{c}") for c in "xyz"]
            position = np.asarray(fitted.position if fitted.kind == "point" else fitted.center, np.float64)
            true_position = np.asarray(true.position if true.kind == "point" else true.center, np.float64)
            spread = math.sqrt(max(float(np.sum(result.std[block] ** 2)), 1e-30))
            sigma_errors.append(float(np.linalg.norm(position - true_position)) / spread)
        rows = [result.names.index(f"lights[{i}].intensity.{c}") for c in "rgb"]
        z = (np.asarray(fitted.intensity, np.float64) - np.asarray(true.intensity, np.float64)) \
            / np.maximum(result.std[rows], 1e-30)
        sigma_errors.append(float(np.max(np.abs(z))))
    return dict(index=case.index, scene=case.scene, kinds="+".join(kinds), lights=len(kinds),
                placements=case.placement_notes, specular=case.specular, shininess=round(case.shininess, 3),
                views=case.views, bits=case.bits, size=case.size, pixels=problem.num_used,
                shadow_edge_pixels=edge_pixels, success=result.success, status=result.status,
                reduced_chi2=result.reduced_chi2,
                misfit=result.misfit_ratio, chi2_fit=chi2_fit, chi2_true=chi2_true,
                delta_chi2=chi2_fit - chi2_true, threshold=threshold,
                global_basin=global_basin, wrong_success=bool(result.success and not global_basin),
                max_angle_deg=max(angle_errors), max_sigma=max(sigma_errors) if sigma_errors else 0.0,
                starts=result.starts, steps=result.steps, fit_s=fit_s, steady_fit_s=steady_fit_s,
                shadows_unstable=any("lit set still changed" in flag for flag in result.flags),
                second_attempt=next((("kept" if "the second is kept" in word else "tried")
                                     for word in result.held if "second attempt (" in word), ""),
                turned_search=",".join(("kept" if "the second is kept" in word else "tried")
                                       for word in result.held
                                       if word.startswith("search: fitted again with the grid turned")))


def _worker(args):
    case, overrides = args
    try:
        return run_case(case, overrides)
    except Exception as error:  # a failing case is a row, not a lost run
        return dict(index=case.index, scene=case.scene, error=f"{type(error).__name__}: {error}")


def rejudged_success(row: dict, accept_chi2: float | None = None) -> bool:
    """Whether the row's fit is a success under the verdict of ``FitOptions(accept_chi2=...)`` (default: the
    99.9% chi-square quantile), from its recorded status and reduced chi-square: the same fit, judged again
    (for rows recorded under another acceptance limit)."""
    import lightfit as lf

    converged = row["status"] == "converged" or row["status"].startswith("inadequate: reduced chi-square")
    nvarys = sum(5 if kind == "directional" else 6 for kind in row["kinds"].split("+")) + 3 + row["specular"]
    limit = float(lf.FitOptions(accept_chi2=accept_chi2).reduced_chi2_limit(3 * row["pixels"] - nvarys))
    return bool(converged and row["reduced_chi2"] <= limit and not row.get("shadows_unstable", False))


def summarize(rows: list[dict]) -> dict:
    done = [row for row in rows if "error" not in row]
    count = max(len(done), 1)
    sigma = np.asarray([row["max_sigma"] for row in done if row["global_basin"]])
    rejudged = [rejudged_success(row) for row in done]
    return dict(scenes=len(rows), errors=len(rows) - len(done),
                global_fraction=sum(row["global_basin"] for row in done) / count,
                success_fraction=sum(row["success"] for row in done) / count,
                wrong_successes=sum(row["wrong_success"] for row in done),
                wrong_successes_at_default_limit=sum(ok and not row["global_basin"]
                                                     for ok, row in zip(rejudged, done, strict=True)),
                global_rejected_at_default_limit=sum(row["global_basin"] and not ok
                                                     for ok, row in zip(rejudged, done, strict=True)),
                median_max_sigma=float(np.median(sigma)) if sigma.size else math.nan,
                p95_max_sigma=float(np.percentile(sigma, 95)) if sigma.size else math.nan,
                median_fit_s=float(np.median([row["fit_s"] for row in done])) if done else math.nan)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=300)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--size", type=int, default=64, help="image width and height in pixels")
    parser.add_argument("--workers", type=int, default=1, help="processes (each compiles its own programs)")
    parser.add_argument("--n-starts", type=int, default=None, help="override FitOptions.n_starts")
    parser.add_argument("--n-candidates", type=int, default=None, help="override FitOptions.n_candidates")
    parser.add_argument("--fit-seed", type=int, default=None,
                        help="override FitOptions.seed (the search grid's turn and pixel subsampling)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/recovery_cpu"))
    parser.add_argument("--quick", action="store_true", help="a smoke run: few scenes, no result files")
    parser.add_argument("--shard", default="0/1", metavar="K/N", help="every N-th scene from the K-th")
    parser.add_argument("--indices", default=None, metavar="I,J,...",
                        help="only these scenes of the draw (e.g. the ones an earlier run left outside the "
                             "global basin)")
    parser.add_argument("--rows", type=Path, default=None,
                        help="also append each row as one JSON line to this file as it finishes")
    parser.add_argument("--report-from", type=Path, nargs="+", default=None, metavar="ROWS",
                        help="fit nothing: write the report from these JSON-lines files (merged shards)")
    parser.add_argument("--machine-note", default=None,
                        help="with --report-from: where the rows were measured")
    args = parser.parse_args(argv)
    if args.report_from:
        rows = [json.loads(line) for path in args.report_from for line in path.read_text().splitlines()
                if line.strip()]
        return _report(sorted(rows, key=lambda row: row["index"]), args, dict(wall_s=math.nan), workers=None)
    shard, shards = (int(part) for part in args.shard.split("/"))
    cases = draw_cases(args.count, args.seed, args.size)[shard::shards]
    if args.indices:
        wanted = {int(part) for part in args.indices.split(",")}
        cases = [case for case in cases if case.index in wanted]
    overrides = {key: value for key, value in (("n_starts", args.n_starts),
                                               ("n_candidates", args.n_candidates),
                                               ("seed", args.fit_seed)) if value is not None}
    # Group by structure so each worker reuses its compiled programs.
    cases.sort(key=lambda c: (tuple(p[0] for p in c.placements), c.specular, c.bits, c.views))
    start = time.perf_counter()
    rows = []
    if args.rows:
        args.rows.parent.mkdir(parents=True, exist_ok=True)
    sink = args.rows.open("a") if args.rows else None

    def record(row):
        rows.append(row)
        print(_line(row), flush=True)
        if sink:
            sink.write(json.dumps(row) + "\n")
            sink.flush()

    if args.workers > 1:
        # A worker is replaced after two chunks: each scene structure compiles its own programs, and a process
        # that had compiled ~50 scenes' worth (~40 min) ran out of memory maps (vm.max_map_count, 65530) and
        # died in LLVM ("Cannot allocate memory"), losing its chunk.
        with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=2) as pool:
            chunk = max(1, len(cases) // (4 * args.workers))
            for row in pool.imap_unordered(_worker, [(case, overrides) for case in cases], chunksize=chunk):
                record(row)
    else:
        for case in cases:
            record(_worker((case, overrides)))
    rows.sort(key=lambda row: row["index"])
    if args.quick:
        print(summarize(rows))
        return 0
    return _report(rows, args, dict(wall_s=time.perf_counter() - start), workers=args.workers)


def _report(rows: list[dict], args, extra: dict, workers) -> int:
    from benchmarks.common import machine_info, markdown_table, write_csv, write_markdown

    summary = dict(summarize(rows), **extra)
    print(summary)
    if args.machine_note:  # rows measured elsewhere (merged shards): say where, not where this runs
        machine = {"measured_on": args.machine_note}
    else:
        machine = machine_info(quick=False)
        machine["workers"] = workers
    write_csv(args.out.with_suffix(".csv"), rows, machine)
    done = [row for row in rows if "error" not in row]
    by_lights = []
    for n in range(1, 5):
        mine = [row for row in done if row["lights"] == n]
        if mine:
            s = summarize(mine)
            by_lights.append(dict(lights=n, scenes=len(mine), global_fraction=round(s["global_fraction"], 3),
                                  success=round(s["success_fraction"], 3), wrong=s["wrong_successes"],
                                  wrong_default_limit=s["wrong_successes_at_default_limit"],
                                  median_sigma=round(s["median_max_sigma"], 2),
                                  median_fit_s=round(s["median_fit_s"], 3)))
    failures = [dict(index=r["index"], scene=r["scene"], kinds=r["kinds"], placements=r["placements"],
                     n=r["shininess"], success=r["success"], reduced_chi2=round(r["reduced_chi2"], 2),
                     delta_chi2=round(r["delta_chi2"], 1), angle=round(r["max_angle_deg"], 2))
                for r in done if not r["global_basin"]]
    columns = [(key, key) for key in ("lights", "scenes", "global_fraction", "success", "wrong",
                                      "wrong_default_limit", "median_sigma", "median_fit_s")]
    sections = [("Summary", "\n".join(f"- {key}: {value:.4g}" if isinstance(value, float) else
                                      f"- {key}: {value}" for key, value in summary.items())),
                ("By number of lights", markdown_table(by_lights, columns))]
    if failures:
        sections.append(("Scenes not in the global basin", markdown_table(
            failures, [(key, key) for key in failures[0]])))
    errors = [row for row in rows if "error" in row]
    if errors:
        sections.append(("Errors", "\n".join(f"- {row['index']} {row['scene']}: {row['error']}"
                                             for row in errors)))
    write_markdown(args.out.with_suffix(".md"), "Randomized recovery suite", machine, sections)
    return 0


def _line(row: dict) -> str:
    if "error" in row:
        return f"{row['index']:4d} {row['scene']:9s} ERROR {row['error']}"
    return (f"{row['index']:4d} {row['scene']:9s} {row['kinds']:32s} global={row['global_basin']!s:5s} "
            f"success={row['success']!s:5s} dchi2={row['delta_chi2']:10.1f} "
            f"angle={row['max_angle_deg']:7.2f} "
            f"chi2r={row['reduced_chi2']:7.2f} starts={row['starts']} {row['fit_s']:.2f}s")


if __name__ == "__main__":
    raise SystemExit(main())
