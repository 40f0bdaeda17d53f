"""Batch fitting throughput: fits per second vs batch size and device count, padding cost, memory.

Each member is an independent 64x64 capture of a sphere (icosphere, 1280 faces) under one directional light
+ ambient + Phong (n = 32) with 1% read noise; light directions differ per member so the vmapped while-loop
sees members of different difficulty. Members start from a perturbed truth (about 10 deg and 20% off), so the
timing is the batched nonlinear solve (`lightfit.engine.solve_many`) — the closed-form init runs per member on
the host and is reported separately.

    PYTHONPATH=. python benchmarks/batch.py [--quick] [--out benchmarks/results] [--sizes 1,16,256]
    PYTHONPATH=. python benchmarks/batch.py --devices 4    # forced host devices on a CPU (sets XLA_FLAGS)

Compile time (first call of each batch size) and steady state (median of repeats) are reported apart.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if "--devices" in sys.argv:  # must precede the jax import: forced host devices for sharding on a CPU
    count = sys.argv[sys.argv.index("--devices") + 1]
    os.environ["XLA_FLAGS"] = (
        f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={count}"
    )

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import lightfit as lf  # noqa: E402
from benchmarks.common import (  # noqa: E402
    icosphere,
    machine_info,
    markdown_table,
    output_path,
    power_law,
    write_csv,
    write_markdown,
)
from lightfit.engine import solve_many  # noqa: E402
from lightfit.fitting import FitOptions, prepare  # noqa: E402
from lightfit.params import Parameterization  # noqa: E402
from lightfit.problem import model_values  # noqa: E402

SIZE = 64
MATERIAL = lf.Material(ka=1.0, kd=0.7, ks=0.3, shininess=32.0)


def unpadded(problem):
    """``problem`` cut to its real pixels (no bucket padding): every leaf with the pixel axis first."""
    rows, used = problem.num_pixels, problem.num_used
    return jax.tree_util.tree_map(lambda x: x[:used] if jnp.ndim(x) and x.shape[0] == rows else x, problem)


def members(count: int, seed: int = 0, bucket: bool = True):
    """A stacked batch of ``count`` problems (pixel axis padded to `lightfit.problem.pixel_bucket`, as
    `build_problem` does, or cut to the real pixels) and their perturbed-truth anchors, built with vmap (one
    rasterization; per-member light directions and noise)."""
    vertices, faces = icosphere(3)
    mesh = lf.Mesh.from_arrays(vertices, faces)
    camera = lf.Camera.look_at((0.0, 0.0, 3.0), width=SIZE, height=SIZE, fov_y_degrees=45)
    effects, free, _ = prepare(mesh, MATERIAL, kinds=("directional",))
    blank = lf.Observation(camera, np.zeros((SIZE, SIZE, 3), np.float32))
    base, _ = lf.build_problem(
        mesh, MATERIAL, [blank], effects, lf.Sensor(), lf.NoiseModel(0.0, 0.01, 32, False)
    )
    pixels = base.num_used
    if not bucket:
        base = unpadded(base)
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 3))
    directions[:, 2] = np.abs(directions[:, 2]) + 1.0
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    starts = directions + rng.normal(0.0, 0.12, (count, 3))
    starts /= np.linalg.norm(starts, axis=1, keepdims=True)
    noise = rng.normal(0.0, 0.01, (count,) + base.observed.shape).astype(np.float32)
    intensity_start = 0.8 * (1 + 0.2 * rng.normal(size=count))
    ambient_start = 0.05 * (1 + 0.2 * rng.normal(size=count))

    def one(direction, noise_draw, start, intensity, ambient):
        truth = lf.LightRig([lf.DirectionalLight(direction, 0.8)], lf.AmbientLight(0.05))
        observed = jnp.clip(model_values(base, truth, MATERIAL) + noise_draw, 0.0, 1.0) * base.valid[:, None]
        guess = lf.LightRig([lf.DirectionalLight(start, intensity)], lf.AmbientLight(ambient))
        return base.with_observed(observed), Parameterization.anchored(
            guess, MATERIAL, free, base.length_scale
        )

    problems, anchors = jax.jit(jax.vmap(one))(directions, noise, starts, intensity_start, ambient_start)
    return problems, anchors, pixels


def take(tree, count: int):
    return jax.tree_util.tree_map(lambda x: x[:count], tree)


def time_batch(problems, anchors, options, repeats: int):
    """``problems``/``anchors``: stacked batches."""
    size = int(problems.observed.shape[0])
    devices = jax.local_devices()
    if len(devices) > 1 and size % len(devices) == 0:  # as lightfit.engine.fit_on_devices shards a batch
        mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        problems, anchors = jax.device_put((problems, anchors), sharding)
    stacked_problems, stacked_anchors = problems, anchors
    start = time.perf_counter()
    out = jax.block_until_ready(solve_many(stacked_problems, stacked_anchors, options))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(solve_many(stacked_problems, stacked_anchors, options))
        times.append(time.perf_counter() - start)
    steps = np.asarray(out[4])
    status = np.asarray(out[3])
    bytes_per_member = sum(x.nbytes for x in jax.tree_util.tree_leaves(stacked_problems)) / size
    return compile_s, float(np.median(times)), steps, status, bytes_per_member


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--sizes", type=str, default=None)
    parser.add_argument("--devices", type=int, default=None, help="forced host device count (CPU)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--max-steps", type=int, default=30, help="step cap: a vmapped loop runs to its slowest member"
    )
    args = parser.parse_args(argv)
    gpu = jax.devices()[0].platform == "gpu"
    if args.sizes:
        sizes = [int(s) for s in args.sizes.split(",")]
    elif args.quick:
        sizes = [1, 8, 32]
    else:
        sizes = [1, 16, 128, 1024, 4096, 16384] if gpu else [1, 4, 16, 64, 256]
    options = FitOptions(max_steps=args.max_steps)
    machine = machine_info(args.quick)
    machine["devices"] = len(jax.local_devices())
    rows = []
    problems_all, anchors_all, pixels = members(max(sizes))
    for size in sizes:
        compile_s, steady_s, steps, status, member_bytes = time_batch(
            take(problems_all, size), take(anchors_all, size), options, args.repeats
        )
        rows.append({"batch": size, "devices": machine["devices"], "pixels": pixels,
                     "compile_s": compile_s, "steady_s": steady_s, "fits_per_s": size / steady_s,
                     "steps_median": float(np.median(steps)), "steps_max": int(steps.max()),
                     "converged": float(np.mean(status == 0)), "bytes_per_member": member_bytes,
                     "padding": "bucket"})
        print(f"batch {size:6d}: compile {compile_s:7.2f} s, steady {steady_s * 1e3:9.2f} ms, "
              f"{size / steady_s:10.1f} fits/s, steps median {np.median(steps):.0f} max {steps.max()}, "
              f"converged {np.mean(status == 0):.2f}", flush=True)
    # Padding cost at the largest size: exact pixel count vs the pixel bucket.
    size = sizes[-1]
    exact, exact_anchors, _ = members(size, bucket=False)
    compile_s, steady_s, steps, status, member_bytes = time_batch(exact, exact_anchors, options, args.repeats)
    rows.append({"batch": size, "devices": machine["devices"], "pixels": pixels, "compile_s": compile_s,
                 "steady_s": steady_s, "fits_per_s": size / steady_s, "steps_median": float(np.median(steps)),
                 "steps_max": int(steps.max()), "converged": float(np.mean(status == 0)),
                 "bytes_per_member": member_bytes, "padding": "none"})
    print(f"no padding, batch {size}: steady {steady_s * 1e3:.2f} ms, {size / steady_s:.1f} fits/s")
    bucketed = [r for r in rows if r["padding"] == "bucket" and r["batch"] > 1]
    law = (
        power_law([r["batch"] for r in bucketed], [r["steady_s"] for r in bucketed])
        if len(bucketed) > 1
        else {}
    )
    suffix = f"_{machine['devices']}dev" if machine["devices"] > 1 else ""
    csv_path = write_csv(output_path(args.out, "batch" + suffix, ".csv"), rows, machine)
    table = markdown_table(
        rows,
        [
            ("batch", "batch"),
            ("devices", "devices"),
            ("padding", "padding"),
            ("compile_s", "compile s"),
            ("steady_s", "steady s"),
            ("fits_per_s", "fits/s"),
            ("steps_median", "steps (median)"),
            ("steps_max", "steps (max)"),
            ("converged", "converged"),
            ("bytes_per_member", "bytes/member"),
        ],
    )
    setup = (
        f"{pixels} foreground pixels per 64x64 member, one directional light + ambient + shininess "
        f"(9 parameters), LM (normal equations + Cholesky), float32, max {args.max_steps} steps, "
        "from a perturbed truth. Padding `bucket`: pixel axis padded to `lightfit.problem.pixel_bucket` "
        "(what `build_problem` does for every fit); `none`: cut to the real pixels."
    )
    exponent = f"steady-state time ~ batch^{law.get('exponent', float('nan')):.3f} (bucketed rows, batch > 1)"
    md = write_markdown(output_path(args.out, "batch" + suffix, ".md"), "Batch fitting throughput", machine,
                        [("Setup", setup), ("Results", table), ("Scaling", exponent)])
    print(f"wrote {csv_path} and {md}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
