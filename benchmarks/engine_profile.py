"""Where a whole single fit's time goes on this machine (issue 13): the engine's sub-programs timed apart.

    PYTHONPATH=. python benchmarks/engine_profile.py --sizes 64,256

The scene is `benchmarks/engine.py`'s (one directional light + ambient, Phong, n free, 1% read noise). Per
size: the build (rasterize; `build_problem` = rasterize + compact), the engine program (`fit_program`, a
batch of one) and, each jitted by itself on the same problem (vmapped over a batch of one, as in the
program): the start selection (`select_starts`: closed-form candidates scored), one nonlinear solve from
the best start (`solve_one`; steps and time per step), one residuals+Jacobian evaluation, the assessment
(`assess_solution` + `verdict`), and the host's words (`result_from_output`). First call (compile) and
steady state (median) apart. Prints a table; measures, asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import lightfit as lf  # noqa: E402
from benchmarks.engine import NOISE, Scene  # noqa: E402
from lightfit import engine as E  # noqa: E402
from lightfit.fitting import engine_input  # noqa: E402
from lightfit.options import Thresholds  # noqa: E402
from lightfit.params import Parameterization  # noqa: E402
from lightfit.problem import residuals_and_jacobian  # noqa: E402
from lightfit.uncertainty import result_from_output  # noqa: E402


def timed(fn, repeats):
    started = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - started
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - started)
    return first, statistics.median(times), out


def batch1(tree):
    return jax.tree_util.tree_map(lambda x: x[None], tree)


def profile(size: int, repeats: int, log) -> None:
    scene = Scene(size)
    rng = np.random.default_rng(size)
    pixels = scene.photo(rng)
    free, options = scene.free, lf.FitOptions().for_engine()
    rows = []
    rows.append(("rasterize", *timed(lambda: lf.rasterize(scene.mesh, scene.camera), repeats)[:2]))
    first, steady, problem = timed(lambda: scene.build(pixels), repeats)
    rows.append(("build_problem (raster+compact)", first, steady))
    member = engine_input(problem, free, noise=NOISE)
    stacked = batch1(member)
    first, steady, out = timed(lambda: E.fit_program(stacked, free, options), repeats)
    rows.append(("engine fit_program (B=1)", first, steady))
    host = jax.device_get(out)
    values = dict(vars(jax.tree_util.tree_map(lambda x: np.asarray(x)[0], host)),
                  center=np.asarray(problem.center))
    first, steady, _ = timed(lambda: result_from_output(values, free, options=options, noise_known=True,
                                                        precision="float32", time_s=0.0, held=()), repeats)
    rows.append(("host words (result_from_output)", first, steady))

    select = jax.jit(jax.vmap(lambda m: E.select_starts(m, free, options)))
    first, steady, (rigs, materials, costs) = timed(lambda: select(stacked), repeats)
    rows.append(("select_starts (B=1)", first, steady))
    rig0 = jax.tree_util.tree_map(lambda x: x[0, 0], rigs)
    material0 = jax.tree_util.tree_map(lambda x: x[0, 0], materials)
    param = Parameterization.anchored(rig0, material0, free, problem.length_scale)

    solve = jax.jit(jax.vmap(lambda pr, pa: E.solve_one(pr, pa, options)[2:6]))
    first, steady, (cost, _, status, steps) = timed(lambda: solve(batch1(problem), batch1(param)), repeats)
    steps = int(np.asarray(steps)[0])
    rows.append((f"solve_one from best start (B=1): {steps} steps", first, steady))
    per_step = steady / max(steps, 1)

    scaled = E.jacobi_scaled(problem, param, options)
    rj = jax.jit(lambda pr, pa: residuals_and_jacobian(pa.zeros(), pr, pa))
    rows.append(("residuals_and_jacobian", *timed(lambda: rj(problem, scaled), repeats)[:2]))
    from lightfit.problem import residuals
    rr = jax.jit(lambda pr, pa: residuals(pa.zeros(), (pr, pa, None, 3.0)))
    rows.append(("residuals", *timed(lambda: rr(problem, scaled), repeats)[:2]))

    rig, material = param.unpack(param.zeros())

    def assess(pr, rig, material):
        numbers = E.assess_solution(pr, free, rig, material, options)
        numbers.update(E.verdict(member, free, rig, material, numbers, costs[0], options,
                                 Thresholds.of(options, pr.observed.dtype)))
        return numbers

    assess_j = jax.jit(assess)
    rows.append(("assess_solution + verdict", *timed(lambda: assess_j(problem, rig, material), repeats)[:2]))
    log(f"\n{size}² ({problem.num_used} px, bucket {problem.num_pixels}); steps {int(host.steps[0])} over "
        f"{int(host.starts[0])} start(s) in the engine; {per_step * 1e3:.2f} ms/step (one solve)")
    log("| part | first call s | steady ms |\n|---|---|---|")
    for name, first, steady in rows:
        log(f"| {name} | {first:.2f} | {steady * 1e3:.2f} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", default="64,256")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    print(f"load {'%.2f %.2f %.2f' % os.getloadavg()}; jax {jax.__version__}", flush=True)
    for size in (int(s) for s in args.sizes.split(",")):
        profile(size, args.repeats, lambda m: print(m, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
