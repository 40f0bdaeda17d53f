"""Forward-model benchmark: rasterize and shade time vs. triangle count and resolution, per-effect shading
cost, and peak memory. It measures and reports; it never asserts a time.

    PYTHONPATH=. python benchmarks/forward.py              # full sweep -> benchmarks/results/forward_<tag>.*
    PYTHONPATH=. python benchmarks/forward.py --quick      # small sweep (about a minute on a laptop CPU)
    PYTHONPATH=. python benchmarks/forward.py --out DIR --tag gpu-h100

What is timed (all with ``jax.block_until_ready``):

* ``rasterize``: `lightfit.rasterize` end to end (host binning in NumPy + the jitted z-buffer and attribute
  kernels); ``bin`` is the host binning step alone (``lightfit.raster._bin_triangles``), reported apart
  because it runs on the CPU even on a GPU machine.
* ``render``: `lightfit.render_gbuffer` (shade + sensor) on the full ``(H, W)`` G-buffer, as `lightfit.render`
  does; ``shade_fg``: the same on the G-buffer compacted to its foreground pixels, which is what every solver
  iteration of a fit pays.
* ``first`` is the first call (trace + compile + run), ``steady`` the median of the following calls, ``min``
  the fastest of them; ``compile`` is ``first - steady``.

Meshes are geodesic spheres (icosahedron faces split into ``k x k`` triangles: ``20 k^2`` faces) built here
in NumPy, so the same meshes are used on every machine and trimesh is not needed. matplotlib is optional (no
PNG without it). The peak-RSS probe runs in a fresh subprocess so that it measures one 512^2 x ~100k-face
render only.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as _dt
import functools
import json
import math
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # allow `python benchmarks/forward.py` without PYTHONPATH
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import lightfit as lf  # noqa: E402

# ------------------------------------------------------------------------------------------- geometry


def icosahedron() -> tuple[np.ndarray, np.ndarray]:
    """Unit icosahedron: 12 vertices, 20 faces counter-clockwise seen from outside."""
    p = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [
            (-1, p, 0),
            (1, p, 0),
            (-1, -p, 0),
            (1, -p, 0),
            (0, -1, p),
            (0, 1, p),
            (0, -1, -p),
            (0, 1, -p),
            (p, 0, -1),
            (p, 0, 1),
            (-p, 0, -1),
            (-p, 0, 1),
        ],
        dtype=np.float64,
    )
    f = np.array(
        [
            (0, 11, 5),
            (0, 5, 1),
            (0, 1, 7),
            (0, 7, 10),
            (0, 10, 11),
            (1, 5, 9),
            (5, 11, 4),
            (11, 10, 2),
            (10, 7, 6),
            (7, 1, 8),
            (3, 9, 4),
            (3, 4, 2),
            (3, 2, 6),
            (3, 6, 8),
            (3, 8, 9),
            (4, 9, 5),
            (2, 4, 11),
            (6, 2, 10),
            (8, 6, 7),
            (9, 8, 1),
        ],
        dtype=np.int64,
    )
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def geodesic_sphere(frequency: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere with ``20 * frequency**2`` faces and ``10 * frequency**2 + 2`` shared vertices (watertight,
    outward CCW winding): every icosahedron face split into a ``frequency x frequency`` triangular grid."""
    k = int(frequency)
    base_v, base_f = icosahedron()
    i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
    on_face = i + j <= k
    i, j = i[on_face], j[on_face]
    local_index = -np.ones((k + 1, k + 1), np.int64)
    local_index[i, j] = np.arange(i.size)
    a, b, c = (base_v[base_f[:, n]] for n in range(3))
    points = (
        a[:, None] + (i / k)[None, :, None] * (b - a)[:, None] + (j / k)[None, :, None] * (c - a)[:, None]
    )
    points = points.reshape(-1, 3)
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    ii, jj = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    up, down = ii + jj <= k - 1, ii + jj <= k - 2
    local = np.concatenate(
        [
            np.stack(
                [
                    local_index[ii[up], jj[up]],
                    local_index[ii[up] + 1, jj[up]],
                    local_index[ii[up], jj[up] + 1],
                ],
                1,
            ),
            np.stack(
                [
                    local_index[ii[down] + 1, jj[down]],
                    local_index[ii[down] + 1, jj[down] + 1],
                    local_index[ii[down], jj[down] + 1],
                ],
                1,
            ),
        ]
    )
    faces = (local[None] + (np.arange(len(base_f)) * i.size)[:, None, None]).reshape(-1, 3)
    # Merge the copies of vertices on shared icosahedron edges.
    key = np.round(points * 2.0**30).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return points[first], inverse.reshape(-1)[faces]


def sphere_mesh(frequency: int) -> lf.Mesh:
    vertices, faces = geodesic_sphere(frequency)
    return lf.Mesh.from_arrays(vertices, faces, vertex_normals=vertices)


def frequency_for(faces: float) -> int:
    return max(1, round(math.sqrt(faces / 20.0)))


def camera_for(size: int) -> lf.Camera:
    """The sphere fills about half of a square ``size x size`` image."""
    return lf.Camera.look_at((0.3, 0.4, 2.8), width=size, height=size, fov_y_degrees=50.0)


# ---------------------------------------------------------------------------------------------- scenes

MATERIAL = dict(ka=0.3, kd=(0.7, 0.6, 0.5), ks=0.4, shininess=20.0)


def _light(kind: str):
    if kind == "directional":
        return lf.DirectionalLight(direction=(0.4, 0.6, 1.0), intensity=0.9)
    if kind == "point":
        return lf.PointLight(position=(1.5, 1.0, 2.0), intensity=4.0, attenuation=(0.1, 0.1, 1.0))
    return lf.AreaLight(
        center=(-1.0, 2.0, 1.5), normal=(0.4, -1.0, -0.6), size=(0.8, 0.8), intensity=3.0, samples_per_side=4
    )


# name, light kinds, specular, specular model, shading
EFFECT_CONFIGS = [
    ("ambient only", (), False, "phong", "pixel"),
    ("+ diffuse (1 directional)", ("directional",), False, "phong", "pixel"),
    ("+ specular (Phong)", ("directional",), True, "phong", "pixel"),
    ("+ point light (attenuation)", ("directional", "point"), True, "phong", "pixel"),
    ("+ area light 4x4 samples", ("directional", "point", "area"), True, "phong", "pixel"),
    ("same, Blinn-Phong", ("directional", "point", "area"), True, "blinn", "pixel"),
    ("same, per-vertex (Gouraud)", ("directional", "point", "area"), True, "phong", "vertex"),
]
#: The scene of the size sweeps: a typical fit scene.
SWEEP_EFFECTS = ("directional", "point")


def rig_and_effects(kinds, specular=True, model="phong", shading="pixel"):
    rig = lf.LightRig([_light(kind) for kind in kinds], lf.AmbientLight(0.1))
    effects = lf.Effects(
        light_kinds=tuple(kinds), ambient=True, specular=specular, specular_model=model, shading=shading
    )
    return rig, lf.Material(**MATERIAL), effects


# ---------------------------------------------------------------------------------------------- timing


def timed(fn, repeats: int, budget_s: float = 20.0, short_s: float = 0.5) -> tuple[float, float, float, int]:
    """``(first_s, steady_median_s, steady_min_s, n_steady)``: one cold call, then ``repeats`` warm calls (at
    least 2, fewer once ``budget_s`` is spent); quick calls get more repeats, up to 50 or ``short_s`` of warm
    time, for a steadier median on a busy machine."""
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    times: list[float] = []
    while len(times) < 2 or (
        (len(times) < repeats and sum(times) < budget_s) or (len(times) < 50 and sum(times) < short_s)
    ):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return first, statistics.median(times), min(times), len(times)


def _bin_fn():
    """The host binning step, if this lightfit exposes it (private API, used for a breakdown only)."""
    try:
        from lightfit.raster import _bin_triangles
    except ImportError:
        return None
    return _bin_triangles


@dataclasses.dataclass
class Row:
    sweep: str
    stage: str
    faces: int
    width: int
    height: int
    pixels: int
    foreground: int
    first_s: float
    steady_s: float
    min_s: float
    compile_s: float
    repeats: int
    note: str = ""


def _row(sweep, stage, base, fn, repeats, *, compiled=True, note=""):
    first, steady, fastest, n = timed(fn, repeats)
    return Row(
        sweep,
        stage,
        **base,
        first_s=first,
        steady_s=steady,
        min_s=fastest,
        compile_s=max(first - steady, 0.0) if compiled else 0.0,
        repeats=n,
        note=note,
    )


def measure_size(frequency: int, size: int, repeats: int, log) -> list[Row]:
    """Rasterize, bin, render (full image) and shade_fg (compact) for one mesh and image size."""
    mesh = sphere_mesh(frequency)
    camera = camera_for(size)
    jax.clear_caches()  # every `first` includes its compilation, whatever ran before
    base = dict(faces=mesh.num_faces, width=size, height=size, pixels=size * size, foreground=0)
    rows = [_row("size", "rasterize", base, lambda: lf.rasterize(mesh, camera), repeats)]
    gbuffer = lf.rasterize(mesh, camera)
    base["foreground"] = rows[0].foreground = int(np.count_nonzero(np.asarray(gbuffer.mask)))
    bin_triangles = _bin_fn()
    if bin_triangles is not None:
        rows.append(
            _row(
                "size",
                "bin (host)",
                base,
                lambda: bin_triangles(mesh, camera, 1e-3, False, 8, 32),
                repeats,
                compiled=False,
                note="NumPy",
            )
        )
    rig, material, effects = rig_and_effects(SWEEP_EFFECTS)
    sensor = lf.Sensor()
    rows.append(
        _row(
            "size",
            "render",
            base,
            lambda: lf.render_gbuffer(gbuffer, rig, material, sensor, effects),
            repeats,
            note="shade+sensor, full image",
        )
    )
    compact, _ = gbuffer.compact()
    rows.append(
        _row(
            "size",
            "shade_fg",
            base,
            lambda: lf.render_gbuffer(compact, rig, material, sensor, effects),
            repeats,
            note="shade+sensor, foreground pixels",
        )
    )
    for row in rows:
        log(
            f"  {row.stage:<11} F={row.faces:>8} {size:>4}^2  first {row.first_s:8.3f} s  steady "
            f"{row.steady_s:8.4f} s  min {row.min_s:8.4f} s"
        )
    return rows


def measure_effects(frequency: int, size: int, repeats: int, log) -> list[Row]:
    """Per-effect shading cost on one fixed, compacted G-buffer, and one reverse-mode gradient."""
    mesh = sphere_mesh(frequency)
    camera = camera_for(size)
    gbuffer, _ = lf.rasterize(mesh, camera).compact()
    base = dict(
        faces=mesh.num_faces, width=size, height=size, pixels=size * size, foreground=gbuffer.shape[0]
    )
    sensor = lf.Sensor()
    rows = []
    for name, kinds, specular, model, shading in EFFECT_CONFIGS:
        rig, material, effects = rig_and_effects(kinds, specular, model, shading)
        jax.clear_caches()
        rows.append(
            _row(
                "effects",
                name,
                base,
                functools.partial(lf.render_gbuffer, gbuffer, rig, material, sensor, effects),
                repeats,
                note="/".join(effects.light_kinds) or "-",
            )
        )
    rig, material, effects = rig_and_effects(("directional", "point", "area"))
    weights = jnp.ones(gbuffer.shape + (3,), gbuffer.surface.position.dtype)
    grad = jax.jit(jax.grad(lambda r, m: jnp.sum(weights * lf.shade(gbuffer, r, m, effects)), argnums=(0, 1)))
    rows.append(
        _row(
            "effects",
            "gradient (jax.grad, all params)",
            base,
            lambda: grad(rig, material),
            repeats,
            note="directional/point/area, reverse mode",
        )
    )
    for row in rows:
        log(f"  {row.stage:<32} first {row.first_s:7.3f} s  steady {row.steady_s * 1e3:9.2f} ms")
    return rows


# ------------------------------------------------------------------------------------------- peak RSS


def peak_rss_mib() -> float:
    """This process's peak resident set size: ``VmHWM`` (Linux; reset by exec, unlike ``ru_maxrss``, which a
    child inherits from its parent's size at fork), else ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


def rss_probe(frequency: int, size: int) -> dict:
    """Run in a fresh process: one rasterize + render of the given size; report peak RSS and times."""
    baseline_mib = peak_rss_mib()
    start = time.perf_counter()
    mesh = sphere_mesh(frequency)
    camera = camera_for(size)
    rig, material, effects = rig_and_effects(SWEEP_EFFECTS)
    gbuffer = jax.block_until_ready(lf.rasterize(mesh, camera))
    raster_s = time.perf_counter() - start
    image = jax.block_until_ready(lf.render_gbuffer(gbuffer, rig, material, lf.Sensor(), effects))
    total_s = time.perf_counter() - start
    result = {
        "faces": mesh.num_faces,
        "width": size,
        "height": size,
        "peak_rss_mib": peak_rss_mib(),
        "rss_after_import_mib": baseline_mib,
        "first_rasterize_s": raster_s,
        "first_total_s": total_s,
        "image_mean": float(np.asarray(image).mean()),
    }
    stats = getattr(jax.devices()[0], "memory_stats", lambda: None)()
    if stats and "peak_bytes_in_use" in stats:
        result["device_peak_mib"] = stats["peak_bytes_in_use"] / 2**20
    return result


def run_rss_probe(frequency: int, size: int, log) -> dict:
    command = [sys.executable, str(Path(__file__).resolve()), "--rss-probe", str(frequency), str(size)]
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    )
    # On a GPU this process already holds XLA's preallocated pool (75% of the card): the probe allocates on
    # demand instead, which is also what makes its device peak meaningful.
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    done = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        log(f"  RSS probe failed: {done.stderr[-2000:]}")
        return {}
    result = json.loads(done.stdout.strip().splitlines()[-1])
    log(
        f"  peak RSS {result['peak_rss_mib']:.0f} MiB "
        f"(after imports {result['rss_after_import_mib']:.0f} MiB), "
        f"cold rasterize+render {result['first_total_s']:.2f} s"
    )
    return result


# ------------------------------------------------------------------------------------------ reporting


def device_info() -> dict:
    device = jax.devices()[0]
    cpu_model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu_model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "platform": device.platform,
        "device_kind": device.device_kind,
        "device_count": jax.device_count(),
        "cpu_model": cpu_model,
        "cpu_cores": os.cpu_count(),
        "jax": jax.__version__,
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "x64": bool(jax.config.jax_enable_x64),
        "load_start": _load(),
    }


def _load() -> str:
    """The 1/5/15-minute load averages: on a shared machine, a reminder of what else was running."""
    try:
        return "/".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def device_tag(info: dict) -> str:
    """``cpu`` or ``gpu-<model>`` (e.g. ``gpu-h100`` from "NVIDIA H100 80GB HBM3")."""
    if info["platform"] == "cpu":
        return "cpu"
    kind = info["device_kind"].lower()
    match = re.search(r"\b([a-z]{1,3}\d{2,4}[a-z]?)\b", kind)
    model = match.group(1) if match else re.sub(r"[^a-z0-9]+", "-", kind).strip("-")
    return f"{info['platform']}-{model}"


def power_law(x, y) -> tuple[float, float]:
    """Least-squares fit ``y = c x^b`` in log-log space: ``(b, c)``."""
    b, log_c = np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)
    return float(b), float(np.exp(log_c))


def scaling_fits(rows: list[Row], frequency_fixed_faces: int, size_fixed: int) -> list[dict]:
    fits = []
    for stage in ("rasterize", "bin (host)", "render", "shade_fg"):
        selected = [r for r in rows if r.sweep == "size" and r.stage == stage]
        by_faces = sorted((r.faces, r.steady_s, r.min_s) for r in selected if r.width == size_fixed)
        by_pixels = sorted(
            (r.pixels, r.steady_s, r.min_s) for r in selected if r.faces == frequency_fixed_faces
        )
        for axis, points in (("triangles", by_faces), ("pixels", by_pixels)):
            if len(points) >= 3:
                n, median, fastest = (np.array(column) for column in zip(*points, strict=True))
                fits.append(
                    {
                        "stage": stage,
                        "axis": axis,
                        "exponent": power_law(n, median)[0],
                        "exponent_top3": power_law(n[-3:], median[-3:])[0],
                        "exponent_min": power_law(n, fastest)[0],
                        "range": f"{n[0]:,}–{n[-1]:,}",
                    }
                )
    return fits


def write_csv(path: Path, rows: list[Row], info: dict) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        fields = [field.name for field in dataclasses.fields(Row)]
        writer.writerow(fields + ["device_kind", "cpu_model", "date"])
        for row in rows:
            writer.writerow(
                [getattr(row, name) for name in fields]
                + [info["device_kind"], info["cpu_model"], info["date"]]
            )


def write_markdown(
    path: Path, rows: list[Row], fits: list[dict], rss: dict, info: dict, command: str, sizes: dict
) -> None:
    lines = [
        f"# Forward-model benchmark: {info['device_kind']} ({info['platform']})",
        "",
        f"- device: `{info['device_kind']}` x{info['device_count']}, platform `{info['platform']}`",
        f"- CPU: {info['cpu_model']}, {info['cpu_cores']} cores",
        f"- jax {info['jax']}, float64 {'on' if info['x64'] else 'off'}; date {info['date']}",
        f"- command: `{command}`",
        f"- load average (1/5/15 min) at start {info['load_start']}, at end {info.get('load_end', 'n/a')} "
        f"on {info['cpu_cores']} cores: numbers from a busy machine are slower and noisier",
        "- times: `first` = first call (trace + compile + run), `steady` = median of warm calls "
        "(`block_until_ready`), `compile` = first - steady. Scene of the size sweeps: ambient + directional "
        "+ point light, Phong specular.",
        "",
    ]

    def table(sweep_rows, key):
        out = [
            "| faces | image | foreground px | rasterize first / steady (s) | bin host (s) | render first / "
            "steady (s) | shade_fg steady (ms) | ns per fg px |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        cases = sorted({(r.faces, r.width) for r in sweep_rows}, key=key)
        for faces, size in cases:
            stage = {r.stage: r for r in sweep_rows if r.faces == faces and r.width == size}
            raster, render, fg = stage["rasterize"], stage["render"], stage["shade_fg"]
            binning = f"{stage['bin (host)'].steady_s:.4f}" if "bin (host)" in stage else "–"
            out.append(
                f"| {faces:,} | {size}² | {raster.foreground:,} | {raster.first_s:.3f} / "
                f"{raster.steady_s:.4f} | {binning} | {render.first_s:.3f} / {render.steady_s:.4f} | "
                f"{fg.steady_s * 1e3:.2f} | {fg.steady_s / max(fg.foreground, 1) * 1e9:.1f} |"
            )
        return out

    size_rows = [r for r in rows if r.sweep == "size"]
    lines += [f"## Time vs. triangle count ({sizes['size_fixed']}² image)", ""]
    lines += table([r for r in size_rows if r.width == sizes["size_fixed"]], key=lambda c: c[0]) + [""]
    lines += [f"## Time vs. resolution ({sizes['faces_fixed']:,} faces)", ""]
    lines += table([r for r in size_rows if r.faces == sizes["faces_fixed"]], key=lambda c: c[1]) + [""]
    lines += [
        "## Scaling exponents (steady state, `time ∝ n^b`, least squares in log-log)",
        "",
        "| stage | vs. | b (medians, all points) | b (medians, largest 3) | b (fastest runs) | range |",
        "|---|---|---:|---:|---:|---|",
    ]
    lines += [
        f"| {f['stage']} | {f['axis']} | {f['exponent']:.2f} | {f['exponent_top3']:.2f} | "
        f"{f['exponent_min']:.2f} | {f['range']} |"
        for f in fits
    ] + [""]
    effect_rows = [r for r in rows if r.sweep == "effects"]
    if effect_rows:
        ref = effect_rows[0]
        lines += [
            f"## Shading cost per effect ({ref.faces:,} faces, {ref.width}², {ref.foreground:,} foreground "
            "pixels, compacted G-buffer, `render_gbuffer`)",
            "",
            "| configuration | lights | compile (s) | steady (ms) | fastest (ms) | ns per pixel |",
            "|---|---|---:|---:|---:|---:|",
        ]
        lines += [
            f"| {r.stage} | {r.note} | {r.compile_s:.3f} | {r.steady_s * 1e3:.2f} | {r.min_s * 1e3:.2f} | "
            f"{r.steady_s / r.foreground * 1e9:.1f} |"
            for r in effect_rows
        ] + [""]
    if rss:
        device_peak = f"; device peak {rss['device_peak_mib']:.0f} MiB" if "device_peak_mib" in rss else ""
        lines += [
            "## Peak memory",
            "",
            f"A fresh process rasterizing and rendering {rss['faces']:,} faces at {rss['width']}² (cold: "
            f"compile included) took {rss['first_total_s']:.2f} s; peak RSS {rss['peak_rss_mib']:.0f} MiB "
            f"(of which {rss['rss_after_import_mib']:.0f} MiB after importing jax and lightfit)"
            f"{device_peak}.",
            "",
        ]
    path.write_text("\n".join(lines))


def write_plot(path: Path, rows: list[Row], sizes: dict, info: dict) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    size_rows = [r for r in rows if r.sweep == "size"]
    for ax, (axis, select, label) in zip(
        axes[:2],
        (
            ("faces", lambda r: r.width == sizes["size_fixed"], f"triangles ({sizes['size_fixed']}² image)"),
            ("pixels", lambda r: r.faces == sizes["faces_fixed"], f"pixels ({sizes['faces_fixed']:,} faces)"),
        ),
        strict=True,
    ):
        for stage, style in (
            ("rasterize", "o-"),
            ("bin (host)", "s--"),
            ("render", "^-"),
            ("shade_fg", "v-"),
        ):
            points = sorted(
                (getattr(r, axis), r.steady_s) for r in size_rows if r.stage == stage and select(r)
            )
            if points:
                ax.loglog(*zip(*points, strict=True), style, label=f"{stage} steady")
        points = sorted(
            (getattr(r, axis), r.first_s) for r in size_rows if r.stage == "rasterize" and select(r)
        )
        ax.loglog(*zip(*points, strict=True), "o:", color="gray", label="rasterize first call")
        ax.set_xlabel(label)
        ax.set_ylabel("seconds")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    effect_rows = [r for r in rows if r.sweep == "effects"]
    if effect_rows:
        ax = axes[2]
        ax.barh([r.stage for r in effect_rows][::-1], [r.steady_s * 1e3 for r in effect_rows][::-1])
        ax.set_xscale("log")
        ax.set_xlabel(f"steady shading time (ms, log scale), {effect_rows[0].foreground:,} px")
        ax.tick_params(axis="y", labelsize=7)
    fig.suptitle(
        f"lightfit forward model — {info['device_kind']} / {info['cpu_model']} — {info['date']}", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


# ------------------------------------------------------------------------------------------------ main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results", help="output folder")
    parser.add_argument("--quick", action="store_true", help="small sweep (about a minute on a CPU)")
    parser.add_argument("--tag", default=None, help="device tag in file names (default: cpu, gpu-h100, ...)")
    parser.add_argument("--repeats", type=int, default=5, help="warm calls per measurement (median reported)")
    parser.add_argument(
        "--rss-probe", nargs=2, type=int, metavar=("FREQUENCY", "SIZE"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)

    if args.rss_probe:
        print(json.dumps(rss_probe(*args.rss_probe)))
        return 0

    def log(message):
        print(message, file=sys.stderr, flush=True)

    info = device_info()
    tag = args.tag or device_tag(info)
    log(f"device {info['device_kind']} ({info['platform']}), CPU {info['cpu_model']}, tag {tag}")
    if args.quick:
        face_targets, size_fixed = (1_000, 10_000, 100_000), 256
        sizes, faces_fixed = (128, 256, 512), 10_000
        effects_case = (10_000, 256)
    else:
        face_targets, size_fixed = (1_000, 3_000, 10_000, 30_000, 100_000, 300_000, 1_000_000), 512
        sizes, faces_fixed = (128, 256, 512, 1024, 2048), 100_000
        effects_case = (100_000, 512)

    started = time.perf_counter()
    jax.block_until_ready(lf.rasterize(sphere_mesh(2), camera_for(16)))  # backend start-up, not measured
    rows: list[Row] = []
    done: set[tuple[int, int]] = set()
    cases = [(frequency_for(f), size_fixed) for f in face_targets] + [
        (frequency_for(faces_fixed), s) for s in sizes
    ]
    for frequency, size in cases:
        if (frequency, size) not in done:
            done.add((frequency, size))
            log(f"size sweep: {20 * frequency**2:,} faces, {size}^2")
            rows += measure_size(frequency, size, args.repeats, log)
    log("per-effect shading")
    rows += measure_effects(frequency_for(effects_case[0]), effects_case[1], args.repeats, log)
    log("peak RSS probe (fresh process, 512^2, ~100k faces)")
    rss = run_rss_probe(frequency_for(100_000), 512, log)

    info["load_end"] = _load()
    fixed = {"size_fixed": size_fixed, "faces_fixed": 20 * frequency_for(faces_fixed) ** 2}
    fits = scaling_fits(rows, fixed["faces_fixed"], size_fixed)
    for fit in fits:
        log(
            f"  {fit['stage']:<11} vs {fit['axis']:<9}: b = {fit['exponent']:.2f} (largest 3: "
            f"{fit['exponent_top3']:.2f})"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"forward_{tag}"
    command = (
        "PYTHONPATH=. python benchmarks/forward.py"
        + (" --quick" if args.quick else "")
        + (f" --tag {args.tag}" if args.tag else "")
    )
    write_csv(stem.with_suffix(".csv"), rows, info)
    write_markdown(stem.with_suffix(".md"), rows, fits, rss, info, command, fixed)
    plotted = write_plot(stem.with_suffix(".png"), rows, fixed, info)
    log(
        f"wrote {stem}.csv, {stem}.md"
        + (f", {stem}.png" if plotted else " (no matplotlib: no plot)")
        + f" in {time.perf_counter() - started:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
