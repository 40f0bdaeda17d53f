"""What accuracy costs in time: sweep the knobs of a fit one at a time around a baseline, on fixed captures.

    python benchmarks/accuracy_vs_time.py              # full sweep (sizes 64..1024 on CPU, 256..2048 on GPU)
    python benchmarks/accuracy_vs_time.py --quick      # tiny sweep, one capture (~2 minutes on a CPU)
    python benchmarks/accuracy_vs_time.py --out DIR --captures dir1,area --knobs solver,max_steps

Captures (`common.CAPTURES`): ``dir1`` (sphere, 1 directional + ambient, Phong n=32: data_synth's
easy_sphere), ``dir_point`` (torus, directional + point + ambient), ``area`` (sphere, one area light +
ambient). Each is rendered at every resolution it is fitted at, with the same lights, material and noise
level.

Knobs (each varied alone; everything else at the baseline):

* ``resolution``: image side in pixels (the foreground pixel count ``P`` grows as its square);
* ``pixel_fraction``: fit a random subset of the usable pixels (`lightfit.FitOptions.pixel_fraction`);
* ``shading``: ``vertex`` (Gouraud: the shader runs on the mesh's vertices) vs ``pixel`` (the captures are
  rendered per pixel, so vertex shading also adds a model error);
* ``precision``: float64 runs in a child process started with ``JAX_ENABLE_X64=1`` (its own default
  tolerances, 1e-8/1e-6), so the float32 runs stay float32;
* ``solver``: Levenberg–Marquardt (baseline), Gauss–Newton, Dogleg, BFGS;
* ``tolerance``: ``atol`` (RMS step in Jacobi-scaled units, i.e. about standard errors), ``rtol = atol/100``;
* ``max_steps``: the solver step cap;
* ``n_starts``: how many closed-form candidates the solver starts from (vmapped).

Per run: the errors against the truth (direction in degrees; intensity, ambient, shininess and position
relative errors) and the error in units of the Cramér–Rao bound at the truth (``err_over_crb``: RMS over all
fitted entries of error / bound, about 1 for an efficient estimator; computed with all pixels and per-pixel
shading at that resolution). Errors are RMS over ``--trials`` noise draws (3 by default: new noise, light
tints and material tint from another seed; the first draw is the capture's own seed and the fit that is
timed). Timings:

* ``full_first_s``: the first full fit (trace + compile + run) -- ``compile_s = full_first_s - full_s``;
* ``full_s``: median of ``--repeats`` full fits after it: rasterize + compact + closed-form init + multi-start
  solve + re-weighted solve + covariance (`lightfit.fit_observations`);
* ``build_s`` (rasterize + compact), ``init_s`` (the engine's start construction alone,
  `lightfit.engine._starts`: closed-form candidates scored), ``solve_s`` (`lightfit.engine.solve_starts`
  alone, vmapped over as many of those starts as the full fit solved, ``result.starts``: the engine solves
  further starts only while the best is not adequate; already compiled): medians, each ended with
  ``jax.block_until_ready``; ``rest_s = full_s - build_s - init_s - solve_s`` is the re-weighted solve, the
  covariance and host work.

Outputs in ``--out`` (default benchmarks/results), tagged with the device (``_cpu``, ``_gpu-<card>``):
``accuracy_vs_time_<tag>.csv``, ``.md`` (tables and the machine) and ``.png`` (error vs time, log-log, one
marker per knob; needs matplotlib). Benchmarks measure; they never assert a time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common as C  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

import lightfit  # noqa: E402
from lightfit.engine import solve_starts  # noqa: E402

KNOBS = (
    "resolution",
    "pixel_fraction",
    "shading",
    "precision",
    "solver",
    "tolerance",
    "max_steps",
    "n_starts",
)


@dataclasses.dataclass(frozen=True)
class Config:
    capture: str
    size: int
    pixel_fraction: float = 1.0
    shading: str = "pixel"
    precision: str = "f32"
    solver: str = "lm"
    atol: float | None = None  # None: lightfit's default for the precision
    max_steps: int = 100
    n_starts: int = 4

    def options(self) -> lightfit.FitOptions:
        rtol = None if self.atol is None else self.atol / 100.0
        return lightfit.FitOptions(solver=self.solver, rtol=rtol, atol=self.atol, max_steps=self.max_steps,
                                   n_starts=self.n_starts, pixel_fraction=self.pixel_fraction)


def grids(backend: str, quick: bool) -> dict:
    gpu = backend != "cpu"
    if quick:
        return {"baseline_size": 64, "resolution": [96], "pixel_fraction": [0.25], "shading": ["vertex"],
                "precision": ["f64"], "solver": [], "tolerance": [], "max_steps": [], "n_starts": []}
    return {
        "baseline_size": 512 if gpu else 128,
        "resolution": [256, 1024, 2048] if gpu else [64, 256, 512, 1024],
        "pixel_fraction": [0.5, 0.2, 0.1, 0.03, 0.01],
        "shading": ["vertex"],
        "precision": ["f64"],
        "solver": ["gn", "dogleg", "bfgs"],
        "tolerance": [1e-1, 1e-2, 1e-4],
        "max_steps": [2, 4, 8, 16],
        "n_starts": [1, 2, 8],
    }


def configs_for(capture: str, grid: dict, knobs, baseline_size: int) -> list[tuple[str, str, Config]]:
    """``(knob, value label, config)``: the baseline first, then each knob's values."""
    base = Config(capture, baseline_size)
    out = [("baseline", "baseline", base)]
    for knob in knobs:
        for value in grid.get(knob, []):
            if knob == "resolution":
                if value == baseline_size:
                    continue
                cfg = dataclasses.replace(base, size=int(value))
            elif knob == "tolerance":
                cfg = dataclasses.replace(base, atol=float(value))
            else:
                cfg = dataclasses.replace(base, **{knob: value})
            out.append((knob, str(value), cfg))
    return out


# ------------------------------------------------------------------------------------------------ run


class Runner:
    """Builds captures, problems and bounds once per (capture, size) and runs configs."""

    def __init__(self, source: str, repeats: int, trials: int = 1):
        self.source = source
        self.repeats = repeats
        self.trials = max(trials, 1)
        self._captures: dict = {}
        self._crb: dict = {}

    def capture(self, name: str, size: int, trial: int = 0) -> C.Capture:
        key = (name, size, trial)
        if key not in self._captures:
            seed = None if trial == 0 else C.CAPTURES[name].seed + 7919 * trial
            self._captures[key] = C.build_capture(name, size, source=self.source, seed=seed)
        return self._captures[key]

    def crb(self, capture: C.Capture, trial: int):
        key = (capture.name, capture.size, trial)
        if key not in self._crb:
            effects = C.effects_for(capture, shading="pixel")
            problem = C.build(capture, effects)
            self._crb[key] = C.crb_at_truth(capture, problem, C.free_for(effects))
        return self._crb[key]

    def run(self, knob: str, label: str, cfg: Config) -> dict:
        row = {"capture": cfg.capture, "knob": knob, "value": label, "size": cfg.size,
               "pixel_fraction": cfg.pixel_fraction, "shading": cfg.shading, "precision": cfg.precision,
               "solver": cfg.solver, "max_steps": cfg.max_steps, "n_starts": cfg.n_starts}
        try:
            row.update(self._run(cfg))
        except Exception as error:  # e.g. out of memory at the largest size: record and go on
            row["error"] = f"{type(error).__name__}: {str(error).splitlines()[0][:200]}"
            traceback.print_exc()
        return row

    def _run(self, cfg: Config) -> dict:
        capture = self.capture(cfg.capture, cfg.size)
        options = cfg.options()
        full, result = C.time_call(lambda: C.full_fit(capture, options, shading=cfg.shading), self.repeats)
        effects = C.effects_for(capture, shading=cfg.shading)
        free = C.free_for(effects)
        build, problem = C.time_call(lambda: C.build(capture, effects, cfg.pixel_fraction, options.seed),
                                     self.repeats)
        init, starts = C.time_call(lambda: C.fit_starts(problem, free, options, capture.guess,
                                                        templates=capture.rig.lights), self.repeats)
        params = C.anchors(starts[:max(int(result.starts), 1)], free, problem.length_scale)
        solve, out = C.time_call(lambda: solve_starts(problem, params, options), self.repeats)
        _, _, solve_status, _, solve_steps = C.best_solution(out)
        rtol, atol = options.tolerances(problem.observed.dtype)
        row = {"source": capture.source, "pixels": problem.num_used, "bucket": problem.num_pixels,
               "rtol": rtol, "atol": atol,
               "status": result.status, "success": result.success, "steps": result.steps,
               "solve_status": lightfit.result.status_text(solve_status)[0], "solve_steps": solve_steps,
               "full_first_s": full.first_s, "full_s": full.median_s, "compile_s": full.compile_s,
               "build_s": build.median_s, "init_s": init.median_s, "solve_s": solve.median_s,
               "rest_s": full.median_s - build.median_s - init.median_s - solve.median_s,
               "repeats": len(full.times), "trials": self.trials}
        # Accuracy: RMS over noise draws (trial 0 is the fit timed above).
        errors = [C.accuracy(result.rig, result.material, capture.rig, capture.material, capture.center,
                             self.crb(capture, 0))]
        for trial in range(1, self.trials):
            other = self.capture(cfg.capture, cfg.size, trial)
            fitted = C.full_fit(other, options, shading=cfg.shading)
            errors.append(C.accuracy(fitted.rig, fitted.material, other.rig, other.material, other.center,
                                     self.crb(other, trial)))
        for key in errors[0]:
            values = np.array([e[key] for e in errors], np.float64)
            row[key] = float(np.sqrt(np.mean(values ** 2))) if np.isfinite(values).any() else float("nan")
        C.log(
            f"  {cfg.capture:9s} P={row['pixels']:7d} {cfg.precision} {cfg.solver:6s} "
            f"steps={row['steps']:3d} full {row['full_s']:.3g}s (first {row['full_first_s']:.3g}s) solve "
            f"{row['solve_s']:.3g}s dir {row['dir_err_deg']:.3g} deg  err/CRB {row['err_over_crb']:.3g}  "
            f"{result.status}"
        )
        return row


# ----------------------------------------------------------------------------------------------- main


def key(row: dict) -> tuple:
    """What identifies a run in a merged CSV."""
    return row["capture"], row["knob"], row["value"]


def parse(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sweep on one capture")
    parser.add_argument("--out", type=Path, default=C.DEFAULT_OUT, help="output folder")
    parser.add_argument("--captures", default=None, help="comma list of captures (default all; quick: dir1)")
    parser.add_argument("--knobs", default=None, help=f"comma list of knobs (default all: {','.join(KNOBS)})")
    parser.add_argument("--sizes", default=None, help="comma list of resolutions for the resolution knob")
    parser.add_argument(
        "--baseline-size", type=int, default=None, help="resolution of every other knob's runs"
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats after the first call (>= 3)")
    parser.add_argument("--trials", type=int, default=None,
                        help="noise draws per config for the errors (RMS over them; default 3, quick 1)")
    parser.add_argument("--source", default="auto", choices=("auto", "data_synth", "numpy"),
                        help="capture builder: data_synth (needs trimesh) or the NumPy fallback")
    parser.add_argument("--tag", default=None, help="file-name tag (default: the device, e.g. cpu)")
    parser.add_argument("--no-f64", action="store_true", help="skip the float64 child process")
    parser.add_argument(
        "--append",
        action="store_true",
        help="merge into an existing CSV of the same tag (for a sweep split over invocations)",
    )
    parser.add_argument(
        "--merge", type=Path, nargs="+", default=None, metavar="CSV",
        help="measure nothing: merge these CSVs (later ones win per capture/knob/value; e.g. parts run on "
        "separate machines of one kind) and write the CSV, Markdown and plot to --out with --tag",
    )
    parser.add_argument("--child-f64", type=Path, default=None, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def run_f64_child(args, captures, baseline_size) -> list[dict]:
    """Run the float64 configs in a fresh process with JAX_ENABLE_X64=1; returns its rows."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "rows.json"
        command = [sys.executable, str(Path(__file__).resolve()), "--child-f64", str(path),
                   "--captures", ",".join(captures), "--repeats", str(args.repeats), "--source", args.source,
                   "--trials", str(args.trials or (1 if args.quick else 3))]
        command += ["--baseline-size", str(baseline_size)] if baseline_size else []
        command += ["--quick"] if args.quick else []
        env = dict(os.environ, JAX_ENABLE_X64="1")
        C.log(f"float64 child: {' '.join(command[1:])}")
        completed = subprocess.run(command, env=env)
        if completed.returncode != 0 or not path.exists():
            C.note(f"float64 child failed (exit {completed.returncode}); no f64 rows")
            return []
        rows = json.loads(path.read_text())
        return [dict(row, measured=_now()) for row in rows]


def _now() -> str:
    import datetime
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def main(argv=None) -> int:
    args = parse(argv)
    trials = args.trials or (1 if args.quick else 3)
    runner = Runner(args.source, max(args.repeats, 1), trials)
    if args.child_f64 is not None:  # float64 child: only the precision knob's runs
        if not jax.config.jax_enable_x64:
            jax.config.update("jax_enable_x64", True)
        size = args.baseline_size or grids(jax.default_backend(), args.quick)["baseline_size"]
        rows = [runner.run("precision", "f64", Config(name, size, precision="f64"))
                for name in args.captures.split(",")]
        args.child_f64.write_text(json.dumps(rows))
        return 0

    if args.merge:
        return merge(args.merge, args.out, args.tag)
    captures = args.captures.split(",") if args.captures else (["dir1"] if args.quick else list(C.CAPTURES))
    knobs = args.knobs.split(",") if args.knobs else list(KNOBS)
    # The float64 child runs first, before this process initializes the backend: on a GPU, JAX preallocates
    # most of the device's memory per process, so the child would otherwise start with what is left.
    f64_rows = (
        run_f64_child(args, captures, args.baseline_size) if "precision" in knobs and not args.no_f64 else []
    )
    backend = jax.default_backend()
    grid = grids(backend, args.quick)
    baseline_size = args.baseline_size or grid["baseline_size"]
    if args.sizes:
        grid["resolution"] = [int(s) for s in args.sizes.split(",")]
    machine = C.machine_info(args.quick)
    machine["baseline"] = (
        f"{baseline_size}^2 px, f32, LM + Cholesky, default tolerances, max_steps 100, 4 starts"
    )
    C.log(f"accuracy_vs_time on {machine['device']} ({machine['cpu']}, load {machine['load_avg_1_5_15']}), "
          f"captures {captures}, knobs {knobs}")

    tag = args.tag or C.device_tag()
    csv_path = C.output_path(args.out, "accuracy_vs_time", ".csv", tag)
    earlier = C.previous_rows(csv_path, args.append)
    rows: list[dict] = []
    for name in captures:
        for knob, label, cfg in configs_for(
            name, grid, [k for k in knobs if k != "precision"], baseline_size
        ):
            C.log(f"[{name}] {knob} = {label}")
            rows.append(dict(runner.run(knob, label, cfg), measured=machine["date"]))
            C.write_csv(csv_path, C.merge_rows(earlier, rows + f64_rows, key), machine)  # survives a kill
    write_results(C.merge_rows(earlier, rows + f64_rows, key), args.out, tag, machine)
    return 0


def write_results(rows: list[dict], out: Path, tag: str, machine: dict) -> None:
    """The CSV, the plot (where matplotlib is installed) and the Markdown report of ``rows``."""
    csv_path = C.write_csv(C.output_path(out, "accuracy_vs_time", ".csv", tag), rows, machine)
    png_path = plot(rows, C.output_path(out, "accuracy_vs_time", ".png", tag), machine)
    md_path = write_report(rows, C.output_path(out, "accuracy_vs_time", ".md", tag), machine, png_path)
    C.log(f"wrote {len(rows)} rows: {csv_path}, {md_path}" + (f", {png_path}" if png_path else ""))


def merge(paths: list[Path], out: Path, tag: str | None) -> int:
    """Merge CSVs of split runs (rows keyed by capture/knob/value, later files win) into one result set.
    The machine block is the last file's, with every source's device and date listed."""
    rows: list[dict] = []
    machines = []
    for path in paths:
        rows = C.merge_rows(rows, C.read_csv(path), key)
        machines.append(C.read_machine(path))
    devices = {m.get("device") for m in machines}
    if len(devices) > 1:
        C.note(f"merging results of different devices: {sorted(map(str, devices))}")
    machine = dict(machines[-1])
    if os.environ.get("LIGHTFIT_COMMIT"):  # a copied tree's git metadata can lag behind the code that ran
        machine["lightfit_commit"] = os.environ["LIGHTFIT_COMMIT"]
    machine["merged_from"] = "; ".join(
        f"{path.name} ({m.get('device')}, {m.get('date')}, lightfit {m.get('lightfit_commit')})"
        for path, m in zip(paths, machines, strict=True)
    )
    write_results(rows, out, tag or paths[-1].stem.removeprefix("accuracy_vs_time_"), machine)
    return 0


# ---------------------------------------------------------------------------------------------- report


COLUMNS = [
    ("knob", "knob"),
    ("value", "value"),
    ("pixels", "P"),
    ("status", "status"),
    ("steps", "steps"),
    ("solve_steps", "solve steps"),
    ("full_s", "full fit s"),
    ("compile_s", "compile s"),
    ("build_s", "raster s"),
    ("init_s", "init s"),
    ("solve_s", "solve s"),
    ("dir_err_deg", "dir err deg"),
    ("err_over_crb", "err/CRB"),
    ("intensity_rel_err", "I rel err"),
    ("shininess_rel_err", "n rel err"),
    ("position_rel_err", "pos rel err"),
    ("error", "error"),
]


# An estimator whose RMS error over a few noise draws is within this factor of the Cramér–Rao bound is
# "at the bound": with 3 draws of 9-15 parameters, the RMS ratio of an efficient fit scatters by ~+-30%.
CRB_LEVEL = 1.5


def _number(row, key) -> float:
    value = row.get(key)
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else float("nan")


def frontier_text(subset: list[dict]) -> str:
    """In words: the Pareto frontier of direction error vs full-fit time, and the cheapest runs that stay at
    the Cramér–Rao bound on the baseline's data (same pixels: only how the fit is done changes)."""
    runs = [r for r in subset if not r.get("error") and np.isfinite(_number(r, "full_s"))
            and np.isfinite(_number(r, "dir_err_deg"))]
    if not runs:
        return "No finished runs."
    points = [(_number(r, "full_s"), _number(r, "dir_err_deg")) for r in runs]
    front = [runs[i] for i in pareto_front(points)]

    def label(r):
        return (
            f"{r['knob']}={r['value']} ({C.fmt(_number(r, 'full_s'))} s, {C.fmt(_number(r, 'dir_err_deg'))} "
            f"deg, err/CRB {C.fmt(_number(r, 'err_over_crb'))})"
        )

    text = "Pareto frontier, direction error vs full-fit time: " + "; ".join(label(r) for r in front) + "."
    base = next((r for r in runs if r["knob"] == "baseline"), None)
    if base is not None:
        same_data = [r for r in runs if r.get("pixels") == base.get("pixels")
                     and _number(r, "err_over_crb") <= CRB_LEVEL]
        if same_data:
            cheapest = min(same_data, key=lambda r: _number(r, "full_s"))
            solve = min(same_data, key=lambda r: _number(r, "solve_s"))
            text += (
                f" Cheapest at the bound (err/CRB <= {CRB_LEVEL}) on the baseline's {base.get('pixels')} "
                f"pixels: full fit {label(cheapest)}; solve alone {solve['knob']}={solve['value']} "
                f"({C.fmt(_number(solve, 'solve_s'))} s)."
            )
    return text


def write_report(rows, path: Path, machine: dict, png_path) -> Path:
    sections = []
    for name in dict.fromkeys(row["capture"] for row in rows):
        order = ("baseline",) + KNOBS  # rows of split runs arrive in any order: baseline first, knob by knob
        subset = sorted((row for row in rows if row["capture"] == name),
                        key=lambda row: order.index(row["knob"]) if row["knob"] in order else len(order))
        base = next((row for row in subset if row["knob"] == "baseline"), subset[0])
        description = C.CAPTURES[name].description
        source = base.get("source", "")
        crb = base.get("crb_dir_deg")
        trials = base.get("trials", 1)
        head = f"{description}; built with {source}; errors are RMS over {trials} noise draw(s)." + (
            f" Cramér–Rao bound on the direction at the baseline: {C.fmt(crb)} deg."
            if isinstance(crb, float) and np.isfinite(crb) else ""
        )
        sections.append((f"{name}", head + "\n\n" + frontier_text(subset) + "\n\n"
                         + C.markdown_table(subset, COLUMNS)))
    sections.append(
        (
            "Columns",
            (
                "`full fit s`: median steady-state time of the whole fit (rasterize + compact + closed-form "
                "init + multi-start solve + re-weighted solve + covariance); `compile s`: first call minus "
                "that; `raster s`, `init s`, `solve s`: the steps alone (solve = "
                "`lightfit.engine.solve_starts` "
                "from as many of the engine's starts as the full fit solved); "
                "`dir err deg`: largest angle between fitted and true light "
                "directions (from the object center for point/area lights); `err/CRB`: RMS over all fitted "
                "entries of error / Cramér–Rao bound at the truth (≈ 1 for an efficient fit; all pixels, "
                "per-pixel shading); `I rel err`, `n rel err`, `pos rel err`: largest relative errors of "
                "intensities, shininess and point/area positions. Errors are RMS over the noise draws "
                "(`--trials`; the first is the timed fit); with few draws they scatter by about the CRB. "
                "`steps` counts every solve of the full fit (starts and re-weighting); `solve steps` "
                "the solve alone (so a `max_steps` cap shows there)."
            ),
        )
    )
    if png_path:
        sections.append(("Plot", f"![error vs time]({png_path.name})"))
    return C.write_markdown(path, "Accuracy vs time", machine, sections)


MARKERS = {"baseline": "*", "resolution": "o", "pixel_fraction": "s", "shading": "D", "precision": "P",
           "solver": "^", "tolerance": "v", "max_steps": "<", "n_starts": ">"}


def pareto_front(points):
    """Indices of the non-dominated points (lower time and lower error), by time."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], float("inf")
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def plot(rows, path: Path, machine: dict):
    matplotlib = C.optional("matplotlib")
    if matplotlib is None:
        C.note("matplotlib not installed: no plot")
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(row["capture"] for row in rows))
    metrics = [("dir_err_deg", "direction error (deg)"), ("err_over_crb", "error / Cramér–Rao bound (RMS)")]
    fig, axes = plt.subplots(
        len(metrics), len(names), figsize=(max(5.2 * len(names), 8.0), 4.2 * len(metrics)), squeeze=False
    )
    val = _number

    def usable(row, key):
        return np.isfinite(val(row, key)) and val(row, key) > 0

    for col, name in enumerate(names):
        subset = [r for r in rows if r["capture"] == name and not r.get("error") and usable(r, "full_s")]
        base = next((r for r in subset if r["knob"] == "baseline"), None)
        for row_index, (metric, label) in enumerate(metrics):
            ax = axes[row_index][col]
            points = [(val(r, "full_s"), val(r, metric)) for r in subset if usable(r, metric)]
            for knob, marker in MARKERS.items():
                mine = [r for r in subset if r["knob"] == knob and usable(r, metric)]
                if knob != "baseline" and mine and base is not None and usable(base, metric):
                    mine = mine + [base]
                if not mine:
                    continue
                ax.scatter([val(r, "full_s") for r in mine], [val(r, metric) for r in mine], marker=marker,
                           s=90 if knob == "baseline" else 45,
                           label=knob if col == 0 and row_index == 0 else None, zorder=3)
                for r in mine:
                    if r["knob"] == knob and knob != "baseline":
                        ax.annotate(str(r["value"]), (val(r, "full_s"), val(r, metric)), fontsize=7,
                                    xytext=(3, 3), textcoords="offset points")
            if points:
                front = pareto_front(points)
                ax.plot([points[i][0] for i in front], [points[i][1] for i in front], "--", color="gray",
                        lw=1, zorder=1)
            if metric == "err_over_crb":
                ax.axhline(1.0, color="k", lw=0.6, ls=":")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # labels of 2..9 x 10^k overlap
            ax.set_xlabel("full fit time, steady state (s)")
            ax.set_ylabel(label)
            ax.set_title(f"{name}: {label.split(' (')[0]}", fontsize=10)
            ax.grid(True, which="both", alpha=0.25)
    fig.legend(loc="lower center", ncol=min(len(MARKERS), 5), fontsize=8)
    fig.suptitle(f"lightfit accuracy vs time\n{machine['device']} ({machine['cpu']}), {machine['date']}\n"
                 f"{machine['sweep']}", fontsize=9)
    fig.tight_layout(rect=(0, 0.08, 1, 0.93))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    sys.exit(main())
