"""Scaling of the solve: time vs foreground pixels and lights, batch throughput, fit-side effect cost.

    python benchmarks/scaling.py               # full sweep
    python benchmarks/scaling.py --quick       # tiny sweep (a couple of minutes on a CPU)
    python benchmarks/scaling.py --only pixels,batch --out DIR

Every measurement is the solve alone (`lightfit.engine.solve_starts`, Levenberg–Marquardt + Cholesky, default
tolerances) from one fixed start near the truth (`common.perturbed_start`: directions turned 10 degrees,
intensities x1.25, ambient /1.25, shininess x1.5), so that the closed-form init does not enter and every
problem size starts equally far away. Steady state = median of ``--repeats`` calls after a first (compiling)
call, ended with ``jax.block_until_ready``. Since the step count can change with the problem, the time per
solver step is reported too, and power laws ``t = c x^k`` are fitted to both (least squares in log-log).

* ``pixels``: one capture (dir1: sphere, 1 directional + ambient + Phong) at a large size, fitted on random
  subsets of its pixels (`pixel_fraction`), so only ``P`` changes.
* ``lights``: K directional lights (+ ambient, Phong) on the sphere; parameters grow as 5 K + 4.
* ``batch``: B independent captures of the same shape (same mesh and camera, different random lights and
  noise), solved at once by `lightfit.engine.solve_many` (a ``jax.vmap`` of the solve); throughput = B / time,
  against a Python loop of B single solves.
  A vmapped optimistix loop runs until its slowest member converges. (benchmarks/batch.py is the library's
  own, more detailed batch benchmark: padding, device sharding, memory.)
* ``effects``: per-step and total solve time for diffuse only (ks = 0), + specular, + a point light, + an area
  light (3x3 samples), at the same size.

Outputs in ``--out`` (default benchmarks/results), tagged with the device: ``scaling_<tag>.csv``, ``.md`` and
``.png`` (log-log; needs matplotlib). Benchmarks measure; they never assert a time.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common as C  # noqa: E402
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import lightfit  # noqa: E402
from lightfit.engine import solve_starts  # noqa: E402
from lightfit.scene import AmbientLight, LightRig  # noqa: E402
from lightfit.sensor import srgb_to_linear_np  # noqa: E402

PARTS = ("pixels", "lights", "batch", "effects")
OPTIONS = lightfit.FitOptions(n_starts=1)


def settings(quick: bool, gpu: bool) -> dict:
    if quick:
        return {"pixels_size": 96, "fractions": [0.1, 0.3, 1.0], "lights_size": 64, "lights": [1, 2],
                "batch_size": 48, "batches": [1, 2, 4], "effects_size": 64}
    if gpu:
        return {
            "pixels_size": 2048,
            "fractions": [0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0],
            "lights_size": 512,
            "lights": [1, 2, 4, 6, 8],
            "batch_size": 128,
            "batches": [1, 2, 4, 8, 16, 32, 64, 128, 256],
            "effects_size": 512,
        }
    return {
        "pixels_size": 512,
        "fractions": [0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0],
        "lights_size": 128,
        "lights": [1, 2, 3, 4, 6],
        "batch_size": 64,
        "batches": [1, 2, 4, 8, 16, 32, 64],
        "effects_size": 128,
    }


def solve_from_perturbed(capture: C.Capture, problem, free, repeats: int) -> dict:
    rig, material = C.perturbed_start(capture.rig, capture.material, capture.center)
    params = C.anchors([(rig, material)], free, problem.length_scale)
    timing, out = C.time_call(lambda: solve_starts(problem, params, OPTIONS), repeats)
    fitted_rig, fitted_material, status, _, steps = C.best_solution(out)
    acc = C.accuracy(fitted_rig, fitted_material, capture.rig, capture.material, capture.center)
    return {
        "pixels": problem.num_used, "bucket": problem.num_pixels,
        "parameters": free.size,
        "steps": steps,
        "status": lightfit.result.status_text(status)[0],
        "first_s": timing.first_s,
        "compile_s": timing.compile_s,
        "solve_s": timing.median_s,
        "per_step_s": timing.median_s / max(steps, 1),
        "dir_err_deg": acc["dir_err_deg"],
    }


def guarded(rows: list, base: dict, fn):
    try:
        row = dict(base, **fn())
    except Exception as error:
        traceback.print_exc()
        row = dict(base, error=f"{type(error).__name__}: {str(error).splitlines()[0][:200]}")
    rows.append(row)
    C.log("  " + ", ".join(f"{k}={C.fmt(v)}" for k, v in row.items() if k not in ("part", "source")))
    return row


# ------------------------------------------------------------------------------------------------ parts


def part_pixels(args, s) -> list[dict]:
    rows: list[dict] = []
    capture = C.build_capture("dir1", s["pixels_size"], source=args.source)
    effects = C.effects_for(capture)
    free = C.free_for(effects)
    for fraction in s["fractions"]:
        problem = C.build(capture, effects, pixel_fraction=fraction)
        guarded(
            rows,
            {"part": "pixels", "source": capture.source, "size": capture.size, "pixel_fraction": fraction},
            lambda: solve_from_perturbed(capture, problem, free, args.repeats),  # noqa: B023 - called in this iteration
        )
    return rows


def lights_rig(k: int) -> tuple:
    """K directional lights on a cone around the view, spread in azimuth, decreasing strengths."""
    return tuple(
        C.LightDef("directional", 30.0 + 20.0 * (i % 2), 20.0 + 360.0 * i / k, 1.0 - 0.5 * i / max(k, 1))
        for i in range(k)
    )


def part_lights(args, s) -> list[dict]:
    rows: list[dict] = []
    for k in s["lights"]:
        def run(k=k):
            capture = C.build_capture(
                "dir1", s["lights_size"], source=args.source, lights=lights_rig(k), seed=400 + k
            )
            effects = C.effects_for(capture)
            free = C.free_for(effects)
            return solve_from_perturbed(capture, C.build(capture, effects), free, args.repeats)
        guarded(rows, {"part": "lights", "size": s["lights_size"], "lights": k}, run)
    return rows


def _random_rig(rng, toward):
    direction_polar, azimuth = rng.uniform(10.0, 50.0), rng.uniform(0.0, 360.0)
    light = C.place_light(C.LightDef("directional", direction_polar, azimuth), toward, C._tint(rng), 1.0)
    return LightRig([light], AmbientLight(rng.uniform(0.02, 0.1) * C._tint(rng)))


def batch_problems(capture: C.Capture, count: int, seed: int = 0):
    """``count`` captures of the same shape as ``capture`` (its mesh, camera, material and noise model; random
    directional light + ambient), as Problems sharing the base problem's pixels, and their true rigs."""
    effects = C.effects_for(capture)
    base, layout = lightfit.build_problem(capture.mesh, capture.material, capture.observations(), effects,
                                          capture.sensor, capture.noise)
    gbuffer = lightfit.rasterize(capture.mesh, capture.cameras[0])
    mask = np.asarray(gbuffer.mask)
    toward = C._unit(np.asarray(capture.cameras[0].center) - capture.center)
    rng = np.random.default_rng(seed)
    index = layout.pixel_index[0]
    problems, rigs = [], []
    for _ in range(count):
        rig = _random_rig(rng, toward)
        radiance = np.asarray(lightfit.shade(gbuffer, rig, capture.material, effects), np.float64)
        scale = 0.85 / radiance.max(axis=2)[mask].max()
        rig = LightRig([eqx.tree_at(lambda li: li.intensity, li, li.intensity * scale) for li in rig.lights],
                       AmbientLight(rig.ambient.intensity * scale))
        clean = np.clip(radiance * scale * float(capture.sensor.exposure), 0.0, 1.0)
        stored = C._apply_noise(clean, capture.noise, rng)
        observed = srgb_to_linear_np(stored).reshape(-1, 3)[index]
        dtype = base.observed.dtype
        weights = 1.0 / np.sqrt(np.asarray(capture.noise.linear_variance(jnp.asarray(observed, dtype))))
        padding = ((0, base.num_pixels - len(index)), (0, 0))  # the bucket's padding rows: zero weight
        observed, weights = np.pad(observed, padding), np.pad(weights, padding)
        problems.append(eqx.tree_at(lambda p: (p.observed, p.weights), base,
                                    (jnp.asarray(observed, dtype), jnp.asarray(weights, dtype))))
        rigs.append(rig)
    return problems, rigs


def batch_solver():
    """`lightfit.engine.solve_many` (the engine's vmapped solve of stacked problems from stacked single
    anchors)."""
    from lightfit.engine import solve_many
    return solve_many, "lightfit.engine.solve_many"


def part_batch(args, s) -> list[dict]:
    rows: list[dict] = []
    capture = C.build_capture("dir1", s["batch_size"], source=args.source)
    effects = C.effects_for(capture)
    free = C.free_for(effects)
    largest = max(s["batches"])
    problems, rigs = batch_problems(capture, largest, seed=args.seed)
    starts = [
        lightfit.Parameterization.anchored(
            *C.perturbed_start(rig, capture.material, capture.center), free, problems[0].length_scale
        )
        for rig in rigs
    ]
    solve_many, solver_name = batch_solver()
    C.log(f"  batched solve: {solver_name}")
    single_time = None
    for count in s["batches"]:
        def run(count=count):
            nonlocal single_time
            stacked_problems = C.stack(problems[:count])
            stacked_params = C.stack(starts[:count])
            timing, out = C.time_call(
                lambda: solve_many(stacked_problems, stacked_params, OPTIONS), args.repeats
            )
            params, theta, cost, status, steps = out
            errors = []
            for b in range(count):
                rig, material = C.index(params, b).unpack(theta[b])
                errors.append(
                    C.accuracy(rig, material, rigs[b], capture.material, capture.center)["dir_err_deg"]
                )
            singles = [C.stack([start]) for start in starts[:count]]
            if single_time is None:  # a Python loop of single solves, for comparison
                single, _ = C.time_call(lambda: solve_starts(problems[0], singles[0], OPTIONS), args.repeats)
                single_time = single.median_s
            loop, _ = C.time_call(
                lambda: [solve_starts(problems[b], singles[b], OPTIONS) for b in range(count)],
                max(1, min(args.repeats, 3)),
            )
            return {
                "pixels": problems[0].num_used, "bucket": problems[0].num_pixels,
                "batch": count,
                "solver": solver_name,
                "first_s": timing.first_s,
                "compile_s": timing.compile_s,
                "solve_s": timing.median_s,
                "fits_per_s": count / timing.median_s,
                "loop_s": loop.median_s,
                "loop_fits_per_s": count / loop.median_s,
                "speedup_vs_loop": loop.median_s / timing.median_s,
                "max_steps_in_batch": int(np.max(steps)),
                "mean_steps": float(np.mean(steps)),
                "median_dir_err_deg": float(np.median(errors)),
            }
        guarded(rows, {"part": "batch", "size": s["batch_size"]}, run)
    return rows


EFFECT_CASES = {
    "diffuse": dict(ks=0.0),
    "+specular": dict(),
    "+point": dict(lights=(C.LightDef("directional", 30, 20), C.LightDef("point", 50, 150, 0.6))),
    "+area": dict(lights=(C.LightDef("directional", 30, 20), C.LightDef("area", 50, 150, 0.6, 3.5, 0.8))),
}


def part_effects(args, s) -> list[dict]:
    rows: list[dict] = []
    for label, overrides in EFFECT_CASES.items():
        def run(overrides=overrides):
            capture = C.build_capture("dir1", s["effects_size"], source=args.source, seed=500, **overrides)
            effects = C.effects_for(capture)
            free = C.free_for(effects)
            return solve_from_perturbed(capture, C.build(capture, effects), free, args.repeats)
        guarded(rows, {"part": "effects", "size": s["effects_size"], "effects": label}, run)
    return rows


# ------------------------------------------------------------------------------------------------ report


def fits(rows) -> dict:
    """Power-law exponents of each part."""
    out = {}
    ok = [r for r in rows if not r.get("error")]
    for part, x_key, y_keys in (("pixels", "pixels", ("solve_s", "per_step_s")),
                                ("lights", "lights", ("solve_s", "per_step_s")),
                                ("batch", "batch", ("solve_s",))):
        mine = [r for r in ok if r["part"] == part]
        for y_key in y_keys:
            if len(mine) >= 2:
                out[(part, y_key)] = C.power_law([r[x_key] for r in mine], [r[y_key] for r in mine])
    return out


def plot(rows, laws, path: Path, machine: dict):
    matplotlib = C.optional("matplotlib")
    if matplotlib is None:
        C.note("matplotlib not installed: no plot")
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if not r.get("error")]
    panels = [("pixels", "pixels", "foreground pixels P"), ("lights", "lights", "directional lights K"),
              ("batch", "batch", "batch size B")]
    panels = [p for p in panels if any(r["part"] == p[0] for r in ok)]
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(max(5.0 * len(panels), 8.0), 4.4), squeeze=False)
    for ax, (part, x_key, xlabel) in zip(axes[0], panels, strict=True):
        mine = [r for r in ok if r["part"] == part]
        x = np.array([r[x_key] for r in mine], float)
        for y_key, label in (
            ("solve_s", "solve time"),
            ("per_step_s", "time per step"),
            ("loop_s", "loop of singles"),
        ):
            y = np.array([r.get(y_key, np.nan) for r in mine], float)
            if not np.isfinite(y).any():
                continue
            law = laws.get((part, y_key))
            suffix = f" (k = {law['exponent']:.2f})" if law else ""
            ax.plot(x, y, "o-", label=label + suffix)
        if part == "batch":
            ax2 = ax.twinx()
            ax2.plot(x, [r["fits_per_s"] for r in mine], "s--", color="C3", label="fits/s (vmap)")
            ax2.set_ylabel("fits / s")
            ax2.set_yscale("log")
            ax2.legend(loc="lower right", fontsize=8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("seconds (steady state)")
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(fontsize=8, loc="upper left")
    fig.suptitle(f"lightfit solve scaling\n{machine['device']} ({machine['cpu']}), {machine['date']}, "
                 f"{machine['sweep']}", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.90))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


COLUMNS = {
    "pixels": [
        ("pixel_fraction", "fraction"),
        ("pixels", "P"),
        ("steps", "steps"),
        ("solve_s", "solve s"),
        ("per_step_s", "s / step"),
        ("compile_s", "compile s"),
        ("dir_err_deg", "dir err deg"),
        ("status", "status"),
        ("error", "error"),
    ],
    "lights": [
        ("lights", "K"),
        ("parameters", "params"),
        ("pixels", "P"),
        ("steps", "steps"),
        ("solve_s", "solve s"),
        ("per_step_s", "s / step"),
        ("compile_s", "compile s"),
        ("dir_err_deg", "dir err deg"),
        ("status", "status"),
        ("error", "error"),
    ],
    "batch": [
        ("batch", "B"),
        ("pixels", "P"),
        ("solve_s", "vmap s"),
        ("fits_per_s", "fits/s (vmap)"),
        ("loop_s", "loop s"),
        ("loop_fits_per_s", "fits/s (loop)"),
        ("speedup_vs_loop", "vmap speed-up"),
        ("max_steps_in_batch", "max steps"),
        ("mean_steps", "mean steps"),
        ("compile_s", "compile s"),
        ("median_dir_err_deg", "median dir err deg"),
        ("error", "error"),
    ],
    "effects": [
        ("effects", "effects"),
        ("parameters", "params"),
        ("pixels", "P"),
        ("steps", "steps"),
        ("solve_s", "solve s"),
        ("per_step_s", "s / step"),
        ("compile_s", "compile s"),
        ("dir_err_deg", "dir err deg"),
        ("status", "status"),
        ("error", "error"),
    ],
}


def write_report(rows, laws, path: Path, machine: dict, png) -> Path:
    sections = []
    titles = {"pixels": "Solve time vs foreground pixels", "lights": "Solve time vs number of lights",
              "batch": "Batch throughput (vmap over independent captures)", "effects": "Fit-side effect cost"}
    for part in PARTS:
        mine = [r for r in rows if r["part"] == part]
        if not mine:
            continue
        law_lines = []
        for (p, y_key), law in laws.items():
            if p == part:
                law_lines.append(
                    f"power law `{y_key} ∝ x^k`: k = {law['exponent']:.3f} (R² = {law['r2']:.3f})"
                )
        sizes = sorted({r.get("size") for r in mine if r.get("size")})
        head = f"Image size {', '.join(f'{s}²' for s in sizes)}. " + "; ".join(law_lines)
        sections.append((titles[part], head + "\n\n" + C.markdown_table(mine, COLUMNS[part])))
    if png:
        sections.append(("Plot", f"![scaling]({png.name})"))
    return C.write_markdown(path, "Scaling of the solve", machine, sections)


def row_key(row: dict) -> tuple:
    return (row.get("part"), row.get("size"), row.get("pixel_fraction"), row.get("lights"), row.get("batch"),
            row.get("effects"))


def parse(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=C.DEFAULT_OUT)
    parser.add_argument("--only", default=",".join(PARTS), help=f"comma list of parts: {','.join(PARTS)}")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--source", default="auto", choices=("auto", "data_synth", "numpy"))
    parser.add_argument("--seed", type=int, default=0, help="seed of the batch's random rigs and noise")
    parser.add_argument("--tag", default=None)
    parser.add_argument(
        "--append",
        action="store_true",
        help="merge into an existing CSV of the same tag (for a sweep split over invocations)",
    )
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    args.repeats = max(args.repeats, 1)
    s = settings(args.quick, jax.default_backend() != "cpu")
    machine = C.machine_info(args.quick)
    tag = args.tag or C.device_tag()
    parts = [p for p in args.only.split(",") if p]
    C.log(f"scaling on {machine['device']} ({machine['cpu']}, load {machine['load_avg_1_5_15']}): {parts}")
    csv_path = C.output_path(args.out, "scaling", ".csv", tag)
    earlier = C.previous_rows(csv_path, args.append)
    rows: list[dict] = []
    runners = {"pixels": part_pixels, "lights": part_lights, "batch": part_batch, "effects": part_effects}
    for part in parts:
        C.log(f"[{part}]")
        rows.extend(dict(row, measured=machine["date"]) for row in runners[part](args, s))
        C.write_csv(csv_path, C.merge_rows(earlier, rows, row_key), machine)  # survives a kill
    rows = C.merge_rows(earlier, rows, row_key)
    laws = fits(rows)
    for (part, y_key), law in laws.items():
        C.log(f"{part}: {y_key} ~ x^{law['exponent']:.3f} (R2 {law['r2']:.3f})")
    C.write_csv(csv_path, rows, machine)
    png = plot(rows, laws, C.output_path(args.out, "scaling", ".png", tag), machine)
    md = write_report(rows, laws, C.output_path(args.out, "scaling", ".md", tag), machine, png)
    C.log(f"wrote {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
