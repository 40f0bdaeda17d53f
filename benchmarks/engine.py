"""The fit engine's measurements (issue 13), side by side in one run, compilation and steady state apart.

    PYTHONPATH=. python benchmarks/engine.py                              # CPU: 64,128,256; batch 1,16,64
    PYTHONPATH=. python benchmarks/engine.py --suite                      # + `lightfit fit` over the suite
    PYTHONPATH=. python benchmarks/engine.py --device-label gpu-h100 --sizes 512,2048 --batch 1,64,1024
    PYTHONPATH=. python benchmarks/engine.py --quick                      # smoke run (tiny, not for numbers)

The scene: a unit icosphere (4 subdivisions, smooth normals) filling ~75% of a square view, one directional
light 30 deg off the camera + ambient, Phong (kd (0.7, 0.6, 0.5), ks 0.3, n = 32), linear sensor, 1%
Gaussian read noise (``NoiseModel(read_sigma=0.01, bit_depth=32, srgb=False)``, known to the fit); the fit
is given the material with n = 10 (shininess free, its closed-form ladder starts the search) and default
`lightfit.FitOptions`. Parts (``--only``; all but ``suite`` by default):

* ``whole``: per image size, a whole fit = ``lightfit.build_problem`` (rasterize + compact, pixels padded to
  their bucket) + ``lightfit.fit_batch`` of one (the engine program: starts, solves, re-weighting,
  covariance; then the host's words). The first call (compilation) apart; steady state = median of
  ``--repeats`` fits, each on a fresh noise draw (the same bucket). Columns ``build_s``, ``engine_s``
  (`BatchStats.solve_s`), ``words_s`` (`BatchStats.assess_s`), ``whole_s`` (all of it, wall).
* ``scipy``: beside it, on the last draw's pixels, ``scipy.optimize.least_squares(method="lm")`` on a NumPy
  Phong shader of the same model over the problem's compacted G-buffer (normal, view_dir, albedo; real pixels
  only), same whitening, parameters direction (2 tangent angles), log RGB intensity, log RGB ambient,
  ``log(n - 1)``, forward-difference Jacobian (``benchmarks/peers.py``'s `NumpyModel`, ``x_scale="jac"``),
  started from the engine's own best closed-form start (`lightfit.engine._starts` with ``n_starts=1``, as
  ``common.fit_starts`` gives it). Both final costs are evaluated by the one NumPy cost; ``ratio_whole`` =
  scipy time / lightfit's whole fit of that same draw (rasterize included), ``ratio_engine`` = scipy time /
  its engine alone.
* ``fresh``: a fresh process's first fit (``python -c "import lightfit ...; fit_observations(...)"``, 64²
  by default), wall time of the subprocess (interpreter start and import included), with
  ``LIGHTFIT_CACHE_DIR`` set to an empty temporary folder and `lightfit.cache.enable_compilation_cache`
  called first (cold), then again with the same folder (warm); first with ``LIGHTFIT_PROGRAM_STORE=off``
  (warm: the compiled executables from the cache, every program traced, as before
  `lightfit.program_store`), then with the store in a folder of its own (warm: the traced programs too),
  then the store with ``LIGHTFIT_XLA_OPTIONS=fast-compile`` (`lightfit.compiler`).
* ``batch``: B captures of 64² (same mesh, camera and material; per member a random light direction within
  40 deg of the camera and its own noise), ``lightfit.fit_batch`` in steady state (median of repeats, the
  first call apart): fits/s = B / wall time, with the engine and host parts (words: the results;
  member inputs: the rest, each member's engine input and the grouping).
* ``suite`` (``--suite``): ``lightfit fit DIR... --no-plots --quiet`` over the data_synth suite
  (``data_synth.suite.write_suite``, 14 captures; ``--suite-tier`` to choose tiers) as a subprocess, cold
  (empty ``--cache-dir``) then warm (same folder).

Outputs: ``--out``/engine_<label>.csv and .md (label ``--device-label``, default ``cpu`` or ``gpu-<card>``),
headed by the machine, jax version, date and the load average at the start. A benchmark measures; nothing
here asserts a time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
# On a GPU JAX preallocates 75% of the device's memory per process: off, so that the fresh-process and suite
# children (subprocesses started while this one holds the GPU) can allocate too. Inherited by the children.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import lightfit as lf  # noqa: E402

VIEW = np.array([0.3, 0.35, 1.0]) / np.linalg.norm([0.3, 0.35, 1.0])
FOV = 40.0
MATERIAL = lf.Material(ka=(0.7, 0.6, 0.5), kd=(0.7, 0.6, 0.5), ks=0.3, shininess=32.0)
GUESS = lf.Material(ka=(0.7, 0.6, 0.5), kd=(0.7, 0.6, 0.5), ks=0.3, shininess=10.0)
NOISE = lf.NoiseModel(gain=0.0, read_sigma=0.01, bit_depth=32, srgb=False)
KINDS = ("directional",)


# ------------------------------------------------------------------------------------------- the scene


def _sphere_mesh():
    from benchmarks.common import icosphere

    vertices, faces = icosphere(4)
    return lf.Mesh.from_arrays(vertices.astype(np.float32), faces, vertices.astype(np.float32))


def _rotate(d: np.ndarray, degrees: float, azimuth: float = 0.0) -> np.ndarray:
    d = d / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - helper @ d * d
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    a, b = math.radians(degrees), math.radians(azimuth)
    return math.cos(a) * d + math.sin(a) * (math.cos(b) * e1 + math.sin(b) * e2)


class Scene:
    """The benchmark sphere at ``size``², its true rig and clean linear image (rendered once)."""

    def __init__(self, size: int, mesh=None, direction_deg: float = 30.0, azimuth: float = 20.0):
        self.size = size
        self.mesh = mesh if mesh is not None else _sphere_mesh()
        distance = 1.0 / math.sin(0.75 * math.radians(FOV) / 2.0)
        self.camera = lf.Camera.look_at(VIEW * distance, fov_y_degrees=FOV, width=size, height=size)
        self.effects, self.free, self.held = lf.prepare(self.mesh, GUESS, kinds=KINDS)
        direction = _rotate(VIEW, direction_deg, azimuth)
        self.rig = self.truth(direction)
        self.clean = self.render(self.rig)

    @staticmethod
    def truth(direction) -> lf.LightRig:
        return lf.LightRig(
            [lf.DirectionalLight(direction, (0.62, 0.6, 0.57))], lf.AmbientLight((0.06, 0.06, 0.07))
        )

    def render(self, rig) -> np.ndarray:
        gbuffer = lf.rasterize(self.mesh, self.camera)
        image = np.asarray(lf.shade(gbuffer, rig, MATERIAL, self.effects), np.float64)
        return np.where(np.asarray(gbuffer.mask)[..., None], image, 0.0)

    def photo(self, rng: np.random.Generator) -> np.ndarray:
        noisy = self.clean + rng.normal(0.0, NOISE.read_sigma, self.clean.shape)
        return np.clip(noisy, 0.0, 1.0).astype(np.float32)

    def build(self, pixels: np.ndarray):
        problem, _ = lf.build_problem(
            self.mesh, GUESS, [lf.Observation(self.camera, pixels)], self.effects, lf.Sensor(), NOISE
        )
        return jax.block_until_ready(problem)


def whole_fit(scene: Scene, pixels: np.ndarray, options: lf.FitOptions) -> dict:
    """One whole fit, timed in its parts."""
    start = time.perf_counter()
    problem = scene.build(pixels)
    built = time.perf_counter()
    (result,), stats = lf.fit_batch(
        [problem], scene.free, options=options, noises=[NOISE], helds=[scene.held]
    )
    done = time.perf_counter()
    if isinstance(result, Exception):
        raise result
    return dict(
        problem=problem,
        result=result,
        build_s=built - start,
        engine_s=stats.solve_s,
        words_s=stats.assess_s,
        whole_s=done - start,
    )


def direction_error(rig, truth) -> float:
    return float(
        lf.angle_between_deg(np.asarray(rig.lights[0].direction), np.asarray(truth.lights[0].direction))
    )


# ------------------------------------------------------------------------------------------------ parts


def part_whole(args, rows: list, log) -> dict:
    """Whole fits per size (and the scipy peer beside each); returns the last problems for reuse."""
    options = lf.FitOptions()
    mesh = _sphere_mesh()
    for size in args.sizes:
        scene = Scene(size, mesh)
        rng = np.random.default_rng(args.seed + size)
        first = whole_fit(scene, scene.photo(rng), options)
        runs = [whole_fit(scene, scene.photo(rng), options) for _ in range(args.repeats)]
        buckets = sorted({run["problem"].num_pixels for run in runs})
        med = {
            key: statistics.median(run[key] for run in runs)
            for key in ("build_s", "engine_s", "words_s", "whole_s")
        }
        last = runs[-1]
        result = last["result"]
        errors = [direction_error(run["result"].rig, scene.rig) for run in runs]
        row = {
            "part": "whole",
            "size": size,
            "pixels": last["problem"].num_used,
            "bucket": "/".join(str(b) for b in buckets),
            "repeats": len(runs),
            "first_whole_s": first["whole_s"],
            "first_build_s": first["build_s"],
            "first_engine_s": first["engine_s"],
            "compile_s": max(first["whole_s"] - med["whole_s"], 0.0),
            **med,
            "min_whole_s": min(run["whole_s"] for run in runs),
            "status": result.status,
            "steps": result.steps,
            "starts": result.starts,
            "steps_all": "/".join(str(run["result"].steps) for run in runs),
            "starts_all": "/".join(str(run["result"].starts) for run in runs),
            "dir_err_deg": statistics.median(errors),
            "dir_err_max_deg": max(errors),
            "reduced_chi2": float(result.reduced_chi2),
            "misfit": float(result.misfit_ratio),
            "crb_dir_deg": result.direction_std_deg[0],
        }
        log(
            f"[whole {size}²] {row['pixels']} px (bucket {row['bucket']}): first {first['whole_s']:.2f} s; "
            f"steady {med['whole_s'] * 1e3:.1f} ms = build {med['build_s'] * 1e3:.1f} + engine "
            f"{med['engine_s'] * 1e3:.1f} + words {med['words_s'] * 1e3:.1f} ms; {result.status}, "
            f"{result.steps} steps, dir err {row['dir_err_deg']:.4f} deg"
        )
        if "breakdown" in args.only:
            row.update(breakdown(args, scene, last, log))
        if "scipy" in args.only and last["problem"].num_used <= args.scipy_max_pixels:
            row.update(scipy_peer(args, scene, last, log))
        rows.append(row)


def _median_call(fn, repeats: int):
    """First call apart, then the median of ``repeats`` calls (each blocked until ready)."""
    started = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - started
    times = []
    for _ in range(max(repeats, 1)):
        started = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - started)
    return first, statistics.median(times), out


def breakdown(args, scene: Scene, run: dict, log) -> dict:
    """Where the engine's time goes, on the last draw's problem: the engine's start construction alone
    (`lightfit.engine._starts`, jitted by itself: candidates x shininess ladder scored in closed form) and one
    `lightfit.engine.solve_starts` solve from its best start (default options)."""
    from benchmarks import common as C
    from lightfit.engine import solve_starts

    problem, options = run["problem"], lf.FitOptions()
    _, starts_s, starts = _median_call(lambda: C.fit_starts(problem, scene.free, options, noise=NOISE), 3)
    anchors = C.anchors(starts[:1], scene.free, problem.length_scale)
    _, solve_s, out = _median_call(lambda: solve_starts(problem, anchors, options), 3)
    steps = int(np.asarray(out[4])[0])
    log(
        f"  breakdown: engine starts alone {starts_s * 1e3:.1f} ms; one solve from the best start "
        f"{solve_s * 1e3:.1f} ms ({steps} steps, {solve_s / max(steps, 1) * 1e3:.2f} ms/step)"
    )
    return {
        "starts_s": starts_s,
        "solve1_s": solve_s,
        "solve1_steps": steps,
        "ms_per_step": 1e3 * solve_s / max(steps, 1),
    }


def scipy_peer(args, scene: Scene, run: dict, log) -> dict:
    """SciPy LM on the same pixels from the engine's own best closed-form start."""
    from scipy.optimize import least_squares

    from benchmarks import common as C
    from benchmarks.peers import NumpyModel, Recorder

    problem, result = run["problem"], run["result"]
    # the best start (first): the engine keeps a reserve beside its n_starts
    start_rig, start_material = C.fit_starts(problem, scene.free, lf.FitOptions(n_starts=1), noise=NOISE)[0]
    param = lf.Parameterization.anchored(start_rig, start_material, scene.free, problem.length_scale)
    start_rig, start_material = param.unpack(param.zeros())  # floored / normalized: what the solver sees
    model = NumpyModel(problem, scene.free, start_rig, start_material)
    times, solution = [], None
    for _ in range(max(args.scipy_repeats, 1)):
        recorder = Recorder(model)
        started = time.perf_counter()
        solution = least_squares(
            recorder.fun, np.zeros(model.size), jac=recorder.jac, method="lm", x_scale="jac"
        )
        times.append(time.perf_counter() - started)
    lights, _, _ = model.unpack(solution.x)
    scipy_dir = float(lf.angle_between_deg(lights[0][1], np.asarray(scene.rig.lights[0].direction)))
    cost_scipy = model.cost(solution.x)
    cost_lightfit = model.cost(model.x_of(result.rig, result.material))
    scipy_s = statistics.median(times)
    out = {
        "scipy_s": scipy_s,
        "scipy_nfev": int(solution.nfev),
        "scipy_status": int(solution.status),
        "scipy_dir_err_deg": scipy_dir,
        "start_dir_err_deg": direction_error(start_rig, scene.rig),
        "lightfit_dir_err_deg": direction_error(result.rig, scene.rig),
        "dchi2_lightfit_minus_scipy": 2.0 * (cost_lightfit - cost_scipy),
        "ratio_whole": scipy_s / run["whole_s"],
        "ratio_engine": scipy_s / max(run["engine_s"], 1e-12),
    }
    log(
        f"  scipy lm {scipy_s * 1e3:.1f} ms ({solution.nfev} evaluations), dir err {scipy_dir:.4f} deg "
        f"(lightfit {out['lightfit_dir_err_deg']:.4f}); "
        f"chi2 lightfit - scipy {out['dchi2_lightfit_minus_scipy']:.3g}; "
        f"scipy / lightfit whole {out['ratio_whole']:.2f}x, / engine {out['ratio_engine']:.2f}x"
    )
    return out


FRESH_CHILD = r"""
import os, sys, time, json
t0 = time.perf_counter()
sys.path.insert(0, {root!r})
import lightfit, lightfit.cache
lightfit.cache.enable_compilation_cache(os.environ["LIGHTFIT_CACHE_DIR"])
from benchmarks.engine import Scene, GUESS, NOISE
import numpy as np
t1 = time.perf_counter()
scene = Scene({size})
pixels = scene.photo(np.random.default_rng(0))
t2 = time.perf_counter()
observation = lightfit.Observation(scene.camera, pixels)
result = lightfit.fit_observations(scene.mesh, GUESS, [observation], kinds=("directional",),
                                   noise=NOISE)
t3 = time.perf_counter()
print("RESULT " + json.dumps(dict(import_s=t1 - t0, scene_s=t2 - t1, fit_s=t3 - t2, status=result.status)))
"""


def _child_env(**extra) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra)
    return env


def part_fresh(args, rows: list, log) -> None:
    code = FRESH_CHILD.format(root=str(ROOT), size=args.fresh_size)
    # Without the program store first, in a cache folder of its own (the warm process before
    # `lightfit.program_store`: compiled executables from the cache, every program traced), the baseline of
    # the same run; then with it in another folder (warm: the traced programs from it too). A cache filled
    # with the store holds the executables of the stored programs' calls, not those of the traced ones.
    # Last, the store with ``LIGHTFIT_XLA_OPTIONS=fast-compile`` (`lightfit.compiler`: no LLVM optimization,
    # for a process that compiles more than it runs).
    for store, xla in (("off", "default"), ("on", "default"), ("on", "fast-compile")):
        with tempfile.TemporaryDirectory(prefix="lightfit-cache-") as cache:
            for phase in ("cold", "warm"):
                _fresh_child(args, rows, log, code, cache, store, phase, xla)


def _fresh_child(args, rows: list, log, code: str, cache: str, store: str, phase: str, xla: str) -> None:
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", code],
        env=_child_env(LIGHTFIT_CACHE_DIR=cache, LIGHTFIT_PROGRAM_STORE=store, LIGHTFIT_XLA_OPTIONS=xla),
        capture_output=True,
        text=True,
        timeout=args.child_timeout,
    )
    wall = time.perf_counter() - started
    inner = {}
    for line in done.stdout.splitlines():
        if line.startswith("RESULT "):
            inner = json.loads(line[7:])
    if done.returncode != 0:
        log(f"[fresh {phase}] failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
    entries = sum(1 for _ in Path(cache).rglob("*") if _.is_file() and _.parent.name != "programs")
    programs = sum(1 for _ in Path(cache, "programs").glob("*.program"))
    rows.append(
        {
            "part": "fresh",
            "phase": phase,
            "program_store": store,
            "xla_options": xla,
            "size": args.fresh_size,
            "wall_s": wall,
            "import_s": inner.get("import_s"),
            "scene_s": inner.get("scene_s"),
            "fit_s": inner.get("fit_s"),
            "status": inner.get("status"),
            "cache_files": entries,
            "stored_programs": programs,
            "rc": done.returncode,
        }
    )
    log(
        f"[fresh {phase}, program store {store}, xla options {xla}] process wall {wall:.2f} s "
        f"(import {inner.get('import_s', float('nan')):.2f} s, "
        f"first fit {inner.get('fit_s', float('nan')):.2f} s), cache files {entries}, stored "
        f"programs {programs}"
    )


def part_batch(args, rows: list, log) -> None:
    from lightfit.problem import model_values

    scene = Scene(args.batch_size)
    rng = np.random.default_rng(args.seed)
    base = scene.build(scene.photo(rng))
    options = lf.FitOptions()
    largest = max(args.batch)
    directions = np.stack([_rotate(VIEW, rng.uniform(0, 40), rng.uniform(0, 360)) for _ in range(largest)])
    noise = rng.normal(0.0, NOISE.read_sigma, (largest,) + base.observed.shape).astype(np.float32)

    @jax.jit
    def observe(direction, draw):
        model = model_values(base, Scene.truth(direction), MATERIAL)
        return jnp.clip(model + draw, 0.0, 1.0) * base.valid[:, None]

    observed = np.asarray(jax.vmap(observe)(jnp.asarray(directions, base.observed.dtype), jnp.asarray(noise)))
    problems = [base.with_observed(jnp.asarray(observed[i])) for i in range(largest)]
    truths = [Scene.truth(d) for d in directions]
    for count in args.batch:
        members = problems[:count]

        def run(members=members):
            started = time.perf_counter()
            results, stats = lf.fit_batch(members, scene.free, options=options, noises=[NOISE] * len(members))
            return time.perf_counter() - started, results, stats

        first_s, _, _ = run()
        timed = [run() for _ in range(args.batch_repeats)]
        wall = statistics.median(t for t, _, _ in timed)
        _, results, stats = timed[-1]
        ok = [r for r in results if not isinstance(r, Exception)]
        errors = [
            direction_error(r.rig, truths[i]) for i, r in enumerate(results) if not isinstance(r, Exception)
        ]
        row = {
            "part": "batch",
            "size": args.batch_size,
            "batch": count,
            "pixels": base.num_used,
            "bucket": base.num_pixels,
            "first_s": first_s,
            "steady_s": wall,
            "fits_per_s": count / wall,
            "engine_s": stats.solve_s,
            "words_s": stats.assess_s,
            # the rest of the wall time: each member's engine input and the grouping (host work)
            "inputs_s": max(timed[-1][0] - stats.solve_s - stats.assess_s, 0.0),
            "engine_fits_per_s": count / max(stats.solve_s, 1e-12),
            "success": sum(bool(r.success) for r in ok) / count,
            "dir_err_median_deg": float(np.median(errors)) if errors else None,
            "dir_err_max_deg": float(np.max(errors)) if errors else None,
            "repeats": len(timed),
        }
        rows.append(row)
        log(
            f"[batch {count}] first {first_s:.2f} s; steady {wall * 1e3:.1f} ms = "
            f"{row['fits_per_s']:.1f} fits/s "
            f"(engine {stats.solve_s * 1e3:.1f} ms, words {stats.assess_s * 1e3:.1f} ms); success "
            f"{row['success']:.2f}, dir err median {row['dir_err_median_deg']:.4f} "
            f"max {row['dir_err_max_deg']:.3f}"
        )


def part_suite(args, rows: list, log) -> None:
    from data_synth.suite import select, write_suite

    tiers = args.suite_tier.split(",") if args.suite_tier else None
    with tempfile.TemporaryDirectory(prefix="lightfit-suite-") as work:
        work = Path(work)
        write_suite(work / "suite", tiers=tiers)
        captures = sorted(p for p in (work / "suite").iterdir() if p.is_dir())
        log(f"[suite] {len(captures)} captures ({', '.join(s.name for s in select(tiers))})")
        cache = work / "cache"
        for phase in ("cold", "warm"):
            command = [
                sys.executable,
                "-m",
                "lightfit",
                "fit",
                *map(str, captures),
                "--out",
                str(work / phase),
                "--no-plots",
                "--quiet",
                "--cache-dir",
                str(cache),
            ]
            started = time.perf_counter()
            done = subprocess.run(
                command, env=_child_env(), capture_output=True, text=True, timeout=args.child_timeout
            )
            wall = time.perf_counter() - started
            problems = [line for line in done.stderr.splitlines() if "error" in line.lower()]
            if done.returncode != 0:  # lightfit fit exits 1 when a capture did not converge: say which
                log(f"[suite {phase}] rc {done.returncode}: " + " | ".join(problems[-14:]))
            rows.append(
                {
                    "part": "suite",
                    "phase": phase,
                    "captures": len(captures),
                    "wall_s": wall,
                    "per_capture_s": wall / max(len(captures), 1),
                    "rc": done.returncode,
                    "errors": " | ".join(problems[-14:])[:500],
                    "cache_files": sum(1 for _ in cache.rglob("*") if _.is_file()),
                }
            )
            log(
                f"[suite {phase}] lightfit fit over {len(captures)} captures: {wall:.1f} s "
                f"(rc {done.returncode})"
            )


# ------------------------------------------------------------------------------------------------ output


def default_label() -> str:
    device = jax.devices()[0]
    if device.platform == "cpu":
        return "cpu"
    match = re.search(r"([A-Za-z]\d{2,4})", device.device_kind)
    return f"gpu-{(match.group(1) if match else device.device_kind).lower()}"


def machine(load: str) -> dict:
    from benchmarks import common as C

    info = C.machine_info(False)
    info.pop("sweep", None)
    info["load_avg_1_5_15"] = f"{load} at the start (shared machine: other work may run beside it)"
    info["x64"] = bool(jax.config.jax_enable_x64)
    return info


WHOLE_COLUMNS = [
    ("size", "size"),
    ("pixels", "pixels"),
    ("bucket", "bucket"),
    ("first_whole_s", "first call s"),
    ("first_engine_s", "of which engine s"),
    ("whole_s", "steady whole s"),
    ("build_s", "raster+build s"),
    ("engine_s", "engine s"),
    ("words_s", "words s"),
    ("steps_all", "steps (each repeat)"),
    ("starts", "starts"),
    ("starts_s", "engine starts alone s"),
    ("solve1_s", "1 solve s"),
    ("ms_per_step", "ms/step"),
    ("dir_err_deg", "dir err °"),
    ("scipy_s", "scipy lm s"),
    ("scipy_nfev", "scipy nfev"),
    ("scipy_dir_err_deg", "scipy dir err °"),
    ("dchi2_lightfit_minus_scipy", "Δχ² lightfit−scipy"),
    ("ratio_whole", "scipy / whole"),
    ("ratio_engine", "scipy / engine"),
]
FRESH_COLUMNS = [
    ("phase", "cache"),
    ("program_store", "program store"),
    ("xla_options", "xla options"),
    ("size", "size"),
    ("wall_s", "process wall s"),
    ("import_s", "import s"),
    ("scene_s", "render truth s"),
    ("fit_s", "first fit s"),
    ("cache_files", "cache files"),
    ("stored_programs", "stored programs"),
    ("status", "status"),
]
BATCH_COLUMNS = [
    ("batch", "B"),
    ("size", "size"),
    ("bucket", "bucket"),
    ("first_s", "first call s"),
    ("steady_s", "steady s"),
    ("fits_per_s", "fits/s"),
    ("engine_s", "engine s"),
    ("engine_fits_per_s", "engine fits/s"),
    ("words_s", "words s"),
    ("inputs_s", "member inputs s"),
    ("success", "success"),
    ("dir_err_median_deg", "dir err median °"),
    ("dir_err_max_deg", "dir err max °"),
]
SUITE_COLUMNS = [
    ("phase", "cache"),
    ("captures", "captures"),
    ("wall_s", "wall s"),
    ("per_capture_s", "s/capture"),
    ("cache_files", "cache files"),
    ("rc", "exit"),
]


def write(args, rows: list, info: dict) -> tuple[Path, Path]:
    from benchmarks import common as C

    args.out.mkdir(parents=True, exist_ok=True)
    if args.before is not None:  # an earlier run beside this one: label this run's rows with its commit
        for row in rows:
            row.setdefault("run", info["lightfit_commit"])
    csv_path = C.write_csv(args.out / f"engine_{args.label}.csv", rows, info)
    sections = []
    if args.before is not None:
        def with_run(columns):
            return [("run", "lightfit")] + columns
    else:
        def with_run(columns):
            return columns
    for part, columns, heading in (
        ("whole", WHOLE_COLUMNS, "Whole fit per size (+ SciPy lm on the same pixels)"),
        ("fresh", FRESH_COLUMNS, "Fresh process, first fit"),
        ("batch", BATCH_COLUMNS, "Batch throughput (fit_batch)"),
        ("suite", SUITE_COLUMNS, "lightfit fit over the data_synth suite"),
    ):
        mine = [row for row in rows if row["part"] == part]
        if mine:
            sections.append((heading, C.markdown_table(mine, with_run(columns))))
    setup = __doc__.split("\n\n", 2)[2].split("Outputs:")[0]
    md_path = C.write_markdown(
        args.out / f"engine_{args.label}.md",
        f"Fit engine ({args.label})",
        info,
        [("Setup", setup)] + sections,
    )
    return csv_path, md_path


def print_table(rows: list) -> None:
    from benchmarks import common as C

    for part, columns in (
        ("whole", WHOLE_COLUMNS),
        ("fresh", FRESH_COLUMNS),
        ("batch", BATCH_COLUMNS),
        ("suite", SUITE_COLUMNS),
    ):
        mine = [row for row in rows if row["part"] == part]
        if mine:
            print(f"\n{part}:\n" + C.markdown_table(mine, columns), flush=True)


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def main(argv=None) -> int:
    try:
        load = "%.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        load = "n/a"
    gpu = jax.devices()[0].platform != "cpu"
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--sizes", type=_ints, default=None, help="image sizes (default 64,128,256; GPU 512,2048)"
    )
    parser.add_argument(
        "--repeats", type=int, default=5, help="steady-state fits per size (fresh noise each)"
    )
    parser.add_argument(
        "--batch", type=_ints, default=None, help="batch sizes (default 1,16,64; GPU 1,64,1024)"
    )
    parser.add_argument("--batch-size", type=int, default=64, help="image size of the batch members")
    parser.add_argument("--batch-repeats", type=int, default=3)
    parser.add_argument(
        "--only",
        default="whole,breakdown,scipy,fresh,batch",
        help="comma list of parts: whole,breakdown,scipy,fresh,batch,suite (breakdown and scipy run inside "
        "whole)",
    )
    parser.add_argument(
        "--append",
        action="store_true",
        help="keep the rows of parts not run now from an existing CSV of the same label",
    )
    parser.add_argument(
        "--suite", action="store_true", help="also run the data_synth suite part (minutes on a CPU)"
    )
    parser.add_argument(
        "--suite-tier", default=None, help="comma list of suite tiers (default all 14 captures)"
    )
    parser.add_argument("--scipy-repeats", type=int, default=3)
    parser.add_argument(
        "--scipy-max-pixels",
        type=int,
        default=400_000,
        help="skip the SciPy peer above this many pixels (it runs on the host CPU)",
    )
    parser.add_argument("--fresh-size", type=int, default=64)
    parser.add_argument("--child-timeout", type=float, default=1800.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--device-label", dest="label", default=None, help="file label (default cpu / gpu-<card>)"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument(
        "--before",
        type=Path,
        default=None,
        help="CSV of an earlier run (another commit, same machine) whose rows of the parts run now are "
        "shown beside this run's, each row labelled with its commit",
    )
    parser.add_argument(
        "--quick", action="store_true", help="smoke run: 64², 2 repeats, B = 1,4, no fresh part"
    )
    args = parser.parse_args(argv)
    args.only = set(args.only.split(","))
    if args.suite:
        args.only.add("suite")
    if args.quick:
        args.sizes = args.sizes or [64]
        args.repeats, args.batch_repeats, args.scipy_repeats = 2, 1, 1
        args.batch = args.batch or [1, 4]
        args.only.discard("fresh")
    args.sizes = args.sizes or ([512, 2048] if gpu else [64, 128, 256])
    args.batch = args.batch or ([1, 64, 1024] if gpu else [1, 16, 64])
    args.label = args.label or default_label()

    def log(message):
        print(message, flush=True)

    log(
        f"engine benchmark on {jax.devices()[0].device_kind} (jax {jax.__version__}), load {load}; parts "
        f"{sorted(args.only)}"
    )
    info = machine(load)
    rows: list[dict] = []
    if args.append and (args.out / f"engine_{args.label}.csv").exists():
        from benchmarks import common as C

        old = C.read_csv(args.out / f"engine_{args.label}.csv")
        rows = [row for row in old if row.get("part") not in args.only]
        earlier = C.read_machine(args.out / f"engine_{args.label}.csv")
        info["appended"] = (
            f"rows of parts {sorted({r['part'] for r in rows})} kept from an earlier run "
            f"({earlier.get('date', '?')}, commit {earlier.get('lightfit_commit', '?')}, "
            f"load {earlier.get('load_avg_1_5_15', '?').split(' at')[0]} at its start)"
        )
    if args.before is not None:
        from benchmarks import common as C

        earlier = C.read_machine(args.before)
        commit = earlier.get("lightfit_commit", "?")
        for row in C.read_csv(args.before):
            if row.get("part") in args.only or (row.get("part") == "whole" and args.only & {"scipy"}):
                rows.append(dict(row, run=f"{commit} (before)"))
        info["before"] = (
            f"rows labelled '(before)' are from an earlier run of this benchmark at commit {commit} "
            f"({earlier.get('date', '?')}, load {earlier.get('load_avg_1_5_15', '?').split(' at')[0]} at its "
            "start), the same machine"
        )
    steps = [("whole", part_whole), ("fresh", part_fresh), ("batch", part_batch), ("suite", part_suite)]
    for name, fn in steps:
        if name in args.only or (name == "whole" and args.only & {"scipy", "breakdown"}):
            started = time.perf_counter()
            try:
                fn(args, rows, log)
            except Exception as error:  # record and go on: one part's failure must not lose the others
                import traceback

                traceback.print_exc()
                rows.append({"part": name, "error": f"{type(error).__name__}: {str(error)[:200]}"})
            log(f"  ({name} took {time.perf_counter() - started:.1f} s)")
            write(args, rows, info)  # after every part: a run cut short keeps what it measured
    csv_path, md_path = write(args, rows, info)
    print_table(rows)
    log(f"\nwrote {csv_path} and {md_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
