"""``lightfit fit`` on a capture with ``rig.per_image`` (one directional light per image, shared unknown
material): the per-image-lights solver (`lightfit.photometric`) runs from the command line, writes the usual
outputs, and its exit status follows the verdict; bad ``rig.per_image`` fields are one-line input errors.

One tiny capture (5 images of a 40-px sphere normal map, Blinn-Phong, known read noise) is fitted twice with
the same shapes and options, so the solver compiles once; the robust default's verdict is checked in
``tests/slow/test_per_image_robust_cli.py`` (another compiled program).
"""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pytest

import lightfit as lf
from lightfit import cli
from lightfit.capture import NormalMap, Truth, write_capture
from lightfit.capture.diligent import PER_IMAGE_TRUTH_KEY

SIZE = 40
SIGMA = 0.004
DIRECTIONS = np.array([[0.3, -0.2, -1.0], [-0.35, 0.1, -1.0], [0.05, 0.4, -1.0], [0.2, 0.3, -0.9],
                       [-0.15, -0.35, -1.0]])  # toward the lights; the camera looks along +z
DIRECTIONS = DIRECTIONS / np.linalg.norm(DIRECTIONS, axis=1, keepdims=True)
INTENSITIES = np.array([[0.9, 0.8, 0.7], [0.6, 0.7, 0.8], [0.8, 0.8, 0.8], [0.7, 0.6, 0.9],
                        [0.75, 0.9, 0.65]])
MATERIAL = lf.Material(ka=0.0, kd=0.7, ks=0.25, shininess=30.0)


def sphere(camera: lf.Camera):
    """Unit-sphere normals (world = camera frame here) and mask on the orthographic camera's grid."""
    v, u = np.mgrid[0:SIZE, 0:SIZE].astype(float)
    K = np.asarray(camera.K)
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    inside = x * x + y * y < 1.0
    normals = np.stack([x, y, -np.sqrt(np.clip(1.0 - x * x - y * y, 0.0, 1.0))], axis=-1)
    return np.where(inside[..., None], normals, 0.0), inside


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    camera = lf.Camera(K=lf.scene.intrinsics(0.45 * SIZE, 0.45 * SIZE, (SIZE - 1) / 2, (SIZE - 1) / 2),
                       R=np.eye(3), t=np.zeros(3), width=SIZE, height=SIZE, model="orthographic")
    normals, mask = sphere(camera)
    gbuffer = lf.raster.gbuffer_from_normal_map(camera, normals, mask)
    effects = lf.Effects(light_kinds=("directional",), ambient=False, specular=True, specular_model="blinn")
    rng = np.random.default_rng(5)
    images = []
    for direction, intensity in zip(DIRECTIONS, INTENSITIES, strict=True):
        light = lf.DirectionalLight(direction, intensity)
        clean = np.asarray(lf.shade_light(gbuffer, light, MATERIAL, effects))
        images.append(np.clip(clean + rng.normal(0.0, SIGMA, clean.shape), 0.0, 1.0))
    lights = [{"direction": d.tolist(), "intensity": e.tolist()} for d, e in zip(DIRECTIONS, INTENSITIES,
                                                                                  strict=True)]
    noise = lf.NoiseModel(read_sigma=SIGMA, bit_depth=16, srgb=False)
    truth = Truth(rig=lf.LightRig([lf.DirectionalLight(DIRECTIONS[0], INTENSITIES[0])], lf.AmbientLight(0.0)),
                  material=MATERIAL, noise=noise, scene="sphere", extra={PER_IMAGE_TRUTH_KEY: lights})
    start = lf.Material(ka=0.0, kd=0.7, ks=0.1, shininess=10.0)  # kd: the gauge, held at its true value
    return write_capture(tmp_path_factory.mktemp("ps") / "ps", mesh=None,
                         normal_map=NormalMap(camera, normals, mask), material=start,
                         cameras=[camera] * len(images), images=images, rig_kinds=["directional"],
                         ambient=False, sensor=lf.Sensor(srgb=False), noise=noise, fit_ks=True,
                         specular_model="blinn", truth=truth, per_image_lights=True)


def test_fit_runs_the_per_image_solver_and_recovers_the_lights(capture_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["fit", str(capture_dir), "--out", str(out), "--robust", "none"]) == 0
    printed = capsys.readouterr().out
    folder = out / capture_dir.name
    for name in ("result.json", "report.txt", "fit.png", "convergence.png"):
        assert (folder / name).is_file(), name
    data = json.loads((folder / "result.json").read_text())
    assert data["success"] and data["status"] == "converged" and data["capture"]["per_image_lights"]
    assert [light["image"] for light in data["lights"]] == data["capture"]["views"]
    directions = np.array([light["direction"] for light in data["lights"]])
    sigma = np.array([light["direction_std_deg"] for light in data["lights"]])
    error = np.degrees(np.arccos(np.clip(np.sum(directions * DIRECTIONS, axis=1), -1, 1)))
    assert np.all(sigma > 0) and np.all(error < 4.0 * sigma), (error, sigma)
    intensities = np.array([light["intensity"] for light in data["lights"]])
    intensity_std = np.array([light["intensity_std"] for light in data["lights"]])
    assert np.all(np.abs(intensities - INTENSITIES) < 4.0 * intensity_std)
    material = data["material"]
    assert abs(material["shininess"] - 30.0) < 4.0 * material["shininess_std"]
    assert set(material["fitted"]) == {"ks_scale", "shininess"}
    statistics = data["statistics"]
    assert 0.9 < statistics["reduced_chi2"] < 1.1 and statistics["nvarys"] == 5 * 5 + 2
    assert np.asarray(data["covariance"]).shape == (27, 27)
    assert data["options"]["robust"] is None
    report = (folder / "report.txt").read_text()
    assert "lights[4]: directional (image" in report and "vs truth: direction error" in report
    assert "true intensities x (" in report  # compared in the fit's gauge (albedo x intensity)
    assert "one directional light per image" in report and "converged" in printed



def test_per_pixel_albedo_from_the_command_line(capture_dir, tmp_path):
    """``--albedo per-pixel``: the per-image solver fits a diffuse albedo per pixel with the lights (here on
    a uniform sphere: the same lights within their, larger, errors); the result says so, and its reduced
    chi-square counts the albedo's parameters (near 1, not 1 - 3/15); ``albedo.png`` holds the map."""
    out = tmp_path / "out"
    assert cli.main(["fit", str(capture_dir), "--out", str(out), "--robust", "none", "--albedo", "per-pixel",
                     "--no-plots"]) == 0
    data = json.loads((out / capture_dir.name / "result.json").read_text())
    assert data["success"] and data["options"]["albedo"] == "per_pixel"
    directions = np.array([light["direction"] for light in data["lights"]])
    sigma = np.array([light["direction_std_deg"] for light in data["lights"]])
    error = np.degrees(np.arccos(np.clip(np.sum(directions * DIRECTIONS, axis=1), -1, 1)))
    assert np.all(error < 4.0 * sigma), (error, sigma)
    assert 0.9 < data["statistics"]["reduced_chi2"] < 1.1
    assert any("albedo: a diffuse multiplier per pixel" in words for words in data["held"])
    # the map: 16-bit linear, in the images' layout, ~1 on this uniform sphere
    stored = cv2.imread(str(out / capture_dir.name / data["albedo"]["file"]), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint16 and stored.shape == (SIZE, SIZE, 3)
    fitted = np.all(stored > 0, axis=-1)
    assert fitted.sum() == data["albedo"]["pixels"] > 0
    multiplier = stored[fitted].astype(np.float64) / 65535.0 / data["albedo"]["scale"]
    assert abs(np.median(multiplier) - 1.0) < 0.02

def test_inadequate_per_image_fit_exits_1(capture_dir, tmp_path, capsys):
    # the same photos with a noise model 10x too optimistic: the fit converges, the chi-square refutes it
    folder = tmp_path / "tight"
    shutil.copytree(capture_dir, folder)
    scene = json.loads((folder / "scene.json").read_text())
    scene["sensor"]["noise"]["read_sigma"] = SIGMA / 10
    (folder / "scene.json").write_text(json.dumps(scene))
    assert cli.main(["fit", str(folder), "--out", str(tmp_path / "out"), "--robust", "none",
                     "--no-plots"]) == 1
    data = json.loads((tmp_path / "out" / "tight" / "result.json").read_text())
    assert data["status"].startswith("inadequate: reduced chi-square") and not data["success"]
    assert "did not converge" in capsys.readouterr().err


@pytest.mark.parametrize("edit, expected", [
    (lambda s: s["rig"].update(per_image="yes"), r"rig\.per_image: expected true or false"),
    (lambda s: s["rig"].update(ambient=True), r"rig\.per_image: one light per image .* rig\.ambient false"),
    (lambda s: s["rig"]["lights"].append({"kind": "directional"}),
     r"rig\.per_image: .*got lights \[directional, directional\]"),
])
def test_bad_per_image_field_is_a_clear_input_error(capture_dir, tmp_path, capsys, edit, expected):
    folder = tmp_path / "bad"
    shutil.copytree(capture_dir, folder)
    scene = json.loads((folder / "scene.json").read_text())
    edit(scene)
    (folder / "scene.json").write_text(json.dumps(scene))
    assert cli.main(["fit", str(folder), "--out", str(tmp_path / "out"), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "scene.json" in err and "Traceback" not in err
    assert re.search(expected, err), err
