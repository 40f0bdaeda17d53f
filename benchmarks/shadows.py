"""Cast shadows: their cost per light kind and resolution, and fit accuracy with and without them.

    PYTHONPATH=. python benchmarks/shadows.py [--sizes 64,128,256] [--fit-size 64] [--no-fits] [--quick]
        [--out benchmarks/results]

**Cost** (scene ``blob``: 5120 faces; ``two_objects``: 1292): per light kind (directional, point, area 4x4)
and image size, the host visibility of the foreground pixels (`lightfit.shadows.with_visibility`: binned ray
casting; no compilation, steady = median of 3), the boundary test a fit adds per round (6 moved copies of the
light, `boundary_mask`), and the shader with and without the shadow term (jit: first call = trace + compile
+ run, steady = median of 3 warm calls).

**Accuracy** (``--fit-size`` px, the suite's shadowed hard cases plus ``two_objects`` under a light from the
upper left): the photos have cast shadows; each is fitted with the effect (`lightfit.fitting.fit_shadowed`)
and without (``FitOptions(shadows=False)``): direction error (directional lights) or position error (point
lights, in object radii), its standard error, reduced chi-square, solves, wall time (compilation included).
Writes ``shadows_<tag>.csv|md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

import lightfit as lf  # noqa: E402
from benchmarks.common import (  # noqa: E402
    fmt,
    machine_info,
    markdown_table,
    output_path,
    time_call,
    write_csv,
    write_markdown,
)
from data_synth.rigs import single_view, unit  # noqa: E402
from data_synth.scenes import make_scene  # noqa: E402
from data_synth.suite import LightPlacement, build, get_spec  # noqa: E402
from lightfit.shadows import boundary_mask, rig_visibility, with_visibility  # noqa: E402


def _lights(radius: float):
    toward = unit([-1.0, 0.5, 0.3])
    return {
        "directional": lf.DirectionalLight(toward, 1.0),
        "point": lf.PointLight(3.0 * radius * toward, 9.0),
        "area": lf.AreaLight(3.0 * radius * toward, -toward, (0.8 * radius, 0.8 * radius), 9.0,
                             samples_per_side=4),
    }


def _cost_row(scene: str, mesh: lf.Mesh, kind: str, rig: lf.LightRig, camera: lf.Camera) -> dict:
    material = lf.Material(ka=1.0, kd=0.7)
    gbuffer = lf.rasterize(mesh, camera)
    visibility, shadowed = time_call(lambda: with_visibility(gbuffer, mesh, rig), repeats=3)
    compact, _ = shadowed.compact()
    position = np.asarray(compact.surface.position)
    normal = np.asarray(compact.surface.normal)
    seen = rig_visibility(mesh, position, normal, rig)
    boundary, flips = time_call(lambda: boundary_mask(mesh, position, normal, rig, seen), repeats=1)
    on = lf.Effects(light_kinds=(kind,), ambient=True, shadows=True)
    off = dataclasses.replace(on, shadows=False)
    shade = jax.jit(lf.shade, static_argnames="effects")
    plain, _ = time_call(lambda: shade(compact, rig, material, off), repeats=3)
    with_term, _ = time_call(lambda: shade(compact, rig, material, on), repeats=3)
    return dict(section="cost", scene=scene, faces=mesh.num_faces, kind=kind, size=camera.width,
                pixels=int(np.asarray(gbuffer.mask).sum()), samples=seen[0].shape[1],
                shadowed_fraction=float(1 - seen[0].mean()), visibility_first_s=visibility.first_s,
                visibility_s=visibility.median_s, boundary_s=boundary.median_s,
                boundary_pixels=int(flips.sum()), shade_compile_s=plain.compile_s, shade_s=plain.median_s,
                shade_shadow_compile_s=with_term.compile_s, shade_shadow_s=with_term.median_s)


def cost_rows(sizes, scenes=("blob", "two_objects")) -> list[dict]:
    rows = []
    for scene in scenes:
        geometry = make_scene(scene)
        mesh = lf.Mesh.from_trimesh(geometry.mesh)
        for kind, light in _lights(geometry.radius).items():
            rig = lf.LightRig([light], lf.AmbientLight(0.05))
            for size in sizes:
                rows.append(_cost_row(scene, mesh, kind, rig, single_view(geometry.radius, width=size)[0]))
                print(scene, kind, size, fmt(rows[-1]["visibility_s"]), flush=True)
    return rows


def _cases(size: int):
    cases = []
    for name in ("hard_shadow_grazing", "hard_shadow_close_point", "hard_shadow_two_objects"):
        cases.append(dataclasses.replace(get_spec(name), size=size))
    cases.append(dataclasses.replace(get_spec("hard_shadow_two_objects"), name="two_objects_higher",
                                     lights=(LightPlacement("directional", 60.0, 75.0),), seed=311))
    return cases


def _error(truth, light, radius):
    if truth.kind == "directional":
        return lf.angle_between_deg(light.direction, truth.direction), "deg"
    return float(np.linalg.norm(np.asarray(light.position) - np.asarray(truth.position)) / radius), "radii"


def accuracy_rows(size: int) -> list[dict]:
    rows = []
    for spec in _cases(size):
        synth = build(spec)
        top = 2 ** synth.noise.bit_depth - 1
        observations = [lf.Observation(c, np.asarray(im, np.float64) / top)
                        for c, im in zip(synth.cameras, synth.images, strict=True)]
        truth = synth.rig.lights[0]
        radius = synth.geometry.radius
        for shadows in (True, False):
            start = time.perf_counter()
            result = lf.fit_observations(synth.mesh, synth.material, observations, kinds=synth.rig.kinds,
                                         sensor=synth.sensor, noise=synth.noise, fit_shininess=False,
                                         options=lf.FitOptions(shadows=shadows))
            seconds = time.perf_counter() - start
            light = result.rig.lights[0]
            error, unit_name = _error(truth, light, radius)
            if truth.kind == "directional":
                std = result.direction_std_deg[0]
            else:
                std = float(np.sqrt(np.mean(np.square(
                    [s for n, s in zip(result.names, result.std, strict=True)
                     if n.startswith("lights[0].position")])))) / radius
            words = next((w for w in result.held if w.startswith("shadows:")), "")
            found = re.search(r"(\d+) solve\(s\); (\d+) pixels", words)
            solves, excluded = (int(found[1]), int(found[2])) if found else (1, 0)
            rows.append(dict(section="accuracy", case=spec.name, scene=spec.scene, kind=truth.kind, size=size,
                             shadows=shadows, excluded_pixels=excluded, error=error, unit=unit_name, std=std,
                             error_in_std=error / std if std else float("nan"),
                             reduced_chi2=result.reduced_chi2, status=result.status, solves=solves,
                             time_s=seconds))
            print(spec.name, shadows, fmt(error), fmt(std), fmt(result.reduced_chi2), flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="64,128,256")
    parser.add_argument("--fit-size", type=int, default=64)
    parser.add_argument("--no-fits", action="store_true")
    parser.add_argument("--quick", action="store_true", help="sizes 64 only, no fits")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    sizes = [64] if args.quick else [int(s) for s in args.sizes.split(",")]
    machine = machine_info(args.quick)
    cost = cost_rows(sizes)
    accuracy = [] if (args.no_fits or args.quick) else accuracy_rows(args.fit_size)
    rows = cost + accuracy
    write_csv(output_path(args.out, "shadows", ".csv"), rows, machine)
    sections = [("Cost of the shadow effect (per light, one view)", markdown_table(cost, [
        ("scene", "scene"), ("faces", "faces"), ("kind", "light"), ("size", "px"), ("pixels", "fg pixels"),
        ("samples", "samples"), ("shadowed_fraction", "shadowed"), ("visibility_s", "visibility s"),
        ("boundary_s", "boundary test s"), ("shade_s", "shade s"), ("shade_shadow_s", "shade+shadow s"),
        ("shade_compile_s", "compile s"), ("shade_shadow_compile_s", "compile+shadow s")]))]
    if accuracy:
        sections.append(("Fits with and without the effect", markdown_table(accuracy, [
            ("case", "case"), ("kind", "light"), ("size", "px"), ("shadows", "shadows"), ("error", "error"),
            ("unit", "unit"), ("std", "std error"), ("error_in_std", "error / std"),
            ("reduced_chi2", "reduced chi2"), ("solves", "solves"), ("excluded_pixels", "excluded px"),
            ("status", "status"),
            ("time_s", "time s")])))
    write_markdown(output_path(args.out, "shadows", ".md"), "Cast shadows: cost and accuracy", machine,
                   sections)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
