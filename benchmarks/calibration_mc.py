"""Monte-Carlo calibration: are the reported error bars right, and is the estimator efficient?

    python benchmarks/calibration_mc.py                      # 3 configurations x 200 replicates
    python benchmarks/calibration_mc.py --replicates 1000 --configs dir_point_64 \
        --stem calibration_mc_dir_point_r1000
    python benchmarks/calibration_mc.py --replicates 20 --out /tmp/mc   # a smoke run

For each configuration one clean photo is rendered with lightfit's forward model; ``--replicates`` noisy
copies are drawn with `data_synth.noise` (the camera pipeline: shot, read, clip at 0 and 1, encode, quantize)
and each is fitted by the default pipeline from scratch: closed-form candidates, the best one as the start
(the batch path, `lightfit.fitting.fit_batch`: every replicate is one member of a single vmapped engine
program, starts included), LM with Cholesky, re-weighting at the fitted model when there is shot noise,
covariance and flags per replicate.

Per fitted entry (direction tilts in degrees in the tangent plane at the true direction, intensities,
positions, shininess):

* ``var_ratio`` = empirical variance / Cramér–Rao bound (``lightfit.cramer_rao_bound`` at the truth, with the
  noise model), with its 95% interval (chi-square with R - 1 degrees of freedom); ``mse_ratio`` includes bias;
* ``z = (estimate - truth) / reported std``: mean and standard deviation (1 if the error bars are right);
* ``coverage``: fraction of replicates whose ``estimate +- 1.96 std`` contains the truth, with its 95%
  (Wilson) interval.

Targets: var_ratio <= 1.15 and coverage in [93%, 97%]. With R replicates the sampling spread of var_ratio is
about sqrt(2 / R) (0.10 at R = 200) and that of the coverage sqrt(0.95 * 0.05 / R) (1.5 points at R = 200),
so each row also says whether its interval reaches the target (``consistent``). Outputs in ``--out``
(default benchmarks/results): ``<stem>_<device>.csv`` and ``<stem>_<device>.md`` (stem ``calibration_mc``).
Benchmarks measure; nothing here asserts.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path

import common  # noqa: F401  (puts the repository on sys.path)
import equinox as eqx
import numpy as np
import trimesh
from common import log, machine_info, markdown_table, output_path, write_csv, write_markdown
from scipy import stats

import lightfit as lf
from data_synth.noise import apply_noise
from data_synth.rigs import direction_at, unit
from lightfit.fitting import FitOptions, fit_batch, prepare
from lightfit.params import tangent_basis

VIEW = unit((0.3, 0.35, 1.0))
EYE = 3.2 * VIEW
MATERIAL = lf.Material(ka=0.6, kd=(0.7, 0.65, 0.6), ks=0.3, shininess=32.0)
INITIAL_SHININESS = 20.0
PEAK = 0.85


@dataclasses.dataclass(frozen=True)
class Config:
    name: str
    lights: tuple  # (kind, polar from the view, azimuth, strength)
    noise: lf.NoiseModel
    description: str
    size: int = 64
    ambient: float = 0.05


CONFIGS = {
    "dir1_64": Config("dir1_64", (("directional", 35.0, 20.0, 1.0),),
                      lf.NoiseModel(gain=0.0, read_sigma=0.01, bit_depth=32, srgb=False),
                      "1 directional + ambient + shininess, 64^2, Gaussian read noise 0.01, float linear"),
    "dir_point_64": Config("dir_point_64", (("directional", 35.0, 20.0, 1.0), ("point", 50.0, 150.0, 0.6)),
                           lf.NoiseModel(gain=0.0, read_sigma=0.01, bit_depth=32, srgb=False),
                           "directional + point (4 radii) + ambient + shininess, 64^2, read noise 0.01"),
    "srgb8_shot_64": Config("srgb8_shot_64", (("directional", 35.0, 20.0, 1.0),),
                            lf.NoiseModel(gain=1e-3, read_sigma=0.005, bit_depth=8, srgb=True),
                            "1 directional + ambient + shininess, 64^2, sRGB 8-bit, shot 1e-3 + read 0.005"),
}


def build_truth(config: Config):
    mesh = lf.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=4, radius=1.0))
    camera = lf.Camera.look_at(EYE, width=config.size, height=config.size, fov_y_degrees=40.0)
    lights = []
    for kind, polar, azimuth, strength in config.lights:
        direction = direction_at(VIEW, polar, azimuth)
        if kind == "directional":
            color = np.array([1.0, 0.9, 0.8])
            lights.append(lf.DirectionalLight(direction=direction, intensity=strength * color))
        else:
            color = np.array([0.8, 0.9, 1.0])
            lights.append(lf.PointLight(position=4.0 * direction, intensity=16.0 * strength * color))
    rig = lf.LightRig(lights, lf.AmbientLight(config.ambient))
    clean = np.asarray(lf.render(lf.Scene(mesh, MATERIAL, rig=rig), camera), np.float64)
    scale = PEAK / clean.max()  # brightest pixel at PEAK of full scale
    rig = lf.LightRig([eqx.tree_at(lambda li: li.intensity, light, light.intensity * scale)
                       for light in rig.lights], lf.AmbientLight(rig.ambient.intensity * scale))
    clean = np.asarray(lf.render(lf.Scene(mesh, MATERIAL, rig=rig), camera), np.float64)
    return mesh, camera, rig, clean


def stored_to_unit(stored: np.ndarray, noise: lf.NoiseModel) -> np.ndarray:
    top = 2 ** noise.bit_depth - 1 if noise.bit_depth != 32 else 1
    return stored.astype(np.float64) / top


def components(prefix: str, labels: str, vector) -> dict[str, float]:
    return {f"{prefix}.{c}": float(v) for c, v in zip(labels, np.asarray(vector), strict=True)}


def truth_of(names, rig: lf.LightRig, material: lf.Material) -> dict[str, float]:
    truth = {}
    for index, light in enumerate(rig.lights):
        prefix = f"lights[{index}]"
        if light.kind == "directional":
            truth[f"{prefix}.direction.u"] = truth[f"{prefix}.direction.v"] = 0.0
        else:
            truth.update(components(f"{prefix}.position", "xyz", light.position))
        truth.update(components(f"{prefix}.intensity", "rgb", light.intensity))
    truth.update(components("ambient.intensity", "rgb", rig.ambient.intensity))
    truth["material.shininess"] = float(material.shininess)
    return {name: truth[name] for name in names}


def estimates_of(result: lf.FitResult, rig: lf.LightRig) -> np.ndarray:
    """Natural values, with each directional light's tilts (degrees) measured in the true tangent plane."""
    values = np.array(result.values, np.float64)
    for index, (light, fitted) in enumerate(zip(rig.lights, result.rig.lights, strict=True)):
        if light.kind != "directional":
            continue
        true_dir = np.asarray(light.direction, np.float64)
        fit_dir = np.asarray(fitted.direction, np.float64)
        basis = np.asarray(tangent_basis(true_dir), np.float64)
        u = result.names.index(f"lights[{index}].direction.u")
        values[u:u + 2] = np.degrees(np.arctan2(basis @ fit_dir, true_dir @ fit_dir))
    return values


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def run_config(config: Config, replicates: int, seed: int) -> tuple[list[dict], dict]:
    started = time.perf_counter()
    mesh, camera, rig, clean = build_truth(config)
    noise, sensor = config.noise, lf.Sensor(1.0, config.noise.srgb)
    guess = lf.Material(ka=MATERIAL.ka, kd=MATERIAL.kd, ks=MATERIAL.ks, shininess=INITIAL_SHININESS)
    effects, free, _ = prepare(mesh, guess, kinds=rig.kinds)
    # The bound at the truth, on the clean photo's pixels (weights from the noise model at the true model).
    clean_stored = stored_to_unit(apply_noise(clean, dataclasses.replace(noise, gain=0.0, read_sigma=0.0),
                                              np.random.default_rng(0)), noise)
    base, _ = lf.build_problem(mesh, guess, [lf.Observation(camera, clean_stored)], effects, sensor, noise)
    bound = lf.cramer_rao_bound(base, free, rig, MATERIAL, noise)
    # Replicates: the camera pipeline on the clean exposed linear image, each fitted from scratch.
    streams = np.random.SeedSequence(seed).spawn(replicates)
    problems = []
    for stream in streams:
        pixels = stored_to_unit(apply_noise(clean, noise, np.random.default_rng(stream)), noise)
        problem, _ = lf.build_problem(mesh, guess, [lf.Observation(camera, pixels)], effects, sensor, noise)
        problems.append(problem)
    built = time.perf_counter()
    results, batch_stats = fit_batch(problems, free, options=FitOptions(), noises=[noise] * replicates)
    fitted = time.perf_counter()

    names = results[0].names
    truth = truth_of(names, rig, MATERIAL)
    estimates = np.stack([estimates_of(result, rig) for result in results])
    reported = np.stack([np.asarray(result.std, np.float64) for result in results])
    converged = np.array([result.success for result in results])
    rows = []
    for k, name in enumerate(names):
        error = estimates[:, k] - truth[name]
        crb = float(bound.std[bound.names.index(name)])
        variance = float(np.var(estimates[:, k], ddof=1))
        var_ratio = variance / crb ** 2
        dof = replicates - 1
        low, high = var_ratio * dof / stats.chi2.ppf(0.975, dof), var_ratio * dof / stats.chi2.ppf(0.025, dof)
        z = error / reported[:, k]
        covered = int(np.sum(np.abs(z) <= 1.959964))
        c_low, c_high = wilson(covered, replicates)
        rows.append({
            "config": config.name, "parameter": name, "replicates": replicates, "truth": truth[name],
            "crb_std": crb, "empirical_std": math.sqrt(variance),
            "mean_reported_std": float(np.mean(reported[:, k])),
            "bias_in_crb": float(np.mean(error)) / crb,
            "var_ratio": var_ratio, "var_ratio_lo95": low, "var_ratio_hi95": high,
            "mse_ratio": float(np.mean(error ** 2)) / crb ** 2,
            "z_mean": float(np.mean(z)), "z_std": float(np.std(z, ddof=1)),
            "coverage": covered / replicates, "coverage_lo95": c_low, "coverage_hi95": c_high,
            "var_ratio_ok": var_ratio <= 1.15, "coverage_ok": 0.93 <= covered / replicates <= 0.97,
            "consistent": low <= 1.15 and c_low <= 0.97 and c_high >= 0.93,
        })
    summary = {
        "config": config.name, "description": config.description, "replicates": replicates,
        "pixels": int(base.num_used), "bucket": int(base.num_pixels), "converged": int(converged.sum()),
        "flagged": int(sum(bool(result.flags) for result in results)),
        "failures": "; ".join(f"#{i}: {result.status}, reduced chi2 {result.reduced_chi2:.3g}"
                              for i, result in enumerate(results) if not result.success) or "none",
        "build_s": built - started, "fit_s": fitted - built, "batch_solve_s": batch_stats.solve_s,
        "batch_assess_s": batch_stats.assess_s, "padding_fraction": batch_stats.padding_fraction,
    }
    return rows, summary


COLUMNS = [("parameter", "parameter"), ("truth", "truth"), ("crb_std", "CRB std"),
           ("empirical_std", "empirical std"), ("mean_reported_std", "mean reported std"),
           ("var_ratio", "var / CRB"), ("var_ratio_lo95", "lo95"), ("var_ratio_hi95", "hi95"),
           ("bias_in_crb", "bias / CRB std"), ("z_mean", "z mean"), ("z_std", "z std"),
           ("coverage", "coverage"), ("coverage_lo95", "lo95"), ("coverage_hi95", "hi95"),
           ("var_ratio_ok", "var <= 1.15"), ("coverage_ok", "cov in 93-97%"), ("consistent", "consistent")]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--replicates", type=int, default=200, help="noise replicates per configuration")
    parser.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated, of {list(CONFIGS)}")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    parser.add_argument("--stem", default="calibration_mc", help="output file stem (default calibration_mc)")
    args = parser.parse_args(argv)
    machine = machine_info(quick=args.replicates < 200)
    machine["replicates"] = args.replicates
    all_rows, summaries = [], []
    for name in args.configs.split(","):
        log(f"{name}: {args.replicates} replicates")
        rows, summary = run_config(CONFIGS[name], args.replicates, args.seed)
        log(f"{name}: built in {summary['build_s']:.1f} s, fitted in {summary['fit_s']:.1f} s, "
            f"{summary['converged']}/{args.replicates} converged")
        all_rows.extend(rows)
        summaries.append(summary)
    csv_path = write_csv(output_path(args.out, args.stem, ".csv"), all_rows, machine)
    setup, targets = __doc__.split("\n\n", 2)[2].split("Targets:")
    sections = [("Setup", setup.strip()), ("Targets", "Targets:" + targets.split("Outputs in")[0].rstrip())]
    sections.append(("Runs", markdown_table(summaries, [
        ("config", "config"), ("description", "what"), ("replicates", "replicates"), ("pixels", "pixels"),
        ("converged", "converged"), ("flagged", "with flags"), ("failures", "not a success (status)"),
        ("build_s", "synthesize + build s"), ("fit_s", "fit s"),
        ("batch_solve_s", "engine s (starts, solves, covariance)"), ("batch_assess_s", "host words s"),
        ("padding_fraction", "padding")])))
    for summary in summaries:
        rows = [row for row in all_rows if row["config"] == summary["config"]]
        worst_var = max(row["var_ratio"] for row in rows)
        coverages = [row["coverage"] for row in rows]
        text = (f"{summary['description']}. Largest var/CRB {worst_var:.3f}; "
                f"coverage {min(coverages):.1%} to {max(coverages):.1%}.\n\n" + markdown_table(rows, COLUMNS))
        sections.append((summary["config"], text))
    md_path = write_markdown(output_path(args.out, args.stem, ".md"), "Monte-Carlo calibration",
                             machine, sections)
    log(f"wrote {csv_path} and {md_path}")


if __name__ == "__main__":
    main()
