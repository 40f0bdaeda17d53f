"""Shared helpers of the fit benchmarks (accuracy_vs_time, peers, scaling).

* **timing** (`time_call`): the first call (trace + compile + run) apart from the steady state, the median of
  ``repeats`` further calls, each ended with ``jax.block_until_ready``; ``compile_s = first_s - median_s``.
* **machine** (`machine_info`, `device_tag`): CPU model, cores, load average, JAX backend and
  ``jax.devices()[0].device_kind``, date; the tag (``cpu``, ``gpu-<card>``) goes into every output file name.
* **output** (`write_csv`, `write_markdown`, `fmt`, `merge_rows`): CSV for machines, a Markdown table for
  people, both headed by the machine and the date; rows of split sweeps merged (``--append``).
* **power laws** (`power_law`): least squares in log-log, exponent and R^2.
* **captures** (`build_capture`): the fixed benchmark captures, built with `data_synth` where it imports
  (it needs trimesh) and otherwise with the NumPy fallback here (icosphere / torus built in NumPy, rendered by
  lightfit's own forward model, the same noise model). The ``source`` column of every result says which.
* **fitting pieces**: the effects and free parameters a fit derives (`effects_for`, `free_for`), the same
  multi-start anchors `lightfit.fit_problem` solves from (`fit_starts`: the engine's own start construction,
  `lightfit.engine.select_starts`, on `lightfit.fitting.engine_input`), a fixed perturbation of the truth
  (`perturbed_start`), the best solution of a `lightfit.engine.solve_starts` (`best_solution`).
* **accuracy** (`accuracy`): direction error (degrees), intensity / shininess / position relative errors, and
  the error in units of the Cramér–Rao bound.

Benchmarks measure; nothing here asserts a time.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import functools
import inspect
import math
import os
import platform
import re
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # allow `python benchmarks/<script>.py` without PYTHONPATH
    sys.path.insert(0, str(ROOT))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import lightfit  # noqa: E402
from lightfit import engine as _engine  # noqa: E402
from lightfit.effects import Effects  # noqa: E402
from lightfit.fitting import engine_input, free_parameters  # noqa: E402
from lightfit.geometry import angle_between_deg  # noqa: E402
from lightfit.scene import (  # noqa: E402
    AmbientLight,
    AreaLight,
    Camera,
    DirectionalLight,
    LightRig,
    Material,
    Mesh,
    PointLight,
)
from lightfit.sensor import NoiseModel, Sensor, linear_to_srgb_np  # noqa: E402

DEFAULT_OUT = ROOT / "benchmarks" / "results"
#: The initial Phong exponent every benchmark fit is given (the truth is 20 or 32): the closed-form starts
#: cross it with `lightfit.init.SHININESS_LADDER` (8 is within 25% of 10 and left out; see `fit_starts`).
INITIAL_SHININESS = 10.0


def optional(module: str):
    """Import ``module`` or return ``None`` (optional peers and plots)."""
    try:
        return __import__(module, fromlist=["_"])
    except Exception:  # ImportError, or a broken install (e.g. a GL library missing)
        return None


def note(message: str) -> None:
    print(f"[note] {message}", flush=True)


def log(message: str) -> None:
    print(message, flush=True)


# --------------------------------------------------------------------------------------------- machine


def dtype_name() -> str:
    return "f64" if jax.config.jax_enable_x64 else "f32"


def device_kind() -> str:
    return str(jax.devices()[0].device_kind)


def device_tag() -> str:
    """``cpu`` or ``gpu-<card>`` (e.g. ``gpu-h100-80gb-hbm3``), for file names."""
    device = jax.devices()[0]
    if device.platform == "cpu":
        return "cpu"
    slug = re.sub(r"[^a-z0-9]+", "-", device.device_kind.lower()).strip("-")
    slug = re.sub(r"^nvidia-", "", slug)
    return f"{'gpu' if device.platform in ('gpu', 'cuda', 'rocm') else device.platform}-{slug}"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def lightfit_commit() -> str:
    """``LIGHTFIT_COMMIT`` from the environment (for a copied tree), else ``git rev-parse`` of the checkout,
    with ``+dirty`` when lightfit/ has uncommitted changes."""
    if os.environ.get("LIGHTFIT_COMMIT"):
        return os.environ["LIGHTFIT_COMMIT"]
    import subprocess
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "lightfit"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (head + ("+dirty" if dirty else "")) if head else "unknown"


def machine_info(quick: bool) -> dict[str, Any]:
    """What the numbers were measured on (written at the top of every result)."""
    try:
        load = "%.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        load = "n/a"
    import optimistix
    return {
        "lightfit_commit": lightfit_commit(),
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "device": device_kind(),
        "backend": jax.default_backend(),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "load_avg_1_5_15": load,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "optimistix": getattr(optimistix, "__version__", "?"),
        "sweep": "quick (tiny sweep; not for conclusions)" if quick else "full",
    }


# ---------------------------------------------------------------------------------------------- timing


@dataclasses.dataclass(frozen=True)
class Timing:
    """``first_s``: first call (trace + compile + run); ``median_s``/``min_s``: over ``times`` after it."""

    first_s: float
    median_s: float
    min_s: float
    times: tuple[float, ...]

    @property
    def compile_s(self) -> float:
        """First call minus a steady call: tracing and compilation (and first-touch costs)."""
        return max(self.first_s - self.median_s, 0.0)


def block(out):
    try:
        return jax.block_until_ready(out)
    except Exception:  # non-array leaves
        return out


def time_call(fn: Callable[[], Any], repeats: int = 3, *, warmup: int = 0) -> tuple[Timing, Any]:
    """Time ``fn()``: the first call, ``warmup`` untimed calls, then the median of ``repeats`` calls."""
    start = time.perf_counter()
    out = block(fn())
    first = time.perf_counter() - start
    for _ in range(warmup):
        block(fn())
    times = []
    for _ in range(max(repeats, 1)):
        start = time.perf_counter()
        out = block(fn())
        times.append(time.perf_counter() - start)
    return Timing(first, statistics.median(times), min(times), tuple(times)), out


# ---------------------------------------------------------------------------------------------- output


def fmt(value, digits: int = 3) -> str:
    """Compact text for tables: 3 significant digits, ints as ints, '' for None/NaN."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            return "" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        if value == 0:
            return "0"
        magnitude = abs(value)
        if 1e-3 <= magnitude < 1e5:
            return f"{value:.{digits}g}"
        return f"{value:.{max(digits - 1, 1)}e}"
    return str(value)


def output_path(out: Path, stem: str, suffix: str, tag: str | None = None) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    return out / f"{stem}_{tag or device_tag()}{suffix}"


def write_csv(path: Path, rows: list[dict], machine: dict) -> Path:
    """Rows (dicts) to CSV; columns are the union of keys in first-seen order; machine info as ``#`` lines."""
    columns: list[str] = []
    for row in rows:
        columns.extend(key for key in row if key not in columns)
    with open(path, "w", newline="") as handle:
        for key, value in machine.items():
            handle.write(f"# {key}: {value}\n")
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({key: _csv_value(row.get(key)) for key in columns})
    return path


def _csv_value(value):
    if value is None:
        return ""
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


def _parse(value: str):
    if value == "":
        return None
    if value in ("True", "False"):
        return value == "True"
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def read_csv(path: Path) -> list[dict]:
    """Rows of a `write_csv` file, values parsed back (int, float, bool, None for empty, else str)."""
    with open(path) as handle:
        lines = [line for line in handle if not line.startswith("#")]
    return [{key: _parse(value) for key, value in row.items()} for row in csv.DictReader(lines)]


def read_machine(path: Path) -> dict[str, str]:
    """The ``# key: value`` machine lines at the top of a `write_csv` file."""
    machine = {}
    with open(path) as handle:
        for line in handle:
            if not line.startswith("# "):
                break
            key, _, value = line[2:].rstrip("\n").partition(": ")
            machine[key] = value
    return machine


def merge_rows(old: list[dict], new: list[dict], key: Callable[[dict], tuple]) -> list[dict]:
    """``old`` rows not re-measured in ``new`` (same ``key``), then ``new``: for sweeps split over several
    invocations (``--append``). Keys are compared as strings, since CSV round trips change types."""
    def skey(row):
        return tuple(str(v) for v in key(row))

    fresh = {skey(row) for row in new}
    return [row for row in old if skey(row) not in fresh] + list(new)


def previous_rows(path: Path, append: bool) -> list[dict]:
    """The rows already in ``path`` when appending (none otherwise, or when there is no such file)."""
    if not append or not path.exists():
        return []
    rows = read_csv(path)
    note(f"appending to {path} ({len(rows)} earlier rows; re-measured ones are replaced)")
    return rows


def markdown_table(rows: list[dict], columns: list[tuple[str, str]]) -> str:
    """``columns``: (key, header) pairs."""
    lines = ["| " + " | ".join(header for _, header in columns) + " |",
             "|" + "|".join("---" for _ in columns) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(fmt(row.get(key)) for key, _ in columns) + " |")
    return "\n".join(lines)


def machine_header(machine: dict) -> str:
    return "\n".join(f"- **{key}**: {value}" for key, value in machine.items())


def write_markdown(path: Path, title: str, machine: dict, sections: list[tuple[str, str]]) -> Path:
    """A Markdown file: title, machine block, then ``(heading, body)`` sections."""
    parts = [f"# {title}", "", machine_header(machine), ""]
    for heading, body in sections:
        parts.extend([f"## {heading}", "", body.strip(), ""])
    path.write_text("\n".join(parts))
    return path


# ------------------------------------------------------------------------------------------- power law


def power_law(x, y) -> dict[str, float]:
    """Fit ``y = c x^k`` by least squares on ``log y`` vs ``log x``: ``{"exponent", "prefactor", "r2"}``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    keep = (x > 0) & (y > 0) & np.isfinite(x) & np.isfinite(y)
    if keep.sum() < 2:
        return {"exponent": float("nan"), "prefactor": float("nan"), "r2": float("nan")}
    lx, ly = np.log(x[keep]), np.log(y[keep])
    k, a = np.polyfit(lx, ly, 1)
    residual = ly - (a + k * lx)
    total = np.sum((ly - ly.mean()) ** 2)
    r2 = 1.0 - float(np.sum(residual ** 2) / total) if total > 0 else float("nan")
    return {"exponent": float(k), "prefactor": float(math.exp(a)), "r2": r2}


# -------------------------------------------------------------------------------------------- captures


@dataclasses.dataclass(frozen=True)
class LightDef:
    """A light placed relative to the camera (as `data_synth.LightPlacement`)."""

    kind: str
    polar_degrees: float
    azimuth_degrees: float = 0.0
    strength: float = 1.0
    distance_radii: float = 4.0
    size_radii: float = 0.8


@dataclasses.dataclass(frozen=True)
class CaptureDef:
    """A fixed benchmark capture: every value explicit so the two builders make the same scene."""

    name: str
    scene: str  # "sphere" or "torus"
    lights: tuple[LightDef, ...]
    ambient: float = 0.05
    ks: float = 0.3
    shininess: float = 32.0
    noise: float = 0.002
    seed: int = 101
    suite_name: str | None = None  # the data_synth suite entry this is (when it is one)
    description: str = ""


CAPTURES: dict[str, CaptureDef] = {
    "dir1": CaptureDef(
        "dir1",
        "sphere",
        (LightDef("directional", 30, 20),),
        seed=101,
        suite_name="easy_sphere",
        description="sphere, 1 directional + ambient, Phong n=32 (= data_synth easy_sphere)",
    ),
    "dir_point": CaptureDef(
        "dir_point",
        "torus",
        (LightDef("directional", 35, 30), LightDef("point", 50, 150, 0.6)),
        ambient=0.06,
        ks=0.3,
        shininess=20.0,
        noise=0.005,
        seed=201,
        description="torus, directional + point + ambient, Phong n=20",
    ),
    "area": CaptureDef(
        "area",
        "sphere",
        (LightDef("area", 35, 20, 1.0, distance_radii=3.5, size_radii=0.8),),
        seed=103,
        description="sphere, one 3x3-sample area light + ambient, Phong n=32",
    ),
}


@dataclasses.dataclass(frozen=True, eq=False)
class Capture:
    """A synthetic capture in memory, ready to fit."""

    name: str
    source: str  # "data_synth" or "numpy"
    size: int
    mesh: Mesh
    material: Material
    cameras: tuple[Camera, ...]
    pixels: tuple[np.ndarray, ...]  # stored values in [0, 1], (H, W, 3)
    sensor: Sensor
    noise: NoiseModel
    rig: LightRig  # truth
    shading: str = "pixel"
    specular_model: str = "phong"

    @property
    def kinds(self) -> tuple[str, ...]:
        return self.rig.kinds

    @property
    def guess(self) -> Material:
        """The material a fit is given: the true ka, kd, ks (known) and a generic initial shininess
        (`INITIAL_SHININESS`), so that no start sits on the true exponent."""
        return eqx.tree_at(lambda m: m.shininess, self.material,
                           jnp.asarray(INITIAL_SHININESS, self.material.kd.dtype))

    def observations(self) -> list:
        return [lightfit.Observation(camera, pixels)
                for camera, pixels in zip(self.cameras, self.pixels, strict=True)]

    @property
    def center(self) -> np.ndarray:
        v = np.asarray(self.mesh.vertices, np.float64)
        return 0.5 * (v.min(axis=0) + v.max(axis=0))


def data_synth_available() -> bool:
    return optional("data_synth") is not None


def build_capture(name: str, size: int, *, source: str = "auto", lights: tuple[LightDef, ...] | None = None,
                  seed: int | None = None, ks: float | None = None) -> Capture:
    """The fixed capture ``name`` (a key of `CAPTURES`) at ``size`` x ``size`` pixels.

    ``source``: ``"data_synth"``, ``"numpy"`` or ``"auto"`` (data_synth when it imports). ``lights``,
    ``seed``, ``ks`` override the definition (the scaling benchmark varies them).
    """
    definition = CAPTURES[name]
    changes = {k: v for k, v in (("lights", lights), ("seed", seed), ("ks", ks)) if v is not None}
    if changes:
        definition = dataclasses.replace(definition, suite_name=None, **changes)
    if source == "auto":
        source = "data_synth" if data_synth_available() else "numpy"
    if source == "data_synth":
        return _build_data_synth(definition, size)
    if source == "numpy":
        return _build_numpy(definition, size)
    raise ValueError(f"unknown capture source {source!r}")


def _build_data_synth(definition: CaptureDef, size: int) -> Capture:
    import data_synth as ds

    if definition.suite_name is not None:
        spec = ds.get_spec(definition.suite_name).replace(size=size)
    else:
        placements = tuple(
            ds.LightPlacement(
                d.kind, d.polar_degrees, d.azimuth_degrees, d.strength, d.distance_radii, d.size_radii
            )
            for d in definition.lights
        )
        spec = ds.CaptureSpec(f"bench_{definition.name}", definition.scene, lights=placements,
                              ambient=definition.ambient, ks=definition.ks, shininess=definition.shininess,
                              noise=definition.noise, size=size, seed=definition.seed)
    synth = ds.build(spec)
    pixels = tuple(_to_unit(image, synth.noise) for image in synth.images)
    return Capture(
        definition.name,
        "data_synth",
        size,
        synth.mesh,
        synth.material,
        tuple(synth.cameras),
        pixels,
        synth.sensor,
        synth.noise,
        synth.rig,
        synth.shading,
        synth.specular_model,
    )


def _to_unit(image: np.ndarray, noise: NoiseModel) -> np.ndarray:
    if noise.bit_depth == 32:
        return np.asarray(image, np.float32)
    return image.astype(np.float32) / np.float32(2 ** noise.bit_depth - 1)


# ---- the NumPy fallback (no trimesh): same definitions, meshes built here, lightfit's forward model


def icosphere(subdivisions: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere by repeated 4-way splitting (``subdivisions=4``: 2562 vertices, 5120 faces, like
    ``trimesh.creation.icosphere``); faces counter-clockwise seen from outside."""
    from benchmarks.forward import icosahedron  # the one copy of the 12 vertices and 20 faces

    base_vertices, base_faces = icosahedron()
    vertices = list(base_vertices)
    faces = [tuple(int(i) for i in face) for face in base_faces]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def midpoint(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:  # noqa: B023 - called in this iteration
                m = vertices[a] + vertices[b]
                vertices.append(m / np.linalg.norm(m))
                cache[key] = len(vertices) - 1  # noqa: B023 - called in this iteration
            return cache[key]  # noqa: B023 - called in this iteration

        new_faces = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            new_faces.extend([(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)])
        faces = new_faces
    v = np.asarray(vertices)
    return v, np.asarray(faces, np.int64)


def _rotation_x(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def torus_mesh(major: float = 0.7, minor: float = 0.3, major_sections: int = 64, minor_sections: int = 32
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Torus about the z axis tilted -50 degrees about x (as data_synth's torus): vertices, faces, normals."""
    u = 2 * np.pi * np.arange(major_sections) / major_sections
    w = 2 * np.pi * np.arange(minor_sections) / minor_sections
    uu, ww = np.meshgrid(u, w, indexing="ij")
    ring = np.stack([np.cos(uu), np.sin(uu), np.zeros_like(uu)], axis=-1)
    normal = np.cos(ww)[..., None] * ring + np.sin(ww)[..., None] * np.array([0.0, 0.0, 1.0])
    vertices = major * ring + minor * normal
    index = np.arange(major_sections * minor_sections).reshape(major_sections, minor_sections)
    i0, j0 = index, np.roll(index, -1, axis=1)
    i1, j1 = np.roll(index, -1, axis=0), np.roll(np.roll(index, -1, axis=0), -1, axis=1)
    faces = np.concatenate(
        [np.stack([i0, i1, j1], -1).reshape(-1, 3), np.stack([i0, j1, j0], -1).reshape(-1, 3)]
    )
    rotation = _rotation_x(-50.0)
    vertices = vertices.reshape(-1, 3) @ rotation.T
    normal = normal.reshape(-1, 3) @ rotation.T
    # Orient faces outward (counter-clockwise seen from outside).
    tri = vertices[faces]
    face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("fi,fi->f", face_normal, normal[faces].sum(axis=1)) < 0
    faces[flip] = faces[flip][:, ::-1]
    return vertices, faces, normal


_DEFAULT_VIEW = np.array([0.3, 0.35, 1.0]) / np.linalg.norm([0.3, 0.35, 1.0])


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def direction_at(axis, polar_degrees: float, azimuth_degrees: float = 0.0) -> np.ndarray:
    """As `data_synth.direction_at`: ``polar`` from ``axis``, azimuth 0 toward world +y ("above")."""
    axis = _unit(axis)
    helper = np.array([0.0, 1.0, 0.0]) if abs(axis[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    across = _unit(np.cross(helper, axis))
    up = np.cross(axis, across)
    polar, azimuth = math.radians(polar_degrees), math.radians(azimuth_degrees)
    return _unit(
        math.cos(polar) * axis + math.sin(polar) * (math.cos(azimuth) * up + math.sin(azimuth) * across)
    )


def _tint(rng: np.random.Generator, strength: float = 0.1) -> np.ndarray:
    color = 1.0 - strength * rng.uniform(0.0, 1.0, 3)
    return color / color.max()


def place_light(d: LightDef, toward: np.ndarray, irradiance: np.ndarray, radius: float):
    direction = direction_at(toward, d.polar_degrees, d.azimuth_degrees)
    if d.kind == "directional":
        return DirectionalLight(direction=direction, intensity=irradiance)
    distance = d.distance_radii * radius
    if d.kind == "point":
        return PointLight(position=direction * distance, intensity=irradiance * distance ** 2)
    side = d.size_radii * radius
    return AreaLight(center=direction * distance, normal=-direction, size=(side, side),
                     intensity=irradiance * distance ** 2 / (side * side), samples_per_side=3)


def _apply_noise(linear: np.ndarray, noise: NoiseModel, rng: np.random.Generator) -> np.ndarray:
    """As `data_synth.apply_noise` then decode to [0, 1]: shot, read, clip, sRGB, 8-bit."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, None)
    if noise.gain > 0:
        x = rng.poisson(x / noise.gain).astype(np.float64) * noise.gain
    if noise.read_sigma > 0:
        x = x + rng.normal(0.0, noise.read_sigma, size=x.shape)
    x = np.clip(x, 0.0, 1.0)
    encoded = linear_to_srgb_np(x) if noise.srgb else x
    top = 2 ** noise.bit_depth - 1
    return (np.rint(np.clip(encoded, 0.0, 1.0) * top) / top).astype(np.float32)


def _build_numpy(definition: CaptureDef, size: int, peak: float = 0.85) -> Capture:
    if definition.scene == "sphere":
        vertices, faces = icosphere(4)
        normals = vertices
    elif definition.scene == "torus":
        vertices, faces, normals = torus_mesh()
    else:
        raise ValueError(f"the NumPy capture builder has no scene {definition.scene!r}")
    mesh = Mesh.from_arrays(vertices.astype(np.float32), faces, normals.astype(np.float32))
    radius = float(np.max(np.linalg.norm(vertices, axis=1)))
    distance = radius / math.sin(0.75 * math.radians(40.0) / 2.0)
    camera = Camera.look_at(_DEFAULT_VIEW * distance, fov_y_degrees=40.0, width=size, height=size)
    rig_rng, material_rng, noise_rng = (np.random.default_rng(s)
                                        for s in np.random.SeedSequence(definition.seed).spawn(3))
    toward = _unit(np.asarray(camera.center))
    lights = [place_light(d, toward, d.strength * _tint(rig_rng), radius) for d in definition.lights]
    rig = LightRig(lights, AmbientLight(definition.ambient * _tint(rig_rng)))
    kd = 0.7 * _tint(material_rng, 0.25)
    material = Material(ka=kd, kd=kd, ks=np.full(3, definition.ks), shininess=definition.shininess)
    noise = NoiseModel(gain=10.0 * definition.noise ** 2, read_sigma=definition.noise, bit_depth=8, srgb=True)
    effects = Effects(light_kinds=rig.kinds, ambient=True, specular=definition.ks > 0)
    gbuffer = lightfit.rasterize(mesh, camera)
    radiance = np.asarray(lightfit.shade(gbuffer, rig, material, effects), np.float64)
    mask = np.asarray(gbuffer.mask)
    scale = peak / radiance.max(axis=2)[mask].max()
    rig = LightRig([eqx.tree_at(lambda li: li.intensity, li, li.intensity * scale) for li in rig.lights],
                   AmbientLight(rig.ambient.intensity * scale))
    clean = np.clip(np.asarray(lightfit.shade(gbuffer, rig, material, effects), np.float64), 0.0, 1.0)
    pixels = _apply_noise(clean, noise, noise_rng)
    return Capture(
        definition.name,
        "numpy",
        size,
        mesh,
        material,
        (camera,),
        (pixels,),
        Sensor(1.0, srgb=True),
        noise,
        rig,
    )


# ------------------------------------------------------------------------------------------ fit pieces


def effects_for(capture: Capture, *, shading: str | None = None, kinds=None) -> Effects:
    """The `Effects` `lightfit.fit_observations` derives for this capture (ambient fitted, ks known)."""
    return Effects(
        light_kinds=tuple(kinds or capture.kinds),
        ambient=True,
        specular=bool(np.any(np.asarray(capture.material.ks) > 0)),
        specular_model=capture.specular_model,
        shading=shading or capture.shading,
        albedo=capture.mesh.albedo_source,
    )


def free_for(effects: Effects):
    free, _ = free_parameters(effects.light_kinds, ambient=True, shininess=True, effects=effects)
    return free


def build(capture: Capture, effects: Effects, pixel_fraction: float = 1.0, seed: int = 0):
    """`lightfit.build_problem` for the capture: rasterize once, compact, whiten by the noise model."""
    problem, _ = lightfit.build_problem(
        capture.mesh,
        capture.guess,
        capture.observations(),
        effects,
        capture.sensor,
        capture.noise,
        pixel_fraction=pixel_fraction,
        seed=seed,
    )
    return problem


def _accepts(fn, name: str) -> bool:
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def full_fit(capture: Capture, options, *, shading: str | None = None):
    """The user-facing fit, end to end: rasterize + compact + closed-form init + multi-start solve +
    re-weighting + covariance (`lightfit.fit_observations`). The true rig's lights are passed as templates
    (their *fixed* attributes only: point attenuation, area-light size/normal/samples); the material is
    `Capture.guess` (known reflectances, initial shininess `INITIAL_SHININESS`)."""
    kwargs = dict(
        kinds=capture.kinds,
        sensor=capture.sensor,
        noise=capture.noise,
        ambient=True,
        fit_shininess=True,
        shading=shading or capture.shading,
        specular_model=capture.specular_model,
        options=options,
    )
    if _accepts(lightfit.fit_observations, "templates"):
        return lightfit.fit_observations(capture.mesh, capture.guess, capture.observations(),
                                         templates=capture.rig.lights, **kwargs)
    # Older fit_observations without templates: the same steps through the public pieces.
    effects = effects_for(capture, shading=shading)
    problem, _ = lightfit.build_problem(capture.mesh, capture.guess, capture.observations(), effects,
                                        capture.sensor, capture.noise, pixel_fraction=options.pixel_fraction,
                                        seed=options.seed)
    return lightfit.fit_problem(problem, free_for(effects), options=options, noise=capture.noise,
                                templates=capture.rig.lights)


def fit_starts(problem, free, options, material: Material | None = None, templates=None,
               noise: NoiseModel | None = None) -> list[tuple[LightRig, Material]]:
    """The anchors `lightfit.fit_problem` solves from without a user guess, from the engine's own start
    construction (`lightfit.engine.select_starts`: closed-form candidates crossed with the shininess ladder,
    scored with closed-form intensities, the ``options.n_starts`` best), on the same
    `lightfit.fitting.engine_input`
    (`template_rig`-based template) a fit builds. ``material`` is ignored: the engine starts from the
    problem's material (`build` gives it `Capture.guess`). Compiled once per structure and options."""
    del material
    member = engine_input(problem, free, templates=templates, noise=noise)
    rigs, materials, _ = _engine_starts(member, free, options)
    count = int(np.asarray(materials.shininess).shape[0])
    return [(index(rigs, i), index(materials, i)) for i in range(count)]


@functools.partial(jax.jit, static_argnames=("free", "options"))
def _engine_starts(member, free, options):
    return _engine.select_starts(member, free, options)


def stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def anchors(starts, free, length_scale):
    """Stacked `lightfit.Parameterization` anchors for `lightfit.engine.solve_starts`."""
    return stack([lightfit.Parameterization.anchored(rig, mat, free, length_scale) for rig, mat in starts])


def best_solution(out) -> tuple[LightRig, Material, int, float, int]:
    """From ``solve_starts``'s ``(params, theta, cost, status, steps)``: rig, material, status, cost, steps of
    the lowest-cost start."""
    params, theta, cost, status, steps = out
    cost = np.asarray(cost)
    best = int(np.argmin(np.where(np.isfinite(cost), cost, np.inf)))
    rig, material = index(params, best).unpack(theta[best])
    return rig, material, int(status[best]), float(cost[best]), int(steps[best])


def _rotate_toward(direction: np.ndarray, degrees: float) -> np.ndarray:
    d = _unit(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e = _unit(helper - helper @ d * d)
    a = math.radians(degrees)
    return math.cos(a) * d + math.sin(a) * e


def perturbed_start(
    rig: LightRig,
    material: Material,
    center: np.ndarray,
    *,
    degrees: float = 10.0,
    intensity_factor: float = 1.25,
    shininess_factor: float = 1.5,
) -> tuple[LightRig, Material]:
    """A fixed, deterministic start near the truth: every light direction turned by ``degrees`` (point/area
    lights moved on their sphere about the object), intensities and ambient times ``intensity_factor`` /
    its inverse, shininess times ``shininess_factor``. For solver-only timings that should not depend on
    the closed-form init."""
    lights = []
    for light in rig.lights:
        if isinstance(light, DirectionalLight):
            light = eqx.tree_at(
                lambda li: li.direction,
                light,
                jnp.asarray(_rotate_toward(np.asarray(light.direction), degrees), light.direction.dtype),
            )
        else:
            get = (lambda li: li.position) if isinstance(light, PointLight) else (lambda li: li.center)
            offset = np.asarray(get(light), np.float64) - center
            moved = center + np.linalg.norm(offset) * _rotate_toward(offset, degrees)
            light = eqx.tree_at(get, light, jnp.asarray(moved, light.intensity.dtype))
        lights.append(eqx.tree_at(lambda li: li.intensity, light, light.intensity * intensity_factor))
    ambient = AmbientLight(rig.ambient.intensity / intensity_factor)
    material = eqx.tree_at(lambda m: m.shininess, material, material.shininess * shininess_factor)
    return LightRig(lights, ambient), material


# -------------------------------------------------------------------------------------------- accuracy


def _toward(light, center: np.ndarray) -> np.ndarray:
    if isinstance(light, DirectionalLight):
        return _unit(np.asarray(light.direction))
    p = np.asarray(light.position if isinstance(light, PointLight) else light.center, np.float64)
    return _unit(p - center)


def accuracy(rig: LightRig, material: Material, truth: LightRig, true_material: Material, center: np.ndarray,
             crb=None) -> dict[str, float]:
    """Errors of a fitted rig against the truth.

    ``dir_err_deg``: largest angle between fitted and true directions toward each light (from the object
    center for point/area lights); ``intensity_rel_err``: largest ``|I - I_true| / |I_true|`` (RGB norm) over
    the lights; ``ambient_rel_err``; ``shininess_rel_err``; ``position_rel_err``: largest position error of
    point/area lights over their distance to the object. With a `lightfit.CramerRaoBound` at the truth:
    ``err_over_crb`` = RMS over all fitted entries of error / bound (a direction counts once, its angle over
    its RMS angular bound) -- about 1 for an efficient estimator; ``dir_err_over_crb`` for directional lights.
    """
    out: dict[str, float] = {}
    angles, intensity, position = [], [], []
    for fitted, true in zip(rig.lights, truth.lights, strict=True):
        angles.append(float(angle_between_deg(_toward(fitted, center), _toward(true, center))))
        ti = np.asarray(true.intensity, np.float64)
        intensity.append(
            float(np.linalg.norm(np.asarray(fitted.intensity, np.float64) - ti) / np.linalg.norm(ti))
        )
        if not isinstance(true, DirectionalLight):
            get = (lambda li: li.position) if isinstance(true, PointLight) else (lambda li: li.center)
            tp = np.asarray(get(true), np.float64)
            position.append(
                float(np.linalg.norm(np.asarray(get(fitted), np.float64) - tp) / np.linalg.norm(tp - center))
            )
    out["dir_err_deg"] = max(angles) if angles else float("nan")
    out["intensity_rel_err"] = max(intensity) if intensity else float("nan")
    ta = np.asarray(truth.ambient.intensity, np.float64)
    out["ambient_rel_err"] = float(np.linalg.norm(np.asarray(rig.ambient.intensity, np.float64) - ta)
                                   / max(np.linalg.norm(ta), 1e-12))
    tn = float(true_material.shininess)
    out["shininess_rel_err"] = abs(float(material.shininess) - tn) / tn
    out["position_rel_err"] = max(position) if position else float("nan")
    if crb is not None:
        out.update(_crb_ratios(rig, material, truth, true_material, center, crb))
    return out


def _crb_ratios(rig, material, truth, true_material, center, crb) -> dict[str, float]:
    std = dict(zip(crb.names, np.asarray(crb.std, np.float64), strict=True))
    z: list[float] = []
    dir_z: list[float] = []
    channels = ("r", "g", "b")
    for i, (fitted, true) in enumerate(zip(rig.lights, truth.lights, strict=True)):
        prefix = f"lights[{i}]"
        if isinstance(true, DirectionalLight):
            bound = crb.direction_std_deg[i]
            if bound:
                value = float(angle_between_deg(_toward(fitted, center), _toward(true, center))) / bound
                z.append(value)
                dir_z.append(value)
        else:
            get = (lambda li: li.position) if isinstance(true, PointLight) else (lambda li: li.center)
            diff = np.asarray(get(fitted), np.float64) - np.asarray(get(true), np.float64)
            for c, axis in enumerate("xyz"):
                bound = std.get(f"{prefix}.position.{axis}")
                if bound:
                    z.append(diff[c] / bound)
        diff = np.asarray(fitted.intensity, np.float64) - np.asarray(true.intensity, np.float64)
        for c, ch in enumerate(channels):
            bound = std.get(f"{prefix}.intensity.{ch}")
            if bound:
                z.append(diff[c] / bound)
    diff = np.asarray(rig.ambient.intensity, np.float64) - np.asarray(truth.ambient.intensity, np.float64)
    for c, ch in enumerate(channels):
        bound = std.get(f"ambient.intensity.{ch}")
        if bound:
            z.append(diff[c] / bound)
    bound = std.get("material.shininess")
    if bound:
        z.append((float(material.shininess) - float(true_material.shininess)) / bound)
    z_arr = np.asarray(z)
    return {
        "err_over_crb": float(np.sqrt(np.mean(z_arr**2))) if z else float("nan"),
        "dir_err_over_crb": max(dir_z) if dir_z else float("nan"),
        "crb_dir_deg": (
            min(b for b in crb.direction_std_deg if b) if any(crb.direction_std_deg) else float("nan")
        ),
    }


def crb_at_truth(capture: Capture, problem, free):
    """Cramér–Rao bound at the true rig for this problem (noise model re-weighted at the true model)."""
    return lightfit.cramer_rao_bound(problem, free, capture.rig, capture.material, capture.noise)
