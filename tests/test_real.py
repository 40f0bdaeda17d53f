"""Real-photo paths: orthographic cameras, normal-map captures, the DiLiGenT import, per-image lights with a
shared material (photometric stereo), the robust loss's chi-square and covariance, the silhouette band."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.io

import lightfit as lf
from lightfit.capture import CaptureError, NormalMap, read_capture, read_truth, write_capture
from lightfit.capture.diligent import DILIGENT_TO_OPENCV, import_diligent, per_image_truth
from lightfit.engine import assess_solution
from lightfit.fitting import prepare
from lightfit.photometric import PerImageOptions, fit_per_image_lights
from lightfit.problem import Observation, build_problem, model_values, whiten
from lightfit.raster import gbuffer_from_normal_map, silhouette_band

SIZE = 40


def ortho_camera(size=SIZE, direction=(0.0, 0.0, 1.0), scale=None):
    return lf.Camera.orthographic_look_at(direction, scale=scale or 0.45 * size, width=size, height=size)


def sphere_normal_map(camera: lf.Camera):
    """Analytic unit-sphere normals (world) and mask on an orthographic camera's grid."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(float)
    K = np.asarray(camera.K)
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    inside = x * x + y * y < 1.0
    nz = -np.sqrt(np.clip(1.0 - x * x - y * y, 0.0, 1.0))  # toward the camera: camera -z
    normals = np.stack([x, y, nz], axis=-1) @ np.asarray(camera.R)  # camera -> world
    return np.where(inside[..., None], normals, 0.0), inside


def test_orthographic_sphere_matches_the_analytic_silhouette_and_normals(icosphere):
    camera = ortho_camera(64, direction=(0.3, 0.2, 1.0), scale=25.0)
    gbuffer = lf.rasterize(icosphere(subdivisions=4), camera)
    normals, inside = sphere_normal_map(camera)
    mask = np.asarray(gbuffer.mask)
    v, u = np.mgrid[0:64, 0:64]
    radius = np.hypot(u - 31.5, v - 31.5) / 25.0
    disagree = mask != inside
    assert not np.any(disagree & (np.abs(radius - 1.0) > 0.02))  # only facets' chords at the rim differ
    inner = mask & inside & (radius < 0.9)
    cosine = np.sum(np.asarray(gbuffer.surface.normal)[inner] * normals[inner], axis=-1)
    assert np.degrees(np.arccos(np.clip(cosine, -1, 1))).max() < 1.0
    view = np.asarray(gbuffer.surface.view_dir)[mask]
    assert np.allclose(view, np.asarray(camera.view_direction), atol=1e-6)  # constant, toward the camera
    depth = np.asarray(gbuffer.depth)[inner]
    assert depth.min() > 9.0 - 1e-3 and depth.max() < 10.0  # distance 10 to the center, radius 1
    u_, _ = camera.project(jnp.zeros(3))
    assert np.allclose(np.asarray(u_), [31.5, 31.5])


def test_orthographic_camera_in_the_capture_format(tmp_path, icosphere):
    import trimesh

    camera = ortho_camera()
    mesh = trimesh.creation.icosphere(3)
    photo = np.full((SIZE, SIZE, 3), 0.5)
    write_capture(tmp_path / "c", mesh=mesh, material=lf.Material(), cameras=[camera], images=[photo],
                  rig_kinds=["directional"], sensor=lf.Sensor(srgb=False),
                  noise=lf.NoiseModel(bit_depth=16, srgb=False))
    capture = read_capture(tmp_path / "c")
    assert capture.views[0].camera.model == "orthographic" and capture.views[0].camera.same_as(camera, 1e-6)
    scene = json.loads((tmp_path / "c" / "scene.json").read_text())
    scene["images"][0]["camera"]["model"] = "fisheye"
    (tmp_path / "c" / "scene.json").write_text(json.dumps(scene))
    with pytest.raises(CaptureError, match=r"images\[0\]\.camera\.model.*'orthographic'"):
        read_capture(tmp_path / "c")


def render_normal_map(camera, normals, mask, lights, material, effects):
    gbuffer = gbuffer_from_normal_map(camera, normals, mask)
    return [np.asarray(lf.shade_light(gbuffer, light, material, effects)) for light in lights], gbuffer


def write_normal_map_capture(root: Path, camera, normals, mask, images, **kwargs):
    return write_capture(root, mesh=None, normal_map=NormalMap(camera, normals, mask), material=lf.Material(),
                         cameras=[camera] * len(images), images=images, rig_kinds=["directional"],
                         ambient=False, sensor=lf.Sensor(srgb=False),
                         noise=lf.NoiseModel(bit_depth=16, srgb=False), **kwargs)


def test_normal_map_capture_round_trip_and_validation(tmp_path):
    camera = ortho_camera()
    normals, mask = sphere_normal_map(camera)
    effects = lf.Effects(light_kinds=("directional",), ambient=False)
    (image,), _ = render_normal_map(camera, normals, mask, [lf.DirectionalLight((0.2, -0.3, -1.0), 0.8)],
                                    lf.Material(kd=1.0), effects)
    root = write_normal_map_capture(tmp_path / "nm", camera, normals, mask, [np.clip(image, 0, 1)])
    capture = read_capture(root)
    assert capture.mesh is None and capture.normal_map is not None
    gbuffer = capture.gbuffer(0)
    assert np.array_equal(np.asarray(gbuffer.mask), mask)
    assert np.allclose(np.asarray(gbuffer.surface.normal)[mask], normals[mask], atol=1e-6)

    def broken(edit, match):
        scene = json.loads((root / "scene.json").read_text())
        edit(scene)
        (root / "scene.json").write_text(json.dumps(scene))
        try:
            with pytest.raises(CaptureError, match=match):
                read_capture(root)
        finally:
            (root / "scene.json").write_text(original)

    original = (root / "scene.json").read_text()
    broken(lambda s: s.update(mesh="mesh.ply"), "either mesh .* or normal_map .*not both")
    broken(lambda s: s.pop("normal_map"), "mesh: required field is missing")
    broken(lambda s: s["normal_map"].update(normals="geometry/missing.npy"),
           r"missing\.npy.*normal_map\.normals.*file not found")
    broken(lambda s: s["normal_map"].update(colour="x"), r"normal_map\.colour: unknown field")
    np.save(root / "geometry" / "twice.npy", 2.0 * normals.astype(np.float32))
    broken(lambda s: s["normal_map"].update(normals="geometry/twice.npy"), "expected unit normals")
    np.save(root / "geometry" / "small.npy", normals[:10].astype(np.float32))
    broken(lambda s: s["normal_map"].update(normals="geometry/small.npy"), r"shape \(40, 40, 3\)")
    pinhole = lf.Camera.look_at((0, 0, 3), width=SIZE, height=SIZE)
    broken(lambda s: s["images"][0].update(camera=lf.capture.camera_to_json(pinhole)),
           "pinhole camera needs a depth or position map")


def test_silhouette_band():
    mask = np.zeros((7, 9), bool)
    mask[1:6, 0:5] = True
    band = silhouette_band(mask, 1)
    assert band[1, 2] and band[3, 4] and not band[3, 2] and not band[3, 0]  # the image border is no edge
    assert not silhouette_band(mask, 0).any()
    assert np.array_equal(silhouette_band(mask, 2) & mask, silhouette_band(mask, 2))


def write_fake_diligent(folder: Path, lights_dil, intensities, normals_dil, mask, images_rgb):
    folder.mkdir()
    names = [f"{i + 1:03d}.png" for i in range(len(images_rgb))]
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    np.savetxt(folder / "light_directions.txt", lights_dil, fmt="%.6f")
    np.savetxt(folder / "light_intensities.txt", intensities, fmt="%.6f")
    cv2.imwrite(str(folder / "mask.png"), mask.astype(np.uint8) * 255)
    scipy.io.savemat(folder / "Normal_gt.mat", {"Normal_gt": normals_dil})
    for name, image in zip(names, images_rgb, strict=True):
        cv2.imwrite(str(folder / name), np.ascontiguousarray(image[..., ::-1]))


def test_diligent_import_round_trip(tmp_path):
    camera = ortho_camera(direction=(0.0, 0.0, -1.0))  # any camera: only the grid matters here
    normals_cv, mask = sphere_normal_map(lf.Camera(K=camera.K, R=np.eye(3), t=np.zeros(3), width=SIZE,
                                                   height=SIZE, model="orthographic"))
    normals_dil = normals_cv @ DILIGENT_TO_OPENCV.T  # the same matrix both ways
    lights_dil = np.array([[0.1, 0.2, 0.97], [-0.3, 0.1, 0.95]])
    lights_dil /= np.linalg.norm(lights_dil, axis=1, keepdims=True)
    intensities = np.array([[1.0, 1.2, 1.5], [0.9, 1.0, 1.1]])
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 60000, (SIZE, SIZE, 3), dtype=np.uint16) for _ in range(2)]
    images[0][..., 0] = 1000  # a red plane: catches a BGR swap
    write_fake_diligent(tmp_path / "obj", lights_dil, intensities, normals_dil, mask, images)
    root = import_diligent(tmp_path / "obj", tmp_path / "capture")
    capture = read_capture(root)
    assert capture.per_image_lights and capture.rig_kinds == ("directional",)
    assert capture.normal_map is not None
    assert np.allclose(capture.normal_map.normals[mask], normals_cv[mask], atol=1e-6)
    assert capture.normal_map.camera.orthographic
    assert np.allclose(capture.views[0].pixels[..., 0], 1000 / 65535, atol=1e-7)
    assert np.allclose(capture.views[1].pixels, images[1] / 65535, atol=1e-7)
    truth = per_image_truth(read_truth(root / "truth.json"))
    converted = np.array([np.asarray(light.direction) for light in truth])
    assert np.allclose(converted, lights_dil * [1, -1, -1], atol=1e-6)
    assert np.allclose([np.asarray(light.intensity) for light in truth], intensities, atol=1e-6)
    # lit side agrees in both frames: n . l is frame independent
    assert np.allclose(normals_cv[mask] @ converted[0], normals_dil[mask] @ lights_dil[0], atol=1e-6)
    with pytest.raises(CaptureError, match="light_directions.txt: expected 2 rows"):
        np.savetxt(tmp_path / "obj" / "light_directions.txt", lights_dil[:1])
        import_diligent(tmp_path / "obj", tmp_path / "again")


def test_per_image_lights_with_shared_material_recovered_within_standard_errors():
    camera = ortho_camera(48)
    normals, mask = sphere_normal_map(camera)
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(6, 3)) * [0.4, 0.4, 0.3] + [0, 0, 1.0]  # the camera side (view +z)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    intensities = rng.uniform(0.5, 1.0, (6, 3))
    truth_material = lf.Material(ka=0.0, kd=0.7, ks=0.25, shininess=30.0)
    effects = lf.Effects(light_kinds=("directional",), ambient=False, specular=True, specular_model="blinn")
    lights = [lf.DirectionalLight(d, e) for d, e in zip(directions, intensities, strict=True)]
    images, full = render_normal_map(camera, normals, mask, lights, truth_material, effects)
    gbuffer, index = full.compact()
    sigma = 0.004
    clean = np.stack([image.reshape(-1, 3)[index] for image in images])
    observed = clean + rng.normal(0.0, sigma, clean.shape)
    weights = np.full_like(observed, 1.0 / sigma)
    start = lf.Material(ka=0.0, kd=0.7, ks=0.1, shininess=10.0)  # kd: the gauge, held at its true value
    result = fit_per_image_lights(gbuffer, observed, weights, start, effects,
                                  options=PerImageOptions(robust=None), noise_known=True)
    assert result.converged, (result.steps, result.shininess, result.ks_scale, result.chi2, result.ndata)
    error = np.degrees(np.arccos(np.clip(np.sum(result.directions * directions, axis=1), -1, 1)))
    assert np.all(error < 4.0 * result.direction_std_deg), (error, result.direction_std_deg)
    assert np.all(np.abs(result.intensities - intensities) < 4.0 * result.intensity_std)
    assert abs(result.shininess - 30.0) < 4.0 * result.shininess_std
    assert abs(result.ks_scale - 2.5) < 4.0 * result.ks_scale_std
    reduced = result.chi2 / (result.ndata - result.covariance.shape[0])
    assert 0.9 < reduced < 1.1
    # The robust (Huber) path on the same data: same answer within the errors, honest chi2.
    robust = fit_per_image_lights(gbuffer, observed, weights, start, effects, noise_known=True)
    assert np.all(np.degrees(np.arccos(np.clip(np.sum(robust.directions * directions, 1), -1, 1)))
                  < 5.0 * result.direction_std_deg)
    assert 0.9 < robust.chi2 / (robust.ndata - robust.covariance.shape[0]) < 1.1



def test_per_pixel_albedo_recovers_the_lights_of_a_textured_object():
    """A normal-map sphere with a painted diffuse albedo (+-30%, different per channel) that the G-buffer
    does not know, under 16 lights with a Blinn-Phong lobe, known noise: ``albedo="per_pixel"`` recovers
    every direction within 4 standard errors, the intensities to 1% after one scale per channel, the albedo
    map to 2% (its gauge: one geometric mean over the channels, whose ratios the white lobe fixes), and a
    reduced chi-square near 1 with the albedo's parameters counted; the uniform model cannot explain the
    texture (reduced chi-square > 3)."""
    camera = ortho_camera(48)
    normals, mask = sphere_normal_map(camera)
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(16, 3)) * [0.45, 0.45, 0.3] + [0, 0, 1.0]
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    intensities = rng.uniform(0.5, 1.0, (16, 3))
    v, u = np.mgrid[0:48, 0:48] / 48.0
    paint = 1.0 + 0.3 * np.stack([np.sin(7 * u) * np.cos(5 * v), np.cos(6 * u + 1), np.sin(4 * v + 2 * u)],
                                 axis=-1)
    effects = lf.Effects(light_kinds=("directional",), ambient=False, specular=True, specular_model="blinn")
    truth_material = lf.Material(ka=0.0, kd=0.6, ks=0.2, shininess=40.0)
    lights = [lf.DirectionalLight(d, e) for d, e in zip(directions, intensities, strict=True)]
    diffuse, full = render_normal_map(camera, normals, mask, lights, lf.Material(ka=0.0, kd=0.6, ks=0.0),
                                      effects)
    total, _ = render_normal_map(camera, normals, mask, lights, truth_material, effects)
    images = [d * paint + (t - d) for d, t in zip(diffuse, total, strict=True)]
    gbuffer, index = full.compact()
    sigma = 0.003
    clean = np.stack([image.reshape(-1, 3)[index] for image in images])
    observed = clean + rng.normal(0.0, sigma, clean.shape)
    weights = np.full_like(observed, 1.0 / sigma)
    start = lf.Material(ka=0.0, kd=0.6, ks=0.1, shininess=10.0)
    results = {albedo: fit_per_image_lights(gbuffer, observed, weights, start, effects, noise_known=True,
                                            options=PerImageOptions(robust=None, albedo=albedo))
               for albedo in ("uniform", "per_pixel")}
    fitted = results["per_pixel"]
    assert fitted.converged
    error = np.degrees(np.arccos(np.clip(np.sum(fitted.directions * directions, axis=1), -1, 1)))
    assert np.all(error < 4.0 * fitted.direction_std_deg), (error, fitted.direction_std_deg)
    scale = np.sum(fitted.intensities * intensities, 0) / np.sum(fitted.intensities ** 2, 0)
    assert np.max(np.abs(scale * fitted.intensities / intensities - 1.0)) < 0.01
    true_map = paint.reshape(-1, 3)[index]
    true_map = true_map / np.exp(np.mean(np.log(true_map)))  # one gauge: the white lobe fixes the colors
    assert fitted.albedo.shape == true_map.shape
    assert np.nanmedian(np.abs(fitted.albedo / true_map - 1.0)) < 0.02
    assert np.count_nonzero(np.isfinite(fitted.albedo[:, 0])) * 3 == fitted.albedo_parameters
    dof = fitted.ndata - fitted.covariance.shape[0] - fitted.albedo_parameters
    assert 0.85 < fitted.chi2 / dof < 1.1, fitted.chi2 / dof
    uniform = results["uniform"]
    assert uniform.albedo is None
    assert uniform.chi2 / (uniform.ndata - uniform.covariance.shape[0]) > 3.0
    assert any("albedo: a diffuse multiplier per pixel" in words for words in fitted.held)

def test_robust_chi2_is_plain_and_covariance_is_a_sandwich(icosphere):
    mesh = icosphere(subdivisions=3)
    camera = lf.Camera.look_at((0, 0, 3), width=48, height=48, fov_y_degrees=45)
    material = lf.Material(ka=1.0, kd=0.7, ks=0.0)
    rig = lf.LightRig([lf.DirectionalLight((0.3, 0.4, 0.87), 0.9)], lf.AmbientLight(0.05))
    clean = np.asarray(lf.render(lf.Scene(mesh, material, rig=rig), camera))
    sigma = 0.01
    photo = clean + np.random.default_rng(0).normal(0, sigma, clean.shape)
    photo[20:24, 20:24] += 0.3  # outliers
    noise = lf.NoiseModel(gain=0.0, read_sigma=sigma, bit_depth=32, srgb=False)
    effects, free, _ = prepare(mesh, material, kinds=("directional",))
    problem, _ = build_problem(mesh, material, [Observation(camera, np.clip(photo, 0, 1))], effects,
                               lf.Sensor(), noise)
    huber = lf.FitOptions(robust="huber")
    numbers = assess_solution(problem, free, rig, material, huber)
    plain = whiten(problem, model_values(problem, rig, material), None, 0.0)
    assert float(numbers["chi2"]) == pytest.approx(float(jnp.sum(plain ** 2)), rel=1e-5)
    classic = assess_solution(problem, free, rig, material, lf.FitOptions())
    assert float(numbers["chi2"]) == pytest.approx(float(classic["chi2"]), rel=1e-5)
    # Away from the outliers the sandwich is close to the classic (J^T J)^-1 of known noise.
    clean_problem, _ = build_problem(mesh, material, [Observation(camera, np.clip(
        clean + np.random.default_rng(1).normal(0, sigma, clean.shape), 0, 1))], effects, lf.Sensor(), noise)
    sandwich = np.diagonal(np.asarray(assess_solution(clean_problem, free, rig, material,
                                                      huber)["covariance"]))
    reference = np.diagonal(np.asarray(assess_solution(clean_problem, free, rig, material,
                                                       lf.FitOptions())["covariance"]))
    assert np.all(np.abs(sandwich / reference - 1.0) < 0.25), sandwich / reference


DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "diligent_ball"


@pytest.mark.skipif(not (DATA / "filenames.txt").is_file(), reason="shared DiLiGenT ball data not present "
                    f"({DATA})")
def test_diligent_ball_imports(tmp_path):
    root = import_diligent(DATA, tmp_path / "ball")
    capture = read_capture(root)
    assert len(capture.views) == 32 and capture.normal_map.mask.sum() > 10000
    truth = per_image_truth(read_truth(root / "truth.json"))
    lit = capture.normal_map.normals[capture.normal_map.mask] @ np.asarray(truth[0].direction)
    bright = capture.linear_pixels(0)[capture.normal_map.mask].mean(axis=1)
    assert np.corrcoef(np.maximum(lit, 0), bright)[0, 1] > 0.9  # frames agree: shading follows n . l


def test_default_edge_band_removes_the_bias_of_mixed_silhouette_pixels(icosphere):
    """A pixel-filtered photo (4 x 4 supersampled, box filter): the silhouette pixels mix object and black
    background. Measured: with them 1.97 deg off and reduced chi-square 9.1; with the default 1-px band out
    0.10 deg and 1.03 (measured at 64 px, 0.5% noise; this test runs at 40 px, in the smallest pixel bucket
    with and without the band, so both fits share one compiled program)."""
    mesh = icosphere(subdivisions=4)
    size, ss = 40, 4
    material = lf.Material(ka=1.0, kd=0.7, ks=0.0)
    true = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
    rig = lf.LightRig([lf.DirectionalLight(true, 0.9)], lf.AmbientLight(0.05))
    camera = lf.Camera.look_at((0, 0, 3.0), width=size, height=size, fov_y_degrees=45)
    fine = lf.Camera.look_at((0, 0, 3.0), width=size * ss, height=size * ss, fov_y_degrees=45)
    filtered = np.asarray(lf.render(lf.Scene(mesh, material, rig=rig), fine)).reshape(
        size, ss, size, ss, 3).mean(axis=(1, 3))  # pixel (u, v) = the mean over its ss x ss sub-pixels
    sigma = 0.005
    photo = np.clip(filtered + np.random.default_rng(0).normal(0, sigma, filtered.shape), 0, 1)
    noise = lf.NoiseModel(gain=0.0, read_sigma=sigma, bit_depth=32, srgb=False)
    errors = {}
    for band in (0, 1):
        result = lf.fit_observations(mesh, material, [Observation(camera, photo.astype(np.float32))],
                                     kinds=("directional",), noise=noise,
                                     options=lf.FitOptions(edge_band=band))
        direction = np.asarray(result.rig.lights[0].direction)
        errors[band] = np.degrees(np.arccos(np.clip(direction @ true / np.linalg.norm(direction), -1, 1)))
        if band == 1:
            assert result.reduced_chi2 < 1.2
    assert errors[1] < 0.3 and errors[0] > 4 * errors[1], errors


def test_normal_map_capture_fits_through_the_engine(tmp_path):
    # the structure and pixel bucket of the test above (directional + ambient, at most 1024 pixels): no new
    # compilation of the engine's program
    camera = ortho_camera(40, scale=17.5)
    normals, mask = sphere_normal_map(camera)
    true = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    effects = lf.Effects(light_kinds=("directional",), ambient=True)
    gbuffer = gbuffer_from_normal_map(camera, normals, mask)
    image = np.asarray(lf.shade(gbuffer, lf.LightRig([lf.DirectionalLight(true, 0.8)], lf.AmbientLight(0.05)),
                                lf.Material(ka=1.0, kd=0.9), effects))
    sigma = 0.004
    photo = np.clip(image + np.random.default_rng(1).normal(0, sigma, image.shape), 0, 1)
    root = write_capture(tmp_path / "nm", mesh=None, normal_map=NormalMap(camera, normals, mask),
                         material=lf.Material(ka=1.0, kd=0.9), cameras=[camera], images=[photo],
                         rig_kinds=["directional"], ambient=True, sensor=lf.Sensor(srgb=False),
                         noise=lf.NoiseModel(read_sigma=sigma, bit_depth=16, srgb=False))
    result = lf.fit(read_capture(root))
    direction = np.asarray(result.rig.lights[0].direction)
    error = np.degrees(np.arccos(np.clip(direction @ true, -1, 1)))
    assert result.success and error < 0.1 and 0.8 < result.reduced_chi2 < 1.2
