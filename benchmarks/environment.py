"""SH environment benchmark: cost per pixel of order 0/1/2 against the constant ambient, and accuracy of the
recovered coefficients versus views and resolution. It measures and reports; it never asserts.

    PYTHONPATH=. python benchmarks/environment.py            # -> benchmarks/results/environment_<tag>.*
    PYTHONPATH=. python benchmarks/environment.py --quick    # fewer configurations
    PYTHONPATH=. python benchmarks/environment.py --tag gpu-h100

**Cost** (all with ``jax.block_until_ready``, jitted): on the compacted foreground pixels of a sphere,
``shade`` (the forward model) and ``residuals_and_jacobian`` (what every solver iteration pays: residuals and
the structured Jacobian) for a scene lit by one directional light plus either the constant ambient or an SH
environment of order 0, 1 or 2, diffuse and with a Phong specular term. ``first`` is trace + compile + run,
``steady`` the median of the following calls; per-pixel figures divide ``steady`` by the real pixel count.

**Accuracy**: an order-2 environment alone (fixed coefficients) on a sphere, rendered by data_synth (float
linear files, read noise 0.005 of full scale), fitted through the capture folder by `lightfit.fit` with
views on a ring around the object (1 to 6) at two resolutions. Per configuration: RMS error of the 27
coefficients relative to the mean band-0 coefficient, RMS and max of ``|error| / std`` (z, ~1 when the
error bars are right), the reduced chi-square, the number of flags, the fit's wall time (compilation
included: each pixel bucket compiles its own program).
"""

from __future__ import annotations

import argparse
import csv
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import lightfit as lf  # noqa: E402
from lightfit.params import Parameterization  # noqa: E402
from lightfit.problem import residuals_and_jacobian  # noqa: E402

COEFFICIENTS = np.concatenate([[[0.9, 0.8, 0.7]], np.random.default_rng(5).normal(size=(8, 3)) * 0.15])


def _timed(fn, *args, repeats: int = 5) -> tuple[float, float]:
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return first, statistics.median(times)


def cost_rows(size: int, repeats: int) -> list[dict]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4)
    mesh = lf.Mesh.from_arrays(sphere.vertices, sphere.faces, vertex_normals=np.asarray(sphere.vertices))
    camera = lf.Camera.look_at((0.4, 0.3, 3.0), width=size, height=size)
    light = lf.DirectionalLight((0.4, 0.6, 0.7), 0.7)
    rows = []
    for specular in (False, True):
        material = lf.Material(ka=0.7, kd=0.7, ks=0.3 if specular else 0.0, shininess=20.0)
        for label, order in (("ambient", None), ("sh0", 0), ("sh1", 1), ("sh2", 2)):
            if order is None:
                rig = lf.LightRig([light], lf.AmbientLight(0.1))
            else:
                rig = lf.LightRig([light], environment=lf.SHLight(COEFFICIENTS[:(order + 1) ** 2]))
            scene = lf.Scene(mesh, material, rig=rig)
            effects = lf.Effects.of(scene)
            gbuffer, _ = lf.rasterize(mesh, camera).compact()
            pixels = int(np.count_nonzero(np.asarray(gbuffer.mask)))
            shade = jax.jit(lf.shade, static_argnums=(3,))
            first, steady = _timed(shade, gbuffer, rig, material, effects, repeats=repeats)
            image = np.asarray(lf.render(scene, camera))
            observation = lf.Observation(camera, np.clip(image, 0, 1).astype(np.float32))
            _, free, _ = lf.prepare(mesh, material, initial_rig=rig)
            problem, _ = lf.build_problem(mesh, material, [observation], effects, lf.Sensor(srgb=False))
            param = Parameterization.anchored(rig, material, free, problem.length_scale)
            jac = jax.jit(residuals_and_jacobian)
            jac_first, jac_steady = _timed(jac, param.zeros(), problem, param, repeats=repeats)
            rows.append(dict(part="cost", term=label, specular=specular, size=size, pixels=pixels,
                             bucket=problem.num_pixels, parameters=free.size,
                             shade_first_s=first, shade_steady_s=steady,
                             shade_ns_per_pixel=1e9 * steady / pixels,
                             jacobian_first_s=jac_first, jacobian_steady_s=jac_steady,
                             jacobian_ns_per_pixel=1e9 * jac_steady / pixels))
            print(f"cost {label:7s} specular={specular!s:5s} {size}px: shade {1e9 * steady / pixels:7.1f} "
                  f"ns/px, residuals+Jacobian {1e9 * jac_steady / pixels:8.1f} ns/px "
                  f"({free.size} params)", flush=True)
    return rows


def accuracy_rows(configs: list[tuple[int, int]], noise: float) -> list[dict]:
    from data_synth import CaptureSpec, build, write_synthesized
    from lightfit import sh
    from lightfit.capture import read_capture

    rows = []
    names = [f"environment.{sh.COEFFICIENT_NAMES[i]}.{c}" for i in range(9) for c in "rgb"]
    for views, size in configs:
        spec = CaptureSpec(f"env_{views}_{size}", "sphere", lights=(), ambient=0.0, ks=0.0, views=views,
                           size=size, noise=noise, bit_depth=32, srgb=False, environment=2,
                           environment_coefficients=tuple(map(tuple, COEFFICIENTS)), seed=1)
        synth = build(spec)
        with tempfile.TemporaryDirectory() as folder:
            capture = read_capture(write_synthesized(synth, Path(folder) / "capture"))
            start = time.perf_counter()
            result = lf.fit(capture)
            seconds = time.perf_counter() - start
        true = np.asarray(synth.rig.environment.coefficients, np.float64).reshape(-1)
        index = [result.names.index(name) for name in names]
        error = np.asarray(result.values)[index] - true
        std = np.asarray(result.std)[index]
        z = error / np.where(std > 0, std, np.inf)
        reference = float(np.mean(true[:3]))
        rows.append(dict(part="accuracy", views=views, size=size, noise=noise, pixels=result.ndata // 3,
                         rms_error_rel=float(np.sqrt(np.mean(error ** 2)) / reference),
                         max_error_rel=float(np.max(np.abs(error)) / reference),
                         median_std_rel=float(np.median(std) / reference),
                         rms_z=float(np.sqrt(np.mean(z ** 2))), max_z=float(np.max(np.abs(z))),
                         reduced_chi2=result.reduced_chi2, status=result.status, flags=len(result.flags),
                         fit_s=seconds))
        print(f"accuracy views={views} {size}px: rms error {rows[-1]['rms_error_rel']:.2e} of L00, "
              f"rms z {rows[-1]['rms_z']:.2f}, max z {rows[-1]['max_z']:.2f}, "
              f"chi2r {result.reduced_chi2:.3f}, "
              f"{len(result.flags)} flags, {seconds:.1f} s", flush=True)
    return rows


def _parsed(row: dict) -> dict:
    out = {}
    for key, value in row.items():
        try:
            out[key] = int(value)
        except ValueError:
            try:
                out[key] = float(value)
            except ValueError:
                out[key] = {"True": True, "False": False}.get(value, value)
    return out


def write_results(rows: list[dict], out: Path, tag: str, device: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for part in ("cost", "accuracy"):
        chosen = [row for row in rows if row["part"] == part]
        if not chosen:
            continue
        with open(out / f"environment_{part}_{tag}.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(chosen[0]))
            writer.writeheader()
            writer.writerows(chosen)
    for part in ("cost", "accuracy"):  # a part not run this time keeps its last CSV in the summary
        path = out / f"environment_{part}_{tag}.csv"
        if path.exists() and not any(row["part"] == part for row in rows):
            with open(path, newline="") as handle:
                rows = rows + [_parsed(row) for row in csv.DictReader(handle)]
    lines = [f"# SH environment benchmark ({tag})", "",
             f"device: {device}; python {platform.python_version()}, jax {jax.__version__}; float32", ""]
    cost = [row for row in rows if row["part"] == "cost"]
    if cost:
        lines += ["## Cost per foreground pixel (steady state; first call = trace + compile + run)", "",
                  "| term | specular | pixels | params | shade ns/px | shade first s | res+Jac ns/px | "
                  "res+Jac first s |", "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['term']} | {r['specular']} | {r['pixels']} | {r['parameters']} | "
                  f"{r['shade_ns_per_pixel']:.1f} | {r['shade_first_s']:.2f} | "
                  f"{r['jacobian_ns_per_pixel']:.1f} | "
                  f"{r['jacobian_first_s']:.2f} |" for r in cost]
        lines.append("")
    accuracy = [row for row in rows if row["part"] == "accuracy"]
    if accuracy:
        lines += ["## Recovered order-2 coefficients (27) vs views and resolution", "",
                  f"environment alone on a sphere, ring of views, float linear files, read noise "
                  f"{accuracy[0]['noise']} of full scale; errors relative to the mean L[0,0]", "",
                  "| views | px | pixels | rms err | max err | median std | rms z | max z | chi2r | flags | "
                  "fit s (incl. compile) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['views']} | {r['size']} | {r['pixels']} | {r['rms_error_rel']:.2e} | "
                  f"{r['max_error_rel']:.2e} | {r['median_std_rel']:.2e} | {r['rms_z']:.2f} | "
                  f"{r['max_z']:.2f} | "
                  f"{r['reduced_chi2']:.3f} | {r['flags']} | {r['fit_s']:.1f} |" for r in accuracy]
        lines.append("")
    (out / f"environment_{tag}.md").write_text("\n".join(lines))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--tag", default=None)
    parser.add_argument("--skip-cost", action="store_true")
    parser.add_argument("--skip-accuracy", action="store_true")
    args = parser.parse_args(argv)
    device = jax.devices()[0]
    tag = args.tag or ("cpu" if device.platform == "cpu" else f"gpu-{device.device_kind.lower()}")
    rows = []
    if not args.skip_cost:
        rows += cost_rows(96 if args.quick else 192, repeats=3 if args.quick else 7)
    if not args.skip_accuracy:
        configs = [(1, 32), (4, 32)] if args.quick else [(1, 32), (2, 32), (4, 32), (6, 32), (4, 64), (6, 64)]
        rows += accuracy_rows(configs, noise=0.005)
    write_results(rows, args.out, tag, f"{device.platform} {device.device_kind}")
    return 0


if __name__ == "__main__":
    jnp.zeros(1)
    raise SystemExit(main())
