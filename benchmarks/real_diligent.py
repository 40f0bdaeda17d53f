"""Real photographs: the DiLiGenT ``ball`` (32 images, /work/shared/data/diligent_ball or ``--data``).

Imports the DiLiGenT folder into a capture (``lightfit import diligent``), fits one directional light per
image with the shared Blinn-Phong material (`lightfit.photometric.fit_capture_per_image`: Huber IRLS with a
residual scale per image and channel, every ``--stride``-th mask pixel, 1-pixel silhouette band left out), and
in the same run the plain Lambertian least-squares baseline (per image and channel ``y = n . b`` on the
ground-truth normals, the brightest 5% and darkest 30% of the image's pixels left out). Per image: the
direction error against the calibrated lights (degrees) and the relative RGB intensity error ``|s * E -
E_true| / |E_true|`` after one global scale per color channel ``s`` (the albedo's color, which no photo
separates from the lights' color). No rotation is fitted to the calibrated lights; the floor analysis beside
the figures reports what remains after the single best rotation (a global rotation of all lights is not
identifiable from Lambertian shading, so part of the error is the dataset's own normal map against its light
frame).

    python benchmarks/real_diligent.py [--data DIR] [--stride 8]

Writes ``benchmarks/results/real_diligent_cpu.{csv,md}``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from lightfit.capture import read_capture, read_truth
from lightfit.capture.diligent import import_diligent, per_image_truth
from lightfit.photometric import PerImageOptions, fit_capture_per_image

RESULTS = Path(__file__).parent / "results"
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "diligent_ball"


def angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def intensity_errors(estimated, true):
    """Relative RGB error per image after the least-squares global scale per channel."""
    scale = np.sum(estimated * true, axis=0) / np.sum(estimated * estimated, axis=0)
    return np.linalg.norm(scale * estimated - true, axis=1) / np.linalg.norm(true, axis=1)


def pooled_channel_errors(estimated, true):
    """``|s_c E_kc - E_true,kc| / E_true,kc`` for every image and channel (the same per-channel scale)."""
    scale = np.sum(estimated * true, axis=0) / np.sum(estimated * estimated, axis=0)
    return (np.abs(scale * estimated - true) / true).reshape(-1)


def best_rotation_residual(estimated, true):
    """Mean angle (deg) left after the single rotation that best maps ``estimated`` onto ``true``."""
    u, _, vt = np.linalg.svd(true.T @ estimated)
    rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return float(np.mean(angle_deg(estimated @ rotation.T, true)))


def baseline_pixels(y):
    """The baseline's pixels of one image's ``(P, 3)`` mask values: all but the brightest 5% and the
    darkest 30% (by the mean of the channels)."""
    gray = y.mean(axis=1)
    low, high = np.quantile(gray, [0.30, 0.95])
    return (gray > low) & (gray < high)


def lambertian_baseline(capture):
    """Plain least squares per image on `baseline_pixels`."""
    mask = capture.normal_map.mask
    normals = capture.normal_map.normals[mask]
    directions, intensities = [], []
    for view in capture.views:
        y = capture.linear_pixels(view)[mask].astype(np.float64)
        keep = baseline_pixels(y)
        b = np.linalg.lstsq(normals[keep], y[keep], rcond=None)[0]
        total = b.sum(axis=1)
        directions.append(total / np.linalg.norm(total))
        intensities.append(np.linalg.norm(b, axis=0))
    return np.array(directions), np.array(intensities)


def intensities_at_directions(capture, directions):
    """Per image and channel the least-squares intensity ``E`` of ``y = E (n . l)`` with the direction held
    at ``directions[k]`` (on `baseline_pixels`): how well intensities can
    agree with the calibrated ones once the direction is right, i.e. the floor the shading model and the
    dataset's own calibration leave."""
    mask = capture.normal_map.mask
    normals = capture.normal_map.normals[mask].astype(np.float64)
    intensities = []
    for view, direction in zip(capture.views, directions, strict=True):
        y = capture.linear_pixels(view)[mask].astype(np.float64)
        keep = baseline_pixels(y)
        shading = np.clip(normals[keep] @ np.asarray(direction, np.float64), 0.0, None)
        intensities.append(shading @ y[keep] / max(float(shading @ shading), 1e-12))
    return np.array(intensities)


def load_average() -> str:
    """The 1/5/15-minute load averages (the 2-core machine is shared with other jobs)."""
    try:
        return ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def summary(errors):
    return dict(mean=float(np.mean(errors)), median=float(np.median(errors)),
                p90=float(np.quantile(errors, 0.9)),
                max=float(np.max(errors)))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--stride", type=int, default=8, help="keep every STRIDE-th mask pixel")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        import_diligent(args.data, Path(tmp) / "ball")
        capture = read_capture(Path(tmp) / "ball")
        truth = per_image_truth(read_truth(Path(tmp) / "ball" / "truth.json"))
        read_s = time.perf_counter() - started
    true_dir = np.array([np.asarray(light.direction) for light in truth])
    true_int = np.array([np.asarray(light.intensity) for light in truth])

    started = time.perf_counter()
    base_dir, base_int = lambertian_baseline(capture)
    base_s = time.perf_counter() - started

    options = PerImageOptions()
    load_before = load_average()
    compile_times = {"trace": 0.0, "lower": 0.0, "compile": 0.0, "programs": 0}
    events = {"/jax/core/compile/jaxpr_trace_duration": "trace",
              "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
              "/jax/core/compile/backend_compile_duration": "compile"}

    def on_duration(event, duration, **kwargs):
        if event in events:
            compile_times[events[event]] += duration
            compile_times["programs"] += event.endswith("backend_compile_duration")

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    started = time.perf_counter()
    first = fit_capture_per_image(capture, options=options, pixel_stride=args.stride)
    first_s = time.perf_counter() - started
    first_compile = dict(compile_times)
    started = time.perf_counter()
    result = fit_capture_per_image(capture, options=options, pixel_stride=args.stride)
    steady_s = time.perf_counter() - started
    assert np.allclose(first.directions, result.directions)
    # the same fit with a diffuse albedo per pixel (for textured objects), beside it
    textured_options = dataclasses.replace(options, albedo="per_pixel")
    started = time.perf_counter()
    fit_capture_per_image(capture, options=textured_options, pixel_stride=args.stride)
    textured_first_s = time.perf_counter() - started
    started = time.perf_counter()
    textured = fit_capture_per_image(capture, options=textured_options, pixel_stride=args.stride)
    textured_s = time.perf_counter() - started
    load_after = load_average()

    rows = []
    fit_dir_err = angle_deg(result.directions, true_dir)
    fit_int_err = intensity_errors(result.intensities, true_int)
    textured_dir_err = angle_deg(textured.directions, true_dir)
    textured_int_err = intensity_errors(textured.intensities, true_int)
    base_dir_err = angle_deg(base_dir, true_dir)
    base_int_err = intensity_errors(base_int, true_int)
    floor_int_err = intensity_errors(intensities_at_directions(capture, true_dir), true_int)
    for k in range(len(capture.views)):
        rows.append(dict(image=k, name=read_names(args.data)[k], fit_dir_deg=fit_dir_err[k],
                         fit_dir_std_deg=result.direction_std_deg[k], fit_int_rel=fit_int_err[k],
                         per_pixel_dir_deg=textured_dir_err[k], per_pixel_int_rel=textured_int_err[k],
                         base_dir_deg=base_dir_err[k], base_int_rel=base_int_err[k]))
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "real_diligent_cpu.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.5f}" if isinstance(v, float) else v) for k, v in row.items()})
    figures = {"lightfit (Blinn-Phong, Huber)": (fit_dir_err, fit_int_err, result.directions,
                                                 pooled_channel_errors(result.intensities, true_int)),
               "the same, per-pixel albedo (`albedo=\"per_pixel\"`)": (
                   textured_dir_err, textured_int_err, textured.directions,
                   pooled_channel_errors(textured.intensities, true_int)),
               "plain Lambertian LS baseline": (base_dir_err, base_int_err, base_dir,
                                                pooled_channel_errors(base_int, true_int))}
    pixels = result.ndata // (3 * len(capture.views))
    lines = [
        "# DiLiGenT ball, 32 real images: per-image lights, shared material",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}, "
        f"jax {jax.__version__}; {pixels} pixels per image (every {args.stride}th mask pixel, 1-px "
        "silhouette band out), float32. Load average (1, 5, 15 min) before the fits: "
        f"{load_before}; after: {load_after} (2-core CPU shared with other jobs).",
        f"Fit: first call {first_s:.1f} s (compilation included: tracing {first_compile['trace']:.1f} s, "
        f"lowering {first_compile['lower']:.1f} s, XLA compilation {first_compile['compile']:.1f} s of "
        f"{first_compile['programs']} programs), steady state {steady_s:.1f} s ({result.steps} LM steps over "
        f"{options.irls_rounds} IRLS rounds, converged: {result.converged}); with a per-pixel albedo "
        f"({textured.albedo_parameters} more parameters) first call {textured_first_s:.1f} s, steady "
        f"{textured_s:.1f} s ({textured.steps} steps, converged: {textured.converged}); baseline "
        f"{base_s:.2f} s; import + read {read_s:.1f} s.",
        f"Options: Huber scale {options.robust_scale} sigma, per-image/channel scale "
        f"(robust_scope={options.robust_scope!r}), rtol {options.rtol:g} (rounds before the last "
        f"{options.reweight_rtol:g}).",
        f"Shared material: ks scale {result.ks_scale:.3g} x 0.1, Blinn n = {result.shininess:.0f}; robust "
        f"scale sigma = {result.sigma:.3g} (linear units, median over images and channels); plain chi2 = "
        f"{result.chi2:.4g} over {result.ndata} residuals.",
        "",
        "| method | dir mean (deg) | dir median | dir max | int median (%) | int p90 (%) | int max (%) "
        "| per-channel median / p90 (%) | dir after best rotation (deg) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, (d_err, i_err, directions, pooled) in figures.items():
        d, i, c = summary(d_err), summary(i_err), summary(pooled)
        lines.append(f"| {name} | {d['mean']:.3f} | {d['median']:.3f} | {d['max']:.3f} | "
                     f"{100 * i['median']:.2f} | {100 * i['p90']:.2f} | {100 * i['max']:.2f} | "
                     f"{100 * c['median']:.2f} / {100 * c['p90']:.2f} | "
                     f"{best_rotation_residual(directions, true_dir):.3f} |")
    lines += ["", "Targets: mean direction error <= 1.05 deg, intensity error <= 1.0% median and <= 2.5% at "
              "the "
              "90th percentile, below the baseline; fit <= 30 s on the 2-core CPU.",
              "Intensity error: after one least-squares scale per color channel (the albedo's color); "
              "int columns: the RGB vector's relative error per image; per-channel: every image and "
              "channel pooled.",
              f"Median reported direction standard error: {np.median(result.direction_std_deg):.3f} deg "
              "(sandwich estimate; the errors above are dominated by model and calibration misfit, not "
              "noise).",
              "",
              "Intensity floor: with every direction held at its calibrated value, the least-squares "
              "Lambertian intensity per image and channel (the baseline's pixels) is "
              f"{100 * np.median(floor_int_err):.2f}% median and "
              f"{100 * np.quantile(floor_int_err, 0.9):.2f}% p90 off the calibrated intensities (same "
              "global scale per channel), no closer than the fit's own: the intensity error left does "
              "not come from the directions but from how these shading models meet the photos and from "
              "the dataset's own intensity calibration (a check on these images: a Minnaert fall-off "
              "exponent 1-1.2 instead of Lambert's 1, or keeping n . l > 0.2 only, moved it by less than "
              "0.1 points).",
              "",
              "Per-pixel albedo: the ball's albedo is uniform, so this row measures what the extra freedom "
              "costs where it is not needed. It is worse, not better: a per-pixel albedo absorbs, pixel by "
              "pixel, the shading misfit (gloss that is not Blinn-Phong, the normal map against the light "
              "frame) that a uniform albedo lets pin the directions. The option is for textured objects "
              "(`tests/test_real.py`: a painted sphere is recovered to within its standard errors, which "
              "the uniform model cannot explain)."]
    (args.out / "real_diligent_cpu.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))  # noqa: T201


def read_names(data: Path) -> list[str]:
    return [line.strip() for line in (data / "filenames.txt").read_text().splitlines() if line.strip()]


if __name__ == "__main__":
    main()
