"""Rasterizer binning benchmark: the host binning of ``lightfit.raster`` against a baseline version of the
module (default: ``git show main:lightfit/raster.py``), in the same process, on geodesic spheres at 512².

    PYTHONPATH=. python benchmarks/raster_binning.py [--faces 10000,100000,1000000] [--size 512]
        [--baseline-ref main] [--repeats 3] [--out benchmarks/results]

Per version and mesh: ``bin`` (the host ``_bin_triangles`` alone), ``rasterize`` end to end (first call =
trace + compile + run, after ``jax.clear_caches()``; steady = median of the warm calls) and ``zbuffer+attr`` =
rasterize steady - bin steady; the work items (before and after the power-of-two batch padding) and whether
the two versions' ``triangle_id`` agree. Writes ``raster_binning_<tag>.csv|md``.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from forward import camera_for, device_info, device_tag, frequency_for, sphere_mesh

from lightfit import raster as current


def load_baseline(ref: str):
    """The ``lightfit/raster.py`` of git revision ``ref``, imported as a module of its own."""
    root = Path(__file__).resolve().parents[1]
    text = subprocess.run(["git", "show", f"{ref}:lightfit/raster.py"], cwd=root, check=True,
                          capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "raster_baseline.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("raster_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses (equinox modules) look it up
    spec.loader.exec_module(module)
    return module


def timed(fn, repeats: int, clear: bool) -> tuple[float, float, object]:
    if clear:
        jax.clear_caches()
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return first, statistics.median(times), out


def measure(module, name: str, mesh, camera, repeats: int) -> dict:
    binned = module._bin_triangles(mesh, camera, 1e-3, False, 8, 32)
    _, bin_s, _ = timed(lambda: module._bin_triangles(mesh, camera, 1e-3, False, 8, 32), repeats, clear=False)
    first, steady, gbuffer = timed(lambda: module.rasterize(mesh, camera), repeats, clear=True)
    items = len(binned[0])
    padded = 256 << int(np.ceil(np.log2(max(-(-items // 256), 1))))
    return dict(version=name, faces=mesh.num_faces, size=camera.width, bin_s=bin_s, rasterize_first_s=first,
                rasterize_steady_s=steady, zbuffer_attr_s=max(steady - bin_s, 0.0),
                compile_s=max(first - steady, 0.0), items=items, padded_items=padded,
                pairs=int((binned[1] >= 0).sum()), triangle_id=np.asarray(gbuffer.triangle_id))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--faces", default="10000,100000,1000000")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--baseline-ref", default="main")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = parser.parse_args(argv)
    baseline = load_baseline(args.baseline_ref)
    info = device_info()
    camera = camera_for(args.size)
    jax.block_until_ready(current.rasterize(sphere_mesh(2), camera_for(16)))  # backend start-up
    rows = []
    for faces in (int(f) for f in args.faces.split(",")):
        mesh = sphere_mesh(frequency_for(faces))
        pair = [measure(baseline, f"baseline ({args.baseline_ref})", mesh, camera, args.repeats),
                measure(current, "vectorized", mesh, camera, args.repeats)]
        same = bool(np.array_equal(pair[0]["triangle_id"], pair[1]["triangle_id"]))
        for row in pair:
            row["same_triangle_id"] = same
            row.pop("triangle_id")
            rows.append(row)
            print(f"{row['version']:<16} F={row['faces']:>8} bin {row['bin_s']:7.3f} s  rasterize first "
                  f"{row['rasterize_first_s']:7.3f} steady {row['rasterize_steady_s']:7.3f} s  items "
                  f"{row['items']} (padded {row['padded_items']})  same ids {same}", flush=True)
    info["load_end"] = "/".join(f"{x:.1f}" for x in __import__("os").getloadavg())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = device_tag(info)
    with open(out / f"raster_binning_{tag}.csv", "w", newline="") as f:
        f.write("# " + "; ".join(f"{k}={v}" for k, v in info.items()) + "\n")
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [
        f"# Rasterizer binning, {args.size}² geodesic spheres ({tag})",
        "",
        f"{info['cpu_model']}, {info['cpu_cores']} cores, {info['platform']} ({info['device_kind']}), "
        f"jax {info['jax']}, {info['date']}, load average {info['load_start']} at start, "
        f"{info['load_end']} at end.",
        "",
        "Median of the warm calls; `first` includes tracing and compilation (caches cleared); "
        "`z-buffer + attributes` = rasterize steady − bin steady. Baseline = "
        f"`git show {args.baseline_ref}:lightfit/raster.py`, same process.",
        "",
        "| faces | version | bin (s) | z-buffer + attributes (s) | rasterize steady (s) "
        "| rasterize first (s) | (face, tile) pairs | items (padded) | same triangle_id |",
        "|---:|---|---:|---:|---:|---:|---:|---:|:---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['faces']:,} | {r['version']} | {r['bin_s']:.3f} | {r['zbuffer_attr_s']:.3f} | "
            f"{r['rasterize_steady_s']:.3f} | {r['rasterize_first_s']:.3f} | {r['pairs']:,} | "
            f"{r['items']:,} ({r['padded_items']:,}) | {'yes' if r['same_triangle_id'] else 'no'} |")
    (out / f"raster_binning_{tag}.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
