"""What the global search costs, and what it buys: search time versus rig size and resolution, and the
global-basin fraction versus the search budget (the accuracy-costs-time curve of the search).

    PYTHONPATH=. python benchmarks/search_cost.py cost [--sizes 64,128,256] [--lights 1,2,3,4]
        [--candidates 32,64,128] [--out benchmarks/results]
    PYTHONPATH=. python benchmarks/search_cost.py budget --count 60 --workers 14 [--candidates 16,32,64,128]
        [--starts 2] [--out benchmarks/results] [--resume PARTIAL.csv]
    PYTHONPATH=. python benchmarks/search_cost.py {cost,budget} --report-from PARTIAL.csv --tag TAG

A run cut short (a device call's time limit) leaves its rows so far in the CSV: ``--report-from`` writes the
report of those rows, and ``budget --resume`` keeps them and runs only the fits still missing.

**cost** (one device, the default backend): a sphere (data_synth ``sphere``), one view, Phong ``n`` = 40 with
the shininess fitted, read noise 0.005 + shot noise, 16-bit linear; rigs of 1-4 lights of mixed kinds
(directional; directional + point; two directional + point; two of each). Per (lights, image size, search
directions ``n_candidates``): the search alone (`lightfit.engine.select_starts` under ``jax.jit``: the
matching pursuit on the scoring subset of at most `lightfit.engine.SCORING_PIXELS` pixels) and the whole
engine program (`lightfit.engine.fit_program`, a batch of one: search, solves, re-weighting, covariance,
verdict), each as first call (trace + compile + run) and steady state (median of ``--repeats`` warm calls).
The problem is built (rasterized and compacted) outside the timings.

**budget** (CPU worker processes, JAX's CPU backend, one XLA thread each): the recovery suite's scenes
(`benchmarks/recovery.py`, same seed and generator) with two or more lights, the first ``--count`` of them;
each fitted with every budget (``n_candidates`` x ``n_starts``) by the default pipeline with no guess.
Per budget: the fraction in the global basin (recovery's criterion: chi-square within the 99.9% quantile of
the true rig's), the wrong answers reported as success, and the median time of a fit in steady state (the
same fit again, compiled) and of the first fit (compilation included; every scene is its own structure).

Writes ``search_cost_<tag>.csv|md`` and ``search_budget_<tag>.csv|md`` (tag: the device, e.g. ``gpu-h100``,
or ``cpu16`` for the budget run on a 16-core host).
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.common import (  # noqa: E402
    block,
    fmt,
    machine_info,
    markdown_table,
    output_path,
    read_csv,
    read_machine,
    write_csv,
    write_markdown,
)

RIGS = {1: ("directional",), 2: ("directional", "point"), 3: ("directional", "directional", "point"),
        4: ("directional", "directional", "point", "point")}
# Placements (polar, azimuth in degrees from the camera) for the lights of a rig, in order.
PLACES = ((30.0, 20.0), (55.0, 200.0), (45.0, 110.0), (60.0, 290.0))


def scene_problem(kinds: tuple[str, ...], size: int):
    """A built problem of the cost part's scene (a Phong sphere, n = 40 fitted from 20, 16-bit linear, read
    noise 0.005 + shot noise; the lights at `PLACES`), its free parameters and the engine input."""
    import equinox as eqx

    import lightfit as lf
    from data_synth.suite import CaptureSpec, LightPlacement, build
    from lightfit.fitting import engine_input, prepare

    lights = tuple(LightPlacement(kind, polar, azimuth, 1.0 if k == 0 else 0.6, 4.0)
                   for k, (kind, (polar, azimuth)) in enumerate(zip(kinds, PLACES, strict=False)))
    spec = CaptureSpec(name="search-cost", scene="sphere", lights=lights, ks=0.3, shininess=40.0, views=1,
                       size=size, noise=0.005, bit_depth=16, srgb=False, seed=7)
    synth = build(spec)
    top = float(2 ** 16 - 1)
    observations = [lf.Observation(camera, np.asarray(image, np.float32) / top)
                    for camera, image in zip(synth.cameras, synth.images, strict=True)]
    material = eqx.tree_at(lambda m: m.shininess, synth.material, np.float32(20.0))
    effects, free, _ = prepare(synth.mesh, material, kinds=kinds, fit_shininess=True)
    problem, _ = lf.build_problem(synth.mesh, material, observations, effects, synth.sensor, synth.noise)
    member = engine_input(problem, free, noise=synth.noise)
    return problem, free, member


def _timed(fn, repeats: int) -> tuple[float, float]:
    start = time.perf_counter()
    block(fn())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - start)
    return first, statistics.median(times)


def cost_rows(sizes, light_counts, candidates, repeats: int, partial: Path | None = None,
              machine: dict | None = None) -> list[dict]:
    """Rows of the cost part; with ``partial`` the rows so far are rewritten there after each one."""
    import functools

    import jax

    import lightfit as lf
    from benchmarks.common import log
    from lightfit.engine import fit_program, scoring_subset, select_starts

    rows = []
    for count in light_counts:
        kinds = RIGS[count]
        for size in sizes:
            problem, free, member = scene_problem(kinds, size)
            batch = jax.tree_util.tree_map(lambda x: x[None], member)
            for directions in candidates:
                options = lf.FitOptions(n_candidates=directions)
                search = jax.jit(functools.partial(select_starts, free=free, options=options))
                search_first, search_steady = _timed(functools.partial(search, member), repeats)
                whole_first, whole_steady = _timed(functools.partial(fit_program, batch, free, options),
                                                   repeats)
                out = fit_program(batch, free, options)
                row = dict(lights=count, kinds="+".join(kinds), size=size, pixels=problem.num_used,
                           scoring_pixels=int(scoring_subset(problem).num_used), n_candidates=directions,
                           search_first_s=search_first, search_steady_s=search_steady,
                           engine_first_s=whole_first, engine_steady_s=whole_steady,
                           search_share=search_steady / whole_steady, starts_solved=int(out.starts[0]),
                           steps=int(out.steps[0]), adequate=bool(out.adequate[0]))
                log(f"cost {row['kinds']} {size}px {directions} dirs: search {fmt(search_steady)} s "
                    f"(first {fmt(search_first)}), engine {fmt(whole_steady)} s (first {fmt(whole_first)}), "
                    f"{row['starts_solved']} starts, {row['steps']} steps")
                rows.append(row)
                if partial is not None:
                    write_csv(partial, rows, machine or {})
                jax.clear_caches()
    return rows


def _budget_case(args):
    case, overrides = args
    from benchmarks.recovery import run_case

    try:
        row = run_case(case, overrides, steady=True)
    except Exception as error:  # a failing case is a row, not a lost run
        row = dict(index=case.index, scene=case.scene, error=f"{type(error).__name__}: {error}")
    row.update(overrides)
    return row


def budget_rows(count: int, seed: int, candidates, starts, workers: int, partial: Path | None = None,
                machine: dict | None = None, earlier: list[dict] = ()) -> list[dict]:
    """Every budget's fits of the scenes; with ``partial`` the rows so far are rewritten there after each
    fit (a run cut short keeps what it measured: ``--report-from`` summarizes it, ``--resume`` goes on
    with it). Fits already in ``earlier`` (same scene and budget, no error) are kept, not run again."""
    from benchmarks.recovery import draw_cases

    cases = [case for case in draw_cases(4 * count, seed) if len(case.placements) >= 2][:count]
    kept = [row for row in earlier if "error" not in row]
    done = {(row["index"], row["n_candidates"], row["n_starts"]) for row in kept}
    jobs = [(case, dict(n_candidates=c, n_starts=s)) for c in candidates for s in starts for case in cases
            if (case.index, c, s) not in done]
    # The heaviest scenes first, so the pool's last minutes are not one worker's long fit.
    jobs.sort(key=lambda job: -len(job[0].placements))
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, maxtasksperchild=8) as pool:
        rows = list(kept)
        total = len(rows) + len(jobs)
        for row in pool.imap_unordered(_budget_case, jobs):
            rows.append(row)
            if partial is not None:
                write_csv(partial, rows, machine or {})
            print(f"[{len(rows)}/{total}] scene {row['index']} dirs {row['n_candidates']} starts "
                  f"{row['n_starts']}: {'error ' + row['error'] if 'error' in row else row['global_basin']}",
                  flush=True)
    return sorted(rows, key=lambda r: (r["n_candidates"], r["n_starts"], r["index"]))


def budget_summary(rows: list[dict]) -> list[dict]:
    summary = []
    keys = sorted({(row["n_candidates"], row["n_starts"]) for row in rows})
    for directions, starts in keys:
        group = [row for row in rows if (row["n_candidates"], row["n_starts"]) == (directions, starts)]
        done = [row for row in group if "error" not in row]
        entry = dict(n_candidates=directions, n_starts=starts, scenes=len(group),
                     errors=len(group) - len(done))
        for lights in (None, 2, 3, 4):
            part = [row for row in done if lights is None or row["lights"] == lights]
            label = "all" if lights is None else f"{lights}L"
            entry[f"global_{label}"] = sum(row["global_basin"] for row in part) / max(len(part), 1)
        entry["wrong_successes"] = sum(row["wrong_success"] for row in done)
        entry["median_steady_s"] = statistics.median(row["steady_fit_s"] for row in done) if done else np.nan
        entry["median_first_s"] = statistics.median(row["fit_s"] for row in done) if done else np.nan
        summary.append(entry)
    return summary


def _setup(part: str) -> str:
    """The module docstring's paragraph on ``part`` (the report's setup section)."""
    return next(text for text in __doc__.split("\n\n") if text.startswith(f"**{part}**"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("part", choices=("cost", "budget"))
    parser.add_argument("--sizes", default="64,128,256")
    parser.add_argument("--lights", default="1,2,3,4")
    parser.add_argument("--candidates", default=None,
                        help="search directions (default: 64 for cost, 16,32,64,128 for budget)")
    parser.add_argument("--starts", default="2", help="n_starts values for budget")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--count", type=int, default=60, help="budget: scenes (two or more lights)")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--tag", default=None, help="results tag (default: the device)")
    parser.add_argument("--machine-note", default="", help="a line about the machine for the report")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--report-from", type=Path, default=None,
                        help="summarize this CSV of an earlier (possibly cut short) run instead")
    parser.add_argument("--resume", type=Path, default=None,
                        help="budget: keep this CSV's fits (an earlier run cut short) and run only the rest")
    args = parser.parse_args(argv)
    ints = lambda text: [int(v) for v in text.split(",") if v]  # noqa: E731
    machine = machine_info(False)
    if args.machine_note:
        machine["note"] = args.machine_note
    start = time.perf_counter()
    if args.report_from is not None:  # the rows of an earlier run (one cut short: its partial CSV)
        rows = read_csv(args.report_from)
        machine = read_machine(args.report_from) | {"summarized_from": str(args.report_from)}
    if args.part == "cost":
        if args.report_from is None:
            rows = cost_rows(ints(args.sizes), ints(args.lights), ints(args.candidates or "64"), args.repeats,
                             partial=output_path(args.out, "search_cost", ".csv", args.tag), machine=machine)
        stem, title = "search_cost", "Search cost versus rig size and resolution"
        columns = [(c, c) for c in ("kinds", "size", "pixels", "scoring_pixels", "n_candidates",
                                    "search_first_s", "search_steady_s", "engine_first_s", "engine_steady_s",
                                    "search_share", "starts_solved", "steps")]
        sections = [("Setup", _setup("cost")), ("Rows", markdown_table(rows, columns))]
    else:
        csv_path = output_path(args.out, "search_budget", ".csv", args.tag)
        if args.report_from is None:
            earlier = read_csv(args.resume) if args.resume is not None else []
            if args.resume is not None:
                machine["resumed_from"] = f"{args.resume} ({len(earlier)} fits kept)"
            rows = budget_rows(args.count, args.seed, ints(args.candidates or "16,32,64,128"),
                               ints(args.starts), args.workers, partial=csv_path, machine=machine,
                               earlier=earlier)
        summary = budget_summary(rows)
        stem, title = "search_budget", "Global-basin fraction versus search budget"
        columns = [(c, c) for c in summary[0]]
        sections = [("Setup", _setup("budget")), ("Summary", markdown_table(summary, columns))]
    if args.report_from is None:
        machine["wall_s"] = round(time.perf_counter() - start, 1)
    tag = args.tag
    csv = write_csv(output_path(args.out, stem, ".csv", tag), rows, machine)
    md = write_markdown(output_path(args.out, stem, ".md", tag), title, machine, sections)
    print(f"wrote {csv} and {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
