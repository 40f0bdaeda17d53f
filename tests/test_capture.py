"""The capture folder: write/read round trips, transforms.json cameras, every bad input's error message."""

from __future__ import annotations

import json
import math
import os
import shutil
import stat
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

import lightfit as lf
from lightfit import capture as cap
from lightfit.capture import CaptureError, read_capture, write_capture

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sphere_1light"
WIDTH, HEIGHT = 48, 40


# ----------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def sphere_trimesh():
    return trimesh.creation.icosphere(subdivisions=3)


@pytest.fixture(scope="module")
def truth_rig():
    return lf.LightRig([lf.DirectionalLight((0.3, 0.5, 1.0), (1.0, 0.9, 0.8)),
                        lf.PointLight((2.0, 1.0, 3.0), 9.0, attenuation=(0.0, 0.1, 1.0)),
                        lf.AreaLight((-2.0, 1.0, 2.5), (2.0, -1.0, -2.5), (0.5, 0.4), 3.0,
                                     samples_per_side=3)],
                       lf.AmbientLight((0.05, 0.04, 0.03)))


@pytest.fixture(scope="module")
def material():
    return lf.Material(ka=(0.7, 0.6, 0.5), kd=(0.7, 0.6, 0.5), ks=0.25, shininess=24.0)


@pytest.fixture(scope="module")
def cameras():
    first = lf.Camera.look_at((0.4, 0.6, 3.5), width=WIDTH, height=HEIGHT)
    second = lf.Camera.look_at((-2.5, 0.8, 2.5), width=WIDTH, height=HEIGHT, fov_y_degrees=45.0)
    return [first, second]


@pytest.fixture(scope="module")
def rendered(sphere_trimesh, truth_rig, material, cameras):
    """Linear clean images of the sphere from both cameras (clipped at 1: some pixels saturate)."""
    scene = lf.Scene(lf.Mesh.from_trimesh(sphere_trimesh), material, rig=truth_rig)
    return [np.asarray(lf.render(scene, camera, sensor=lf.Sensor(exposure=1.6))) for camera in cameras]


@pytest.fixture(scope="module")
def base_capture(tmp_path_factory, sphere_trimesh, truth_rig, material, cameras, rendered):
    """A valid sRGB 8-bit capture with masks; bad-input tests copy it and break one thing."""
    root = tmp_path_factory.mktemp("captures") / "base"
    srgb = [lf.sensor.linear_to_srgb_np(image) for image in rendered]
    masks = [image.sum(axis=2) > 0 for image in rendered]
    write_capture(root, mesh=sphere_trimesh, material=material, cameras=cameras, images=srgb, masks=masks,
                  rig_kinds=truth_rig.kinds, sensor=lf.Sensor(exposure=1.0, srgb=True),
                  noise=lf.NoiseModel(gain=1e-4, read_sigma=0.002, bit_depth=8, srgb=True))
    return root


def _copy(base: Path, tmp_path: Path) -> Path:
    target = tmp_path / "capture"
    shutil.copytree(base, target)
    return target


def _edit_scene(root: Path, change) -> None:
    path = root / "scene.json"
    scene = json.loads(path.read_text())
    change(scene)
    path.write_text(json.dumps(scene))


# ------------------------------------------------------------------------------------------ round trips


@pytest.mark.parametrize("bit_depth, srgb", [(8, True), (16, True), (16, False), (32, False)])
def test_write_read_round_trip(tmp_path, sphere_trimesh, truth_rig, material, cameras, rendered, bit_depth,
                               srgb):
    stored = [lf.sensor.linear_to_srgb_np(image) if srgb else image for image in rendered]
    masks = [None, rendered[1].sum(axis=2) > 0]
    noise = lf.NoiseModel(gain=2e-4, read_sigma=0.003, bit_depth=bit_depth, srgb=srgb)
    sensor = lf.Sensor(exposure=0.7, srgb=srgb)
    root = write_capture(tmp_path / "c", mesh=sphere_trimesh, material=material, cameras=cameras,
                         images=stored, masks=masks, initial_rig=truth_rig, sensor=sensor, noise=noise,
                         fit_ks=True, shading="vertex", specular_model="blinn", name="round trip")
    capture = read_capture(root)

    assert capture.name == "round trip"
    assert capture.rig_kinds == ("directional", "point", "area")
    assert capture.ambient and capture.fit_shininess and capture.fit_ks and not capture.fit_albedo_scale
    assert (capture.shading, capture.specular_model) == ("vertex", "blinn")
    assert capture.noise == noise
    assert capture.sensor.srgb == srgb and float(capture.sensor.exposure) == pytest.approx(0.7, rel=1e-7)
    for field in ("ka", "kd", "ks", "shininess"):
        np.testing.assert_array_equal(getattr(capture.material, field), getattr(material, field))
    # The initial guess comes back exactly (float32 values written in shortest form).
    for got, want in zip(capture.initial_rig.lights, truth_rig.lights, strict=True):
        assert type(got) is type(want)
        for a, b in zip(*(lf_leaves(x) for x in (got, want)), strict=True):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(capture.initial_rig.ambient.intensity, truth_rig.ambient.intensity)
    assert capture.rig_spec[2].samples_per_side == 3
    np.testing.assert_array_equal(capture.mesh.vertices, np.asarray(sphere_trimesh.vertices, np.float32))
    assert capture.mesh.num_faces == len(sphere_trimesh.faces)

    step = 0.0 if bit_depth == 32 else 1.0 / (2 ** bit_depth - 1)
    for view, camera, image, mask in zip(capture.views, cameras, stored, masks, strict=True):
        for field in ("K", "R", "t"):
            np.testing.assert_array_equal(getattr(view.camera, field), getattr(camera, field))
        assert (view.camera.width, view.camera.height) == (WIDTH, HEIGHT)
        assert view.pixels.dtype == np.float32 and view.pixels.shape == (HEIGHT, WIDTH, 3)
        assert np.max(np.abs(view.pixels - image)) <= step / 2 + 1e-6
        np.testing.assert_array_equal(view.saturated, np.any(image >= 1.0 - step / 2, axis=2))
        assert view.saturated.any(), "the fixture is meant to saturate some pixels"
        if mask is None:
            assert view.mask is None
        else:
            np.testing.assert_array_equal(view.mask, mask)
        np.testing.assert_array_equal(view.usable, (np.ones_like(view.saturated) if mask is None else mask)
                                      & ~view.saturated)
    linear = capture.linear_pixels(0)
    assert np.max(np.abs(linear - rendered[0])) <= (0.01 if bit_depth == 8 else 1e-4)


def lf_leaves(light):
    import jax

    return [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(light)]


def test_capture_scene_and_effects(base_capture, truth_rig):
    capture = read_capture(base_capture)
    assert capture.initial_rig is None
    scene = capture.scene(truth_rig)
    assert scene.rig is truth_rig and scene.mesh is capture.mesh
    effects = capture.effects()
    assert effects.light_kinds == truth_rig.kinds and effects.ambient and effects.specular
    with pytest.raises(CaptureError, match="fits lights"):
        capture.scene(lf.LightRig([lf.DirectionalLight((0, 0, 1.0))]))


def test_json_of_lights_round_trips(truth_rig):
    data = json.loads(json.dumps(cap.rig_to_json(truth_rig)))
    back = cap.rig_from_json(data)
    assert back.kinds == truth_rig.kinds
    for a, b in zip(lf_leaves(back), lf_leaves(truth_rig), strict=True):
        np.testing.assert_array_equal(a, b)
    assert cap.light_to_json(lf.PointLight((1.0, 2.0, 3.0), 0.5))["attenuation"] == [0.0, 0.0, 1.0]
    assert cap.light_to_json(truth_rig.lights[0])["direction"] == [0.3, 0.5, 1.0]  # shortest float32 form
    light = cap.light_from_json({"position": [0, 1, 2]}, kind="point")
    np.testing.assert_array_equal(light.intensity, np.ones(3))
    with pytest.raises(CaptureError, match=r"result.json: rig.lights\[0\].direction: expected a non-zero"):
        cap.rig_from_json({"lights": [{"kind": "directional", "direction": [0, 0, 0]}]}, file="result.json")
    with pytest.raises(CaptureError, match=r"light.kind: expected one of"):
        cap.light_from_json({"kind": "spot"})


def test_truth_round_trip(tmp_path, truth_rig, material):
    truth = cap.Truth(rig=truth_rig, material=material, noise=lf.NoiseModel(1e-3, 0.01, 16, False), seed=7,
                      scene="sphere", extra={"tier": "easy"})
    cap.write_truth(tmp_path / "truth.json", truth)
    back = cap.read_truth(tmp_path)
    assert (back.seed, back.scene, back.extra, back.noise) == (7, "sphere", {"tier": "easy"}, truth.noise)
    assert back.rig.kinds == truth_rig.kinds
    np.testing.assert_array_equal(back.material.shininess, material.shininess)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")], "no temporary file left"


def test_write_refuses_to_clobber(tmp_path, base_capture, sphere_trimesh, material, cameras, rendered):
    kwargs = dict(mesh=sphere_trimesh, material=material, cameras=cameras[:1], images=[rendered[0]],
                  rig_kinds=("directional",))
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "notes.txt").write_text("mine")
    with pytest.raises(CaptureError, match="not empty"):
        write_capture(tmp_path / "stuff", **kwargs)
    with pytest.raises(CaptureError, match="not a capture"):
        write_capture(tmp_path / "stuff", overwrite=True, **kwargs)
    assert (tmp_path / "stuff" / "notes.txt").read_text() == "mine"
    target = _copy(base_capture, tmp_path)
    write_capture(target, overwrite=True, **kwargs)
    assert len(read_capture(target).views) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture", "stuff"], "no staging folder left"


def test_written_capture_follows_the_umask(tmp_path, sphere_trimesh, truth_rig, material, cameras, rendered):
    """Folders and files of a written capture get the user's umask (0o755 / 0o644 under umask 0o022), like
    anything else the user writes; not the owner-only modes of mkdtemp / mkstemp."""
    truth = cap.Truth(rig=truth_rig, material=material, noise=lf.NoiseModel(bit_depth=8, srgb=True))
    previous = os.umask(0o022)
    try:
        root = write_capture(
            tmp_path / "capture",
            mesh=sphere_trimesh,
            material=material,
            cameras=cameras[:1],
            images=[lf.sensor.linear_to_srgb_np(rendered[0])],
            masks=[rendered[0].sum(axis=2) > 0],
            rig_kinds=truth_rig.kinds,
            truth=truth,
        )
    finally:
        os.umask(previous)
    paths = [root, *root.rglob("*")]
    assert {p.name for p in paths} >= {"scene.json", "truth.json", "mesh.ply", "view_000.png", "masks"}
    modes = {p.relative_to(tmp_path).as_posix(): stat.S_IMODE(p.stat().st_mode) for p in paths}
    expected = {p.relative_to(tmp_path).as_posix(): 0o755 if p.is_dir() else 0o644 for p in paths}
    assert modes == expected


# --------------------------------------------------------------------------------------- transforms.json


def test_transforms_json_matches_opencv_camera(tmp_path, sphere_trimesh, material, truth_rig):
    width, height, fov_x = 40, 32, 0.8
    focal = 0.5 * width / math.tan(0.5 * fov_x)
    pose = lf.Camera.look_at((1.0, 1.2, 3.2), width=width, height=height)
    # NeRF's convention: the ray through pixel (i, j) is ((i - W/2) / f, -(j - H/2) / f, -1) in OpenGL camera
    # axes, so the equivalent OpenCV camera has cx = W / 2, cy = H / 2.
    opencv = lf.Camera(K=lf.intrinsics(focal, focal, width / 2, height / 2), R=pose.R, t=pose.t, width=width,
                       height=height)
    c2w = cap.camera_to_opengl(opencv)
    mesh = lf.Mesh.from_trimesh(sphere_trimesh)
    scene = lf.Scene(mesh, material, rig=truth_rig)
    image = np.asarray(lf.render(scene, opencv, sensor=lf.Sensor(srgb=True)))
    root = write_capture(tmp_path / "c", mesh=sphere_trimesh, material=material, cameras=[opencv],
                         images=[image], rig_kinds=truth_rig.kinds)
    # Replace the per-image cameras with a minimal NeRF file: camera_angle_x only, file_path without suffix.
    (root / "images" / "view_000.png").rename(root / "images" / "r_0.png")
    (root / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": fov_x,
         "frames": [{"file_path": "./images/r_0", "transform_matrix": c2w.tolist()}]}))
    _edit_scene(root, lambda s: (s.pop("images"), s.__setitem__("cameras", "transforms.json")))

    camera = read_capture(root).views[0].camera
    np.testing.assert_allclose(camera.K, opencv.K, rtol=1e-6)
    np.testing.assert_allclose(camera.R, opencv.R, atol=1e-6)
    np.testing.assert_allclose(camera.t, opencv.t, atol=1e-5)
    # Same pixels as the OpenCV camera.
    ours = lf.rasterize(mesh, camera)
    theirs = lf.rasterize(mesh, opencv)
    assert np.mean(np.asarray(ours.mask) != np.asarray(theirs.mask)) == 0.0
    np.testing.assert_allclose(lf.render(scene, camera), lf.render(scene, opencv), atol=1e-5)
    # And NeRF's own ray through pixel (i, j) projects back onto pixel (i, j).
    i, j = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(i - width / 2) / focal, -(j - height / 2) / focal, -np.ones_like(i, float)], -1)
    points = c2w[:3, 3] + 2.5 * rays.reshape(-1, 3) @ c2w[:3, :3].T
    uv, depth = camera.project(points)
    assert np.all(np.asarray(depth) > 0)
    np.testing.assert_allclose(uv, np.stack([i.ravel(), j.ravel()], -1), atol=2e-4)


def test_transforms_writer_round_trip(tmp_path, sphere_trimesh, material, cameras, rendered):
    root = write_capture(tmp_path / "c", mesh=sphere_trimesh, material=material, cameras=cameras,
                         images=rendered, masks=[None, rendered[1].sum(axis=2) > 0],
                         rig_kinds=("directional",), cameras_format="transforms")
    scene = json.loads((root / "scene.json").read_text())
    assert scene["cameras"] == "transforms.json" and "images" not in scene
    capture = read_capture(root)
    for view, camera in zip(capture.views, cameras, strict=True):
        np.testing.assert_allclose(view.camera.K, camera.K, rtol=1e-6)
        np.testing.assert_allclose(view.camera.R, camera.R, atol=1e-6)
        np.testing.assert_allclose(view.camera.t, camera.t, atol=1e-5)
    assert capture.views[0].mask is None and capture.views[1].mask.any()


# ------------------------------------------------------------------------------------------- bad inputs


def _write_png(path: Path, array) -> None:
    assert cv2.imwrite(str(path), np.asarray(array))


def _image(root):
    return root / "images" / "view_000.png"


def _set(path, value):
    """A scene.json edit: set the value at a path of keys/indices."""
    def change(scene):
        node = scene
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return change


def _delete(path):
    def change(scene):
        node = scene
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]
    return change


def _truncate(root):
    data = _image(root).read_bytes()
    _image(root).write_bytes(data[: len(data) // 2])


def _float_image_with_nan(root):
    image = np.full((HEIGHT, WIDTH, 3), 0.5, np.float32)
    image[3, 4, 1] = np.nan
    suffix = cap.float_image_suffix()
    assert cv2.imwrite(str(root / "images" / f"view_000{suffix}"), image)
    _edit_scene(root, lambda s: (s["sensor"].update(color_space="linear", bit_depth=32),
                                 s["images"][0].update(file=f"images/view_000{suffix}")))
    _edit_scene(root, _set(["images"], json.loads((root / "scene.json").read_text())["images"][:1]))


def _write_mesh(root, text):
    (root / "mesh.ply").write_text(text)


_PLY_HEADER = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
               "property float z\nelement face {faces}\nproperty list uchar int vertex_indices\nend_header\n")


def _symlink_mesh(root):
    outside = root.parent / "outside.ply"
    shutil.copy(root / "mesh.ply", outside)
    (root / "mesh.ply").unlink()
    (root / "mesh.ply").symlink_to(outside)


def _transforms(root, content):
    (root / "transforms.json").write_text(content if isinstance(content, str) else json.dumps(content))
    _edit_scene(root, lambda s: (s.pop("images"), s.__setitem__("cameras", "transforms.json")))


BAD_INPUTS = [
    # (id, how to break the capture, substrings the message must contain)
    ("missing scene.json", lambda r: (r / "scene.json").unlink(), ["scene.json", "file not found"]),
    ("invalid json",
     lambda r: (r / "scene.json").write_text('{\n  "format_version": 1,\n  "mesh": mesh.ply\n}'),
     ["scene.json", "invalid JSON at line 3, column 11"]),
    ("not an object", lambda r: (r / "scene.json").write_text("[1, 2]"),
     ["scene.json", "expected an object"]),
    ("format_version 2", lambda r: _edit_scene(r, _set(["format_version"], 2)),
     ["scene.json: format_version: unsupported format_version 2"]),
    ("no format_version", lambda r: _edit_scene(r, _delete(["format_version"])),
     ["scene.json: format_version: required field is missing"]),
    ("unknown field", lambda r: _edit_scene(r, _set(["materal"], {})),
     ["scene.json: materal: unknown field"]),
    ("no mesh field", lambda r: _edit_scene(r, _delete(["mesh"])),
     ["scene.json: mesh: required field is missing"]),
    ("mesh not a string", lambda r: _edit_scene(r, _set(["mesh"], 3)),
     ["scene.json: mesh: expected a string, got 3"]),
    ("mesh file missing", lambda r: (r / "mesh.ply").unlink(),
     ["mesh.ply", "scene.json: mesh", "file not found"]),
    ("mesh path escapes", lambda r: _edit_scene(r, _set(["mesh"], "../mesh.ply")),
     ["scene.json: mesh: refusing path '../mesh.ply'"]),
    ("mesh path absolute", lambda r: _edit_scene(r, _set(["mesh"], "/etc/passwd")),
     ["scene.json: mesh: refusing path '/etc/passwd'"]),
    ("mesh symlink escapes", _symlink_mesh, ["scene.json: mesh", "resolves outside the capture folder"]),
    ("mesh unreadable", lambda r: _write_mesh(r, "garbage"), ["mesh.ply", "cannot read the mesh"]),
    ("mesh NaN vertex",
     lambda r: _write_mesh(r, _PLY_HEADER.format(faces=1) + "0 0 0\n1 0 0\nnan 1 0\n3 0 1 2\n"),
     ["mesh.ply", "1 vertices are NaN or infinite"]),
    ("mesh bad face index",
     lambda r: _write_mesh(r, _PLY_HEADER.format(faces=1) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"),
     ["mesh.ply", "face indices must lie in [0, 2], found [0, 7]"]),
    ("mesh no faces", lambda r: _write_mesh(r, _PLY_HEADER.format(faces=0) + "0 0 0\n1 0 0\n0 1 0\n"),
     ["mesh.ply", "no triangle faces"]),
    ("texture without uvs", lambda r: (shutil.copy(_image(r), r / "texture.png"),
                                       _edit_scene(r, _set(["texture"], "texture.png"))),
     ["mesh.ply", "has no UV coordinates"]),
    ("material missing", lambda r: _edit_scene(r, _delete(["material"])),
     ["scene.json: material: required field is missing"]),
    ("kd wrong type", lambda r: _edit_scene(r, _set(["material", "kd"], "red")),
     ["scene.json: material.kd: expected a number or an [r, g, b] array", 'got "red"']),
    ("kd negative", lambda r: _edit_scene(r, _set(["material", "kd"], [0.5, -0.1, 0.5])),
     ["scene.json: material.kd: expected", ">= 0"]),
    ("shininess zero", lambda r: _edit_scene(r, _set(["material", "shininess"], 0)),
     ["scene.json: material.shininess: expected a finite number > 0, got 0"]),
    ("unknown light kind", lambda r: _edit_scene(r, _set(["rig", "lights", 0, "kind"], "spot")),
     ["scene.json: rig.lights[0].kind: unknown light kind 'spot'"]),
    ("init missing position", lambda r: _edit_scene(r, _set(["rig", "lights", 1, "init"], {"intensity": 1})),
     ["scene.json: rig.lights[1].init.position: required field is missing"]),
    ("init direction wrong",
     lambda r: _edit_scene(r, _set(["rig", "lights", 0, "init"], {"direction": [1, 2]})),
     ["scene.json: rig.lights[0].init.direction: expected an array of 3 numbers, got [1, 2]"]),
    ("empty rig", lambda r: _edit_scene(r, _set(["rig"], {"ambient": False, "lights": []})),
     ["scene.json: rig: the rig has no lights and no ambient term"]),
    ("fit flag not bool", lambda r: _edit_scene(r, _set(["fit", "shininess"], "yes")),
     ["scene.json: fit.shininess: expected true or false, got \"yes\""]),
    ("bad shading", lambda r: _edit_scene(r, _set(["shading"], "flat")),
     ["scene.json: shading: expected one of 'pixel', 'vertex', got \"flat\""]),
    ("bit depth 12", lambda r: _edit_scene(r, _set(["sensor", "bit_depth"], 12)),
     ["scene.json: sensor.bit_depth: expected 8, 16 or 32 (float), got 12"]),
    ("exposure negative", lambda r: _edit_scene(r, _set(["sensor", "exposure"], -1)),
     ["scene.json: sensor.exposure: expected a finite number > 0, got -1"]),
    ("float srgb", lambda r: _edit_scene(r, _set(["sensor", "bit_depth"], 32)),
     ["scene.json: sensor: float (bit_depth 32) images are linear"]),
    ("no images", lambda r: _edit_scene(r, _set(["images"], [])),
     ["scene.json: images: expected at least one image"]),
    ("K wrong shape", lambda r: _edit_scene(r, _set(["images", 1, "camera", "K"], [[1, 2]])),
     ["scene.json: images[1].camera.K: expected a 3x3 array of numbers, got [[1, 2]]"]),
    ("K with string",
     lambda r: _edit_scene(r, _set(["images", 0, "camera", "K"], [[1, 0, 0], [0, 1, 0], [0, 0, "1"]])),
     ["scene.json: images[0].camera.K: expected a 3x3 array of numbers"]),
    ("K not intrinsics",
     lambda r: _edit_scene(r, _set(["images", 0, "camera", "K"], [[-5, 0, 1], [0, 5, 1], [0, 0, 1]])),
     ["scene.json: images[0].camera.K: expected intrinsics"]),
    ("R not rotation",
     lambda r: _edit_scene(r, _set(["images", 0, "camera", "R"], [[2, 0, 0], [0, 1, 0], [0, 0, 1]])),
     ["scene.json: images[0].camera.R: expected a rotation matrix"]),
    ("t NaN-like", lambda r: _edit_scene(r, _set(["images", 0, "camera", "t"], [0, 0, None])),
     ["scene.json: images[0].camera.t: expected an array of 3 numbers"]),
    ("width string", lambda r: _edit_scene(r, _set(["images", 0, "camera", "width"], "48")),
     ["scene.json: images[0].camera.width: expected an integer >= 1, got \"48\""]),
    ("camera missing", lambda r: _edit_scene(r, _delete(["images", 0, "camera"])),
     ["scene.json: images[0].camera: required field is missing"]),
    ("image path escapes", lambda r: _edit_scene(r, _set(["images", 0, "file"], "images/../../x.png")),
     ["scene.json: images[0].file: refusing path"]),
    ("image missing", lambda r: _image(r).unlink(),
     ["view_000.png", "scene.json: images[0].file", "file not found"]),
    ("image truncated", _truncate, ["view_000.png", "images[0].file", "cannot decode the image"]),
    ("image not an image", lambda r: _image(r).write_text("hello"),
     ["view_000.png", "cannot decode the image"]),
    ("image wrong size", lambda r: _edit_scene(r, _set(["images", 0, "camera", "width"], 50)),
     ["view_000.png", "images[0].file", "the image is 48x40 (width x height) but its camera is 50x40"]),
    ("image grayscale", lambda r: _write_png(_image(r), np.zeros((HEIGHT, WIDTH), np.uint8)),
     ["view_000.png", "expected an RGB image, got a single-channel (grayscale) image"]),
    ("image 16-bit for 8", lambda r: _write_png(_image(r), np.zeros((HEIGHT, WIDTH, 3), np.uint16)),
     ["view_000.png", "a 16-bit image, but sensor.bit_depth is 8"]),
    ("image 8-bit for 16", lambda r: _edit_scene(r, _set(["sensor", "bit_depth"], 16)),
     ["view_000.png", "an 8-bit image, but sensor.bit_depth is 16"]),
    ("float image NaN", _float_image_with_nan,
     ["view_000.", "images[0].file", "1 pixels are NaN or infinite"]),
    ("mask empty", lambda r: _write_png(r / "masks" / "view_000.png", np.zeros((HEIGHT, WIDTH), np.uint8)),
     ["view_000.png", "scene.json: images[0].mask", "the mask covers no pixels"]),
    ("mask wrong size", lambda r: _write_png(r / "masks" / "view_000.png", np.ones((8, 8), np.uint8)),
     ["images[0].mask", "the mask is 8x8"]),
    ("camera sees nothing", lambda r: _edit_scene(r, _set(["images", 1, "camera", "t"], [0, 0, -10])),
     ["scene.json: images[1].camera: the camera sees none of the mesh"]),
    ("both images and cameras", lambda r: _edit_scene(r, _set(["cameras"], "transforms.json")),
     ["scene.json: images: give either images"]),
    ("transforms missing", lambda r: _edit_scene(r, lambda s: (s.pop("images"),
                                                               s.__setitem__("cameras", "transforms.json"))),
     ["transforms.json (", "scene.json: cameras): file not found"]),
    ("transforms invalid json", lambda r: _transforms(r, '{"frames": [}'),
     ["transforms.json", "invalid JSON at line 1, column 13"]),
    ("transforms no frames", lambda r: _transforms(r, {"camera_angle_x": 0.7}),
     ["transforms.json: frames: required field is missing"]),
    ("transforms distortion", lambda r: _transforms(r, {"camera_angle_x": 0.7, "k1": 0.1, "frames": []}),
     ["transforms.json: k1: lens distortion is not supported"]),
    ("transforms bad matrix", lambda r: _transforms(r, {"camera_angle_x": 0.7, "frames": [
        {"file_path": "images/view_000.png", "transform_matrix": [[1, 2], [3, 4]]}]}),
     ["transforms.json: frames[0].transform_matrix: expected a 3x4 array of numbers"]),
    ("transforms no focal", lambda r: _transforms(r, {"frames": [
        {"file_path": "images/view_000.png", "transform_matrix": np.eye(4).tolist()}]}),
     ["transforms.json", "needs camera_angle_x or fl_x"]),
    ("transforms camera sees nothing", lambda r: _transforms(r, {"camera_angle_x": 0.7, "frames": [
        {"file_path": "images/view_000.png",
         "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -10], [0, 0, 0, 1]]}]}),
     ["transforms.json: frames[0].transform_matrix: the camera sees none of the mesh"]),
    ("transforms path escapes", lambda r: _transforms(r, {"camera_angle_x": 0.7, "frames": [
        {"file_path": "../view_000.png", "transform_matrix": np.eye(4).tolist()}]}),
     ["transforms.json: frames[0].file_path: refusing path"]),
]


@pytest.mark.parametrize("break_it, expected", [case[1:] for case in BAD_INPUTS],
                         ids=[case[0] for case in BAD_INPUTS])
def test_bad_input_is_reported_with_file_and_field(base_capture, tmp_path, break_it, expected):
    root = _copy(base_capture, tmp_path)
    break_it(root)
    with pytest.raises(CaptureError) as info:
        read_capture(root)
    message = str(info.value)
    assert isinstance(info.value, ValueError)
    for part in expected:
        assert part in message, f"{part!r} not in {message!r}"
    assert "\n" not in message


def test_missing_folder(tmp_path):
    with pytest.raises(CaptureError, match="capture folder not found"):
        read_capture(tmp_path / "nowhere")
    (tmp_path / "file").write_text("x")
    with pytest.raises(CaptureError, match="not a folder"):
        read_capture(tmp_path / "file")


def test_base_capture_is_valid(base_capture):
    capture = read_capture(base_capture)
    assert len(capture.views) == 2 and all(v.mask is not None for v in capture.views)


# ---------------------------------------------------------------------------------------- bundled example


def test_bundled_example_reads():
    capture = read_capture(EXAMPLE)
    truth = cap.read_truth(EXAMPLE)
    assert capture.rig_kinds == truth.rig.kinds == ("directional",)
    assert capture.views and capture.views[0].camera.width <= 128
    size = sum(p.stat().st_size for p in EXAMPLE.rglob("*") if p.is_file())
    assert size < 400_000, f"the bundled example is {size} bytes"
