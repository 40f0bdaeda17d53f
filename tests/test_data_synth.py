"""data_synth: scenes, rigs, noise statistics, reproducibility, the suite and the data-synth command."""

from __future__ import annotations

import math

import numpy as np
import pytest

import data_synth as ds
import lightfit as lf
from data_synth.cli import main
from lightfit.capture import read_capture, read_truth

SMALL = 40  # pixels: every scene test renders at this size


def _angle_degrees(a, b) -> float:
    return float(lf.angle_between_deg(a, b))


def _light_direction(light) -> np.ndarray:
    """From the object (origin) toward the light."""
    return np.asarray(light.direction if light.kind == "directional"
                      else light.position if light.kind == "point" else light.center)


# ------------------------------------------------------------------------------------------------ scenes


@pytest.fixture(scope="module")
def geometries():
    return {name: ds.make_scene(name) for name in ds.SCENES}


@pytest.mark.parametrize("name", list(ds.SCENES))
def test_scene_is_visible_from_each_camera(geometries, name):
    geometry = geometries[name]
    mesh = ds.stored_mesh(geometry)
    cameras = ds.single_view(geometry.radius, width=SMALL) + ds.ring(geometry.radius, 4, width=SMALL)
    for index, camera in enumerate(cameras):
        gbuffer = lf.rasterize(mesh, camera)
        mask = np.asarray(gbuffer.mask)
        assert 0.1 < mask.mean() < 0.9, f"{name} camera {index}: covers {mask.mean():.2f} of the image"
        assert not mask[0].any() and not mask[-1].any(), f"{name} camera {index}: touches the border"
        parts = set(np.unique(geometry.part_of_face(np.asarray(gbuffer.triangle_id)[mask])))
        assert parts == set(range(len(geometry.part_faces))), f"{name} camera {index}: sees parts {parts}"


def test_scene_properties(geometries):
    assert len(geometries["sphere"].mesh.vertices) >= 2562  # icosphere subdivision >= 4
    assert not geometries["blob"].mesh.is_convex and geometries["blob"].mesh.volume > 0
    assert geometries["two_objects"].part_faces[0] > 0 and len(geometries["two_objects"].part_faces) == 2
    for name, geometry in geometries.items():
        assert 0.8 <= geometry.radius <= 1.2, name
        assert geometry.mesh.volume > 0, f"{name}: faces wound inward"
    textured = geometries["textured_sphere"]
    assert textured.texture is not None and textured.mesh.visual.uv.shape == (len(textured.mesh.vertices), 2)
    mesh = ds.stored_mesh(textured)
    assert mesh.albedo_source == "texture"
    gbuffer = lf.rasterize(mesh, ds.single_view(1.0, width=SMALL)[0])
    albedo = np.asarray(gbuffer.surface.albedo)[np.asarray(gbuffer.mask)]
    assert albedo.min() < 0.2 and albedo.max() > 0.8, "the checker texture shows"


# --------------------------------------------------------------------------------------------- light rigs


def test_random_rigs_light_the_camera_side():
    toward = ds.view_direction(ds.single_view(1.0)[0])
    kinds_seen, counts, shininess = set(), set(), []
    for seed in range(60):
        rng = np.random.default_rng(seed)
        rig = ds.random_rig(rng, toward=toward)
        counts.add(len(rig.lights))
        for light in rig.lights:
            kinds_seen.add(light.kind)
            assert _angle_degrees(_light_direction(light), toward) <= 70.0 + 1e-6
            intensity = np.asarray(light.intensity)
            assert np.all(intensity > 0) and intensity.min() / intensity.max() > 0.85, "near-white, mild tint"
        assert np.all(np.asarray(rig.ambient.intensity) > 0)
        shininess.append(float(ds.random_material(rng).shininess))
    assert counts == {1, 2, 3, 4}
    assert kinds_seen == {"directional", "point", "area"}
    assert 1.0 <= min(shininess) and max(shininess) <= 1000.0
    assert min(shininess) < 10 and max(shininess) > 100, "log-uniform over [1, 1000]"


def test_random_rig_is_seeded():
    toward = (0.0, 0.0, 1.0)
    a = ds.random_rig(np.random.default_rng(5), toward=toward)
    b = ds.random_rig(np.random.default_rng(5), toward=toward)
    assert a.kinds == b.kinds
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def _leaves(tree):
    import jax

    return [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(tree)]


def test_point_and_area_lights_match_directional_brightness():
    """`place_light` compensates fall-off: each kind gives about the same irradiance at the object center."""
    mesh = ds.stored_mesh(ds.make_scene("sphere"))
    camera = ds.single_view(1.0, width=SMALL)[0]
    toward = ds.view_direction(camera)
    material = lf.Material(ka=0.0, kd=1.0)
    peaks = {}
    for kind in ("directional", "point", "area"):
        rig = lf.LightRig([ds.place_light(kind, toward, np.ones(3), radius=1.0, distance_radii=6.0)])
        image, _ = ds.render_clean(mesh, [camera], rig, material)
        peaks[kind] = float(image[0].max())
    assert peaks["point"] == pytest.approx(peaks["directional"], rel=0.5)
    assert peaks["area"] == pytest.approx(peaks["directional"], rel=0.5)


# -------------------------------------------------------------------------------------------------- noise

NOISE_CASES = [
    # (noise model, linear levels): shot + read in linear 16-bit; shot + read through sRGB 8-bit; read noise
    # about one code step in linear 8-bit, where the quantization term (step^2 / 12) is ~8% of the variance.
    (lf.NoiseModel(gain=2e-3, read_sigma=0.01, bit_depth=16, srgb=False), (0.1, 0.4, 0.8)),
    (lf.NoiseModel(gain=1e-3, read_sigma=0.01, bit_depth=8, srgb=True), (0.1, 0.4, 0.8)),
    (lf.NoiseModel(gain=0.0, read_sigma=0.004, bit_depth=8, srgb=False), (0.3, 0.6)),
]


@pytest.mark.parametrize("noise, levels", NOISE_CASES, ids=["linear16", "srgb8", "linear8-quantization"])
def test_noise_statistics_match_the_variance_model(noise, levels):
    """Mean and variance of 200k samples of a flat patch match ``NoiseModel.linear_variance`` (shot + read +
    quantization). With n = 200k the sample variance has a relative standard error of sqrt(2 / n) = 0.3%; the
    3% tolerance leaves room for the delta-method approximations of the model (sRGB slope, Sheppard)."""
    n = 200_000
    rng = np.random.default_rng(0)
    for level in levels:
        stored = ds.apply_noise(np.full((n, 1, 3), level), noise, rng)
        assert stored.dtype == (np.uint8 if noise.bit_depth == 8 else np.uint16)
        linear = ds.decode(stored, noise)
        predicted = float(noise.linear_variance(np.float32(level)))
        assert linear.mean() == pytest.approx(level, abs=4 * math.sqrt(predicted / linear.size) + 1e-4)
        assert linear.var() == pytest.approx(predicted, rel=0.03), f"level {level}"
    if noise.read_sigma == 0.004:  # the quantization term is needed to match
        without = noise.read_sigma ** 2
        assert linear.var() > 1.05 * without


def test_noise_order_clips_after_read_noise_and_float_files_are_unquantized():
    rng = np.random.default_rng(1)
    noise = lf.NoiseModel(gain=0.0, read_sigma=0.02, bit_depth=32, srgb=False)
    out = ds.apply_noise(np.full((1000, 1, 3), 1.0), noise, rng)  # full-well pixels
    assert out.dtype == np.float32 and out.max() == 1.0 and out.min() >= 0.0
    assert 0.4 < np.mean(out == 1.0) < 0.6, "read noise after the full well: about half stay clipped"
    assert len(np.unique(out)) > 400, "no quantization in float files"
    zero = ds.apply_noise(np.zeros((1000, 1, 3)), noise, rng)
    assert zero.min() == 0.0 and 0.4 < np.mean(zero == 0.0) < 0.6


def test_noise_level_ties_shot_gain_to_read_noise():
    noise = ds.noise_model(0.01, bit_depth=16, srgb=False)
    assert noise.read_sigma == 0.01 and noise.gain == pytest.approx(ds.SHOT_GAIN_FACTOR * 1e-4)
    # Shot noise equals read noise at 10% of full scale.
    assert noise.gain * 0.1 == pytest.approx(noise.read_sigma ** 2)
    with pytest.raises(ValueError, match="noise level"):
        ds.noise_model(-1.0)


def test_seed_reproduces_bit_identical_images(tmp_path):
    spec = ds.get_spec("realistic_torus").replace(size=SMALL)
    first, second = ds.build(spec), ds.build(spec)
    for a, b in zip(first.images, second.images, strict=True):
        assert a.dtype == np.uint8 and a.tobytes() == b.tobytes()
    other = ds.build(spec.replace(seed=spec.seed + 1))
    assert other.images[0].tobytes() != first.images[0].tobytes()
    # Changing only the noise level keeps the rig (independent streams).
    quieter = ds.build(spec.replace(noise=0.001))
    for a, b in zip(_leaves(quieter.rig), _leaves(first.rig), strict=True):
        np.testing.assert_array_equal(a, b)
    # Files are byte-identical too.
    one = ds.write_spec(spec, tmp_path / "one")
    two = ds.write_spec(spec, tmp_path / "two")
    for path in sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file()):
        assert (one / path).read_bytes() == (two / path).read_bytes(), path


# -------------------------------------------------------------------------------------------------- suite


def test_suite_names_and_tiers():
    specs = ds.suite()
    names = [spec.name for spec in specs]
    assert len(names) == len(set(names))
    assert {spec.tier for spec in specs} == set(ds.TIERS)
    easy = ds.get_spec("easy_sphere")
    assert (easy.scene, easy.size, easy.shininess, [p.kind for p in easy.lights]) == (
        "sphere", 128, 32.0, ["directional"])
    assert ds.get_spec("hard_lowres").size == 32
    assert ds.get_spec("hard_no_highlight").ks == 0.0
    assert [s.name for s in ds.select(tiers=["hard"])] == [s.name for s in specs if s.tier == "hard"]
    with pytest.raises(ValueError, match="unknown suite capture"):
        ds.get_spec("nope")


def test_realistic_specs_use_directional_and_point_on_torus_and_blob():
    for name in ("realistic_torus", "realistic_blob"):
        spec = ds.get_spec(name)
        assert [p.kind for p in spec.lights] == ["directional", "point"]
        assert spec.srgb and spec.bit_depth == 8 and spec.noise > 0
        noise = ds.noise_model(spec.noise)
        assert noise.gain > 0 and noise.read_sigma > 0


@pytest.mark.parametrize("name, check", [
    ("hard_grazing", "grazing"), ("hard_backlit", "backlit"), ("hard_saturated", "saturated"),
    ("hard_dark", "dark"), ("hard_close_pair", "close_pair"), ("hard_no_highlight", "no_highlight"),
])
def test_hard_cases_are_what_they_say(name, check):
    synth = ds.build(ds.get_spec(name).replace(size=64))
    toward = ds.view_direction(synth.cameras[0])
    lights = synth.rig.lights
    if check == "grazing":
        assert _angle_degrees(lights[0].direction, toward) == pytest.approx(87.0, abs=1e-3)
    elif check == "backlit":
        assert _angle_degrees(lights[0].direction, toward) > 90.0
    elif check == "saturated":
        assert synth.clipped_fraction == pytest.approx(0.3, abs=0.02)
        stored_top = np.any(synth.images[0] == 255, axis=2)[synth.coverage[0]].mean()
        assert 0.1 < stored_top < 0.3
    elif check == "dark":
        assert max(float(c.max()) for c in synth.clean) == pytest.approx(0.01, rel=1e-4)
        assert float(synth.sensor.exposure) == 0.25
    elif check == "close_pair":
        assert _angle_degrees(lights[0].direction, lights[1].direction) == pytest.approx(1.0, abs=1e-3)
    elif check == "no_highlight":
        assert np.all(np.asarray(synth.material.ks) == 0)
        assert "unidentifiable" in synth.truth().extra["expect"]


def test_written_spec_reads_back_and_rerenders(tmp_path):
    """The capture reader plus lightfit's forward model with the true rig reproduce the clean images (with the
    area-light grid the photos were rendered with, finer than the one the capture states for the fit)."""
    spec = ds.get_spec("realistic_two_objects").replace(size=SMALL)
    synth = ds.build(spec)
    folder = ds.write_spec(spec, tmp_path / spec.name)
    capture, truth = read_capture(folder), read_truth(folder)
    assert capture.rig_kinds == truth.rig.kinds == synth.rig.kinds == ("directional", "point", "area")
    assert capture.initial_rig is None and capture.ambient
    assert capture.noise == synth.noise and truth.noise == synth.noise and truth.seed == spec.seed
    assert truth.extra["spec"] == spec.name and truth.extra["tier"] == "realistic"
    assert len(capture.views) == 3 and all(view.mask is not None for view in capture.views)
    sensor = lf.Sensor(exposure=capture.sensor.exposure, srgb=False)
    grids = truth.extra["render_area_samples"]
    rendered = lf.LightRig([light if n is None else lf.AreaLight(light.center, light.normal, light.size,
                                                                 light.intensity, samples_per_side=n)
                            for light, n in zip(truth.rig.lights, grids, strict=True)], truth.rig.ambient)
    assert any(n is not None and n >= light.samples_per_side for light, n in zip(truth.rig.lights, grids,
                                                                                  strict=True))
    for view, clean, stored in zip(capture.views, synth.clean, synth.images, strict=True):
        np.testing.assert_array_equal(view.pixels, stored.astype(np.float32) / 255)
        image = lf.render(capture.scene(rendered), view.camera, sensor=sensor, effects=capture.effects())
        np.testing.assert_allclose(np.asarray(image), clean, atol=2e-5)


@pytest.mark.parametrize("name", ["realistic_capsule_blinn", "easy_sphere_linear",
                                  "realistic_textured_sphere"])
def test_special_formats_round_trip(tmp_path, name):
    spec = ds.get_spec(name).replace(size=SMALL)
    synth = ds.build(spec)
    capture = read_capture(ds.write_spec(spec, tmp_path / name))
    assert (capture.shading, capture.specular_model) == (spec.shading, spec.specular_model)
    assert capture.noise.bit_depth == spec.bit_depth and capture.sensor.srgb == spec.srgb
    scale = 1.0 if spec.bit_depth == 32 else 2 ** spec.bit_depth - 1
    expected = synth.images[0].astype(np.float32) / np.float32(scale)
    np.testing.assert_array_equal(capture.views[0].pixels, expected)
    assert capture.mesh.albedo_source == ("texture" if spec.scene == "textured_sphere" else "constant")
    if spec.cameras_format == "transforms":
        assert (capture.root / "transforms.json").is_file()


def test_photometric_stereo_shares_camera_and_material():
    spec = ds.CaptureSpec("ps", "sphere", size=SMALL, ks=0.2, shininess=16.0)
    sets = ds.photometric_stereo(spec, 4)
    assert len(sets) == 4 and all(s.rig.kinds == ("directional",) for s in sets)
    np.testing.assert_array_equal(sets[0].cameras[0].R, sets[3].cameras[0].R)
    directions = [np.asarray(s.rig.lights[0].direction) for s in sets]
    assert _angle_degrees(directions[0], directions[2]) == pytest.approx(70.0, abs=1e-3)
    assert all(np.array_equal(s.material.kd, sets[0].material.kd) for s in sets)


# ---------------------------------------------------------------------------------------------------- CLI


def test_cli_make_writes_a_capture(tmp_path, capsys):
    out = tmp_path / "torus"
    status = main(["make", "--scene", "torus", "--lights", "2", "--noise", "0.01", "--seed", "3",
                   "--out", str(out), "--size", str(SMALL), "--bit-depth", "16"])
    assert status == 0
    assert str(out) in capsys.readouterr().out
    capture = read_capture(out)
    assert len(capture.rig_kinds) == 2 and capture.noise.bit_depth == 16
    assert capture.noise.read_sigma == 0.01 and capture.noise.gain == pytest.approx(1e-3)
    assert main(["make", "--scene", "sphere", "--kinds", "point", "--linear", "--out", str(tmp_path / "lin"),
                 "--size", str(SMALL), "--views", "2", "--photometric-stereo", "2"]) == 0
    for k in range(2):
        ps = read_capture(tmp_path / "lin" / f"light_{k:02d}")
        assert ps.noise.bit_depth == 32 and not ps.sensor.srgb and ps.rig_kinds == ("directional",)


@pytest.mark.parametrize("argv, message", [
    ([], "expected a command"),
    (["make", "--scene", "teapot", "--out", "x"], "invalid choice: 'teapot'"),
    (["make", "--scene", "sphere"], "the following arguments are required: --out"),
    (["make", "--scene", "sphere", "--out", "x", "--lights", "0"], "expected a positive integer"),
    (["make", "--scene", "sphere", "--out", "x", "--lights", "5"], "--lights must be 1 to 4"),
    (["make", "--scene", "sphere", "--out", "x", "--noise", "-1"], "expected a finite number >= 0"),
    (["make", "--scene", "sphere", "--out", "x", "--bit-depth", "32"], "needs --linear"),
    (["make", "--scene", "sphere", "--out", "x", "--kinds", "spot"], "unknown light kind 'spot'"),
    (["make", "--scene", "sphere", "--out", "x", "--lights", "1", "--kinds", "point,area"],
     "--kinds lists 2"),
    (["suite"], "--out is required"),
    (["suite", "--list", "--only", "nope"], "unknown suite capture 'nope'"),
])
def test_cli_bad_arguments_exit_2_with_one_line(capsys, argv, message):
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert message in captured.err
    assert captured.err.count("\n") == 1 and "Traceback" not in captured.err


def test_cli_refuses_to_overwrite(tmp_path, capsys):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "file.txt").write_text("x")
    assert main(["make", "--scene", "sphere", "--out", str(tmp_path / "taken"), "--size", str(SMALL)]) == 2
    assert "not empty" in capsys.readouterr().err


def test_cli_suite_list(capsys):
    assert main(["suite", "--list", "--tier", "hard"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(ds.select(tiers=["hard"])) and all(line.startswith("hard_") for line in lines)


def test_cli_ctrl_c_is_one_line_exit_130_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    """Ctrl-C while a capture is written: exit 130, one line, no traceback, no partial folder (like
    lightfit)."""
    from lightfit.capture import writer

    def interrupted(root, **kwargs):
        (root / "scene.json").write_text("{")
        raise KeyboardInterrupt

    monkeypatch.setattr(writer, "_write_capture_files", interrupted)
    assert main(["make", "--scene", "sphere", "--out", str(tmp_path / "c"), "--size", str(SMALL)]) == 130
    err = capsys.readouterr().err
    assert err == "data-synth: error: interrupted (no partial capture folder was left behind)\n"
    assert list(tmp_path.iterdir()) == []


def test_cli_help_documents_random_kinds(capsys):
    with pytest.raises(SystemExit):
        main(["make", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "without --kinds each light's kind is drawn at random" in text
