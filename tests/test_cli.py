"""The ``lightfit`` command: exit codes, one-line errors naming file and field, nothing lost in a batch,
atomic and non-clobbering outputs, JSON lines, per-image fits, render / check / demo, and an end-to-end run
of the README's first command that recovers the truth.

Most cases call `lightfit.cli.main` in-process on copies of one tiny capture (48 x 48, so after the first fit
every other fit of the same shape reuses the compiled solver); a few run ``python -m lightfit`` in a
subprocess to check the real exit status and that no traceback reaches stderr.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import lightfit
from lightfit import capture as cap
from lightfit import cli
from lightfit.cli import common as cli_common
from lightfit.cli import demo as cli_demo
from lightfit.cli import fit as cli_fit

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "sphere_1light"
SIZE = 48


# ----------------------------------------------------------------------------------------------- helpers


def _python_m_lightfit(*args: str, cwd: Path = REPO, env: dict | None = None, **kwargs):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               **(env or {}))
    return subprocess.Popen([sys.executable, "-m", "lightfit", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def _run(*args: str, cwd: Path = REPO, timeout: float = 240) -> subprocess.CompletedProcess:
    process = _python_m_lightfit(*args, cwd=cwd)
    stdout, stderr = process.communicate(timeout=timeout)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


@dataclasses.dataclass
class ReadmeRun:
    """The README's first command running in the background; `finished` waits for it (once)."""

    process: subprocess.Popen
    out: Path
    cache: Path
    _done: subprocess.CompletedProcess | None = None

    def finished(self, timeout: float = 300) -> subprocess.CompletedProcess:
        if self._done is None:
            stdout, stderr = self.process.communicate(timeout=timeout)
            self._done = subprocess.CompletedProcess(self.process.args, self.process.returncode,
                                                     stdout, stderr)
        return self._done


@pytest.fixture(scope="module")
def readme_command(tmp_path_factory):
    """The README's first command, started in the background as soon as the first test needs a capture (it
    compiles in its own process while the in-process tests run), with the command's persistent compilation
    cache in a fresh folder of its own (``$LIGHTFIT_CACHE_DIR``: the suite turns the command's cache off
    elsewhere). `test_readme_first_command_recovers_the_truth` checks the outcome and
    `test_command_persistent_cache_serves_a_fresh_process` the folder it filled."""
    root = tmp_path_factory.mktemp("readme")
    out, cache = root / "lightfit-out", root / "cache"
    process = _python_m_lightfit("fit", "examples/sphere_1light", "--out", str(out),
                                 env={"LIGHTFIT_CACHE_DIR": str(cache), "JAX_PLATFORMS": "cpu"})
    run = ReadmeRun(process, out, cache)
    yield run
    if process.poll() is None:
        process.kill()
        process.communicate()


@pytest.fixture(scope="module")
def good(tmp_path_factory, readme_command) -> Path:
    """The demo scene at 48 x 48 (sphere, one directional light + ambient, sRGB 8-bit, noise 0.005):
    identical to ``lightfit demo --size 48``'s capture, so the demo test reuses the compiled fit."""
    from data_synth import write_spec

    return write_spec(cli_demo.demo_spec(size=SIZE), tmp_path_factory.mktemp("captures") / "good")


def _copy(good: Path, where: Path, name: str = "capture") -> Path:
    target = where / name
    shutil.copytree(good, target)
    return target


def _edit(root: Path, change) -> None:
    path = root / "scene.json"
    scene = json.loads(path.read_text())
    change(scene)
    path.write_text(json.dumps(scene))


def _set(keys, value):
    def change(scene):
        node = scene
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value
    return change


def _delete(keys):
    def change(scene):
        node = scene
        for key in keys[:-1]:
            node = node[key]
        del node[keys[-1]]
    return change


def _image(root: Path) -> Path:
    return root / "images" / "view_000.png"


def _png(path: Path, array) -> None:
    assert cv2.imwrite(str(path), np.asarray(array))


def _truncate(root: Path) -> None:
    data = _image(root).read_bytes()
    _image(root).write_bytes(data[: len(data) // 2])


def _float_image_with_nan(root: Path) -> None:
    image = np.full((SIZE, SIZE, 3), 0.5, np.float32)
    image[3, 4, 1] = np.nan
    suffix = cap.float_image_suffix()
    assert cv2.imwrite(str(root / "images" / f"view_000{suffix}"), image)
    _edit(root, lambda s: (s["sensor"].update(color_space="linear", bit_depth=32),
                           s["images"][0].update(file=f"images/view_000{suffix}")))


_PLY = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face {faces}\nproperty list uchar int vertex_indices\nend_header\n")


def _mesh(text: str):
    return lambda root: (root / "mesh.ply").write_text(text)


def _empty_mask(root: Path) -> None:
    (root / "masks").mkdir()
    _png(root / "masks" / "view_000.png", np.zeros((SIZE, SIZE), np.uint8))
    _edit(root, _set(["images", 0, "mask"], "masks/view_000.png"))


def _black_photo(root: Path) -> None:
    _png(_image(root), np.zeros((SIZE, SIZE, 3), np.uint8))


def _photo_below_the_noise_floor(root: Path) -> None:
    """Codes 0-20 everywhere: linear <= 0.007, below 3 x read_sigma = 0.015 of the capture's noise model."""
    _png(_image(root), np.random.default_rng(0).integers(0, 21, (SIZE, SIZE, 3), dtype=np.uint8))


def _jpeg_photo(root: Path) -> None:
    assert cv2.imwrite(str(root / "images" / "view_000.jpg"), cv2.imread(str(_image(root))))
    _edit(root, _set(["images", 0, "file"], "images/view_000.jpg"))


def _corrupt_truth(root: Path) -> None:
    path = root / "truth.json"
    truth = json.loads(path.read_text())
    truth["rig"]["lights"][0]["direction"] = [0, 0, 0]
    path.write_text(json.dumps(truth))


def _two_identical_views(root: Path) -> None:
    shutil.copy(_image(root), root / "images" / "view_001.png")
    _edit(root, lambda s: s["images"].append(dict(s["images"][0], file="images/view_001.png")))


# (id, how to break a copy of the good capture, substrings the one-line message must contain)
BAD_INPUTS = [
    ("missing folder", lambda r: shutil.rmtree(r), ["capture folder not found"]),
    ("missing scene.json", lambda r: (r / "scene.json").unlink(), ["scene.json", "file not found"]),
    ("invalid json",
     lambda r: (r / "scene.json").write_text('{\n  "format_version": 1,\n  "mesh": mesh.ply\n}'),
     ["scene.json", "invalid JSON at line 3"]),
    ("unknown format_version", lambda r: _edit(r, _set(["format_version"], 7)),
     ["scene.json: format_version: unsupported format_version 7"]),
    ("missing field", lambda r: _edit(r, _delete(["material", "kd"])),
     ["scene.json: material.kd: required field is missing"]),
    ("wrong-typed field", lambda r: _edit(r, _set(["images", 0, "camera", "width"], "48")),
     ["scene.json: images[0].camera.width: expected an integer"]),
    ("wrong-typed nested field", lambda r: _edit(r, _set(["images", 0, "camera", "K"], [[1, 2]])),
     ["scene.json: images[0].camera.K: expected a 3x3 array"]),
    ("missing mesh", lambda r: (r / "mesh.ply").unlink(), ["mesh.ply", "scene.json: mesh", "file not found"]),
    ("missing image", lambda r: _image(r).unlink(), ["view_000.png", "images[0].file", "file not found"]),
    ("image unreadable", lambda r: _image(r).write_text("not a png"),
     ["view_000.png", "cannot decode the image"]),
    ("image truncated", _truncate, ["view_000.png", "cannot decode the image"]),
    ("image wrong size", lambda r: _png(_image(r), np.zeros((SIZE, SIZE + 8, 3), np.uint8)),
     ["view_000.png", "images[0].file", f"the image is {SIZE + 8}x{SIZE}"]),
    ("image grayscale", lambda r: _png(_image(r), np.zeros((SIZE, SIZE), np.uint8)),
     ["view_000.png", "grayscale"]),
    ("16-bit image for 8-bit sensor", lambda r: _png(_image(r), np.zeros((SIZE, SIZE, 3), np.uint16)),
     ["view_000.png", "a 16-bit image, but sensor.bit_depth is 8"]),
    ("8-bit image for 16-bit sensor", lambda r: _edit(r, _set(["sensor", "bit_depth"], 16)),
     ["view_000.png", "an 8-bit image, but sensor.bit_depth is 16"]),
    ("NaN in float image", _float_image_with_nan, ["view_000.", "images[0].file", "NaN or infinite"]),
    ("mesh NaN vertex", _mesh(_PLY.format(faces=1) + "0 0 0\n1 0 0\nnan 1 0\n3 0 1 2\n"),
     ["mesh.ply", "NaN or infinite"]),
    ("mesh face out of range", _mesh(_PLY.format(faces=1) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"),
     ["mesh.ply", "face indices"]),
    ("mesh without faces", _mesh(_PLY.format(faces=0) + "0 0 0\n1 0 0\n0 1 0\n"),
     ["mesh.ply", "no triangle faces"]),
    ("camera sees nothing", lambda r: _edit(r, _set(["images", 0, "camera", "t"], [0, 0, -10])),
     ["scene.json: images[0].camera: the camera sees none of the mesh"]),
    ("mask covers nothing", _empty_mask, ["view_000.png", "images[0].mask", "the mask covers no pixels"]),
    ("unknown light kind in rig", lambda r: _edit(r, _set(["rig", "lights", 0, "kind"], "spot")),
     ["scene.json: rig.lights[0].kind: unknown light kind 'spot'"]),
    ("image path escapes", lambda r: _edit(r, _set(["images", 0, "file"], "../outside.png")),
     ["scene.json: images[0].file: refusing path '../outside.png'"]),
    ("mesh path absolute", lambda r: _edit(r, _set(["mesh"], "/etc/passwd")),
     ["scene.json: mesh: refusing path '/etc/passwd'"]),
    ("black photo", _black_photo,
     ["view_000.png", "images[0].file", "no signal: 0 of", "above the noise floor"]),
    ("photo below the noise floor", _photo_below_the_noise_floor,
     ["view_000.png", "no signal: 0 of", "a fit needs at least 16"]),
    ("jpeg photo", _jpeg_photo, ["view_000.jpg", "images[0].file", "a JPEG (lossy) image"]),
    ("corrupt truth.json", _corrupt_truth,
     ["truth.json: rig.lights[0].direction: expected a non-zero 3-vector"]),
]


def _error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("lightfit: error:")]


def _assert_clean_error(err: str, expected: list[str]) -> None:
    assert "Traceback" not in err
    lines = [line for line in _error_lines(err) if all(part in line for part in expected)]
    assert lines, f"no one-line error containing {expected} in:\n{err}"


def _result(out: Path, name: str) -> dict:
    return json.loads((out / name / "result.json").read_text())


def _no_leftovers(out: Path) -> None:
    hidden = [p.name for p in out.iterdir() if p.name.startswith(".")] if out.exists() else []
    assert not hidden, f"temporary files left behind: {hidden}"


# ---------------------------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def bad_captures(good, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bad")
    out = {}
    for index, (case, break_it, _) in enumerate(BAD_INPUTS):
        folder = _copy(good, root, f"bad_{index:02d}")
        break_it(folder)
        out[case] = folder
    return out


@pytest.mark.parametrize("case, expected", [(c[0], c[2]) for c in BAD_INPUTS], ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_exit_2_one_line(bad_captures, tmp_path, capsys, case, expected):
    folder = bad_captures[case]
    out = tmp_path / "out"
    assert cli.main(["fit", str(folder), "--out", str(out), "--no-plots"]) == 2
    _assert_clean_error(capsys.readouterr().err, expected)
    assert not (out / folder.name).exists()
    assert cli.main(["check", str(folder)]) == 2
    _assert_clean_error(capsys.readouterr().err, expected)


def test_batch_with_every_bad_input_still_fits_the_good_ones(good, bad_captures, tmp_path, capsys):
    """One run over two good copies interleaved with all the bad captures: exit 2, one error per bad one,
    and both good results are complete, valid JSON."""
    first, second = _copy(good, tmp_path, "first"), _copy(good, tmp_path, "second")
    bad = list(bad_captures.values())
    out = tmp_path / "out"
    argv = ["fit", str(first), *map(str, bad[: len(bad) // 2]), str(second), *map(str, bad[len(bad) // 2:]),
            "--out", str(out), "--no-plots"]
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    for _, _, expected in BAD_INPUTS:
        _assert_clean_error(captured.err, expected)
    assert len(_error_lines(captured.err)) == len(BAD_INPUTS)
    for name in ("first", "second"):
        data = _result(out, name)
        assert data["success"] is True and data["status"] == "converged"
        assert data["capture"]["path"] == str(tmp_path / name)
        assert sorted(p.name for p in (out / name).iterdir()) == ["report.txt", "result.json"]
    assert sorted(p.name for p in out.iterdir()) == ["first", "second"]
    assert "summary:" in captured.out and "input error" in captured.out


def test_bad_rig_option_is_a_usage_error(good, tmp_path, capsys):
    for rig, message in [("spot:1", "--rig: unknown light kind 'spot'"),
                         ("point:two", "the count in 'point:two'"),
                         ("directional:0", "must be a whole number >= 1"), ("", "expected kind:count")]:
        assert cli.main(["fit", str(good), "--out", str(tmp_path / "out"), "--rig", rig]) == 2
        _assert_clean_error(capsys.readouterr().err, [message])
    assert not (tmp_path / "out").exists()
    assert cli_common.parse_rig("directional:1,point:2") == ("directional", "point", "point")
    assert cli_common.parse_rig("area, directional") == ("area", "directional")


def test_rig_option_is_passed_to_the_fit(good, tmp_path, monkeypatch, capsys):
    seen = {}

    def spy(capture, *, kinds=None, options=None, per_image=False):
        seen.update(kinds=kinds, per_image=per_image, solver=options.solver)
        raise RuntimeError("stop here")

    monkeypatch.setattr(lightfit, "fit", spy)
    argv = ["fit", str(good), "--out", str(tmp_path / "out"), "--rig", "directional:1,point:1",
            "--solver", "gn"]
    assert cli.main(argv) == 1
    assert seen == {"kinds": ("directional", "point"), "per_image": False, "solver": "gn"}
    _assert_clean_error(capsys.readouterr().err, ["the fit failed: RuntimeError: stop here"])


@pytest.mark.parametrize("argv, message", [
    (["fit"], "the following arguments are required: DIR"),
    (["fit", "x", "--solver", "newton"], "argument --solver: invalid choice: 'newton'"),
    (["fit", "x", "--shared", "--per-image"], "not allowed with argument"),
    (["fit", "x", "--max-steps", "0"], "expected a whole number >= 1"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    ([], "expected a command"),
])
def test_usage_errors(argv, message, capsys):
    assert cli.main(argv) == 2
    _assert_clean_error(capsys.readouterr().err, [message])


def test_unwritable_out_fails_before_fitting(good, tmp_path, monkeypatch, capsys):
    """An --out that cannot be written is exit 2 with one line, before any capture is read or fitted."""
    if os.geteuid() == 0:  # root writes through permissions: use a place nobody can create folders in
        out = Path("/proc/lightfit-test-out")
    else:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o555)
        out = locked / "out"

    def must_not_fit(*args, **kwargs):
        raise AssertionError("fitted before checking --out")

    monkeypatch.setattr(lightfit, "fit", must_not_fit)
    assert cli.main(["fit", str(good), "--out", str(out)]) == 2
    captured = capsys.readouterr()
    _assert_clean_error(captured.err, [f"--out {out}: cannot write in"])
    assert len(_error_lines(captured.err)) == 1 and "fitted before" not in captured.err


def test_out_that_is_a_file(good, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert cli.main(["fit", str(good), "--out", str(tmp_path / "file")]) == 2
    _assert_clean_error(capsys.readouterr().err, ["exists and is not a folder"])


# -------------------------------------------------------------------------------------- outputs, batches


@pytest.fixture
def fit_each_capture_once(monkeypatch):
    """``lightfit.fit`` that fits a capture folder once and hands back the same result on later calls with the
    same arguments: for tests about what the command writes, not about fitting (saves the repeated solves)."""
    real, results = lightfit.fit, {}

    def fit(capture, *, kinds=None, options=None, per_image=False):
        key = (str(capture.root), kinds, repr(options), per_image)
        if key not in results:
            results[key] = real(capture, kinds=kinds, options=options, per_image=per_image)
        return results[key]

    monkeypatch.setattr(lightfit, "fit", fit)
    return results


def test_existing_output_is_kept_without_overwrite(good, tmp_path, capsys, fit_each_capture_once):
    out = tmp_path / "out"
    first, second = _copy(good, tmp_path, "first"), _copy(good, tmp_path, "second")
    assert cli.main(["fit", str(first), "--out", str(out), "--no-plots", "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    before = (out / "first" / "result.json").read_bytes()
    assert cli.main(["fit", str(first), str(second), "--out", str(out), "--no-plots"]) == 2
    _assert_clean_error(capsys.readouterr().err, [str(out / "first"), "pass --overwrite"])
    assert (out / "first" / "result.json").read_bytes() == before
    assert _result(out, "second")["success"] is True
    assert cli.main(["fit", str(first), "--out", str(out), "--no-plots", "--overwrite", "--quiet"]) == 0
    assert (out / "first" / "result.json").read_bytes() != before  # new timing at least
    _no_leftovers(out)
    # --overwrite never replaces a folder that is not a lightfit output
    (out / "third").mkdir()
    (out / "third" / "precious.txt").write_text("keep me")
    third = _copy(good, tmp_path, "third")
    assert cli.main(["fit", str(third), "--out", str(out), "--no-plots", "--overwrite"]) == 2
    _assert_clean_error(capsys.readouterr().err, ["refusing to replace", "not a lightfit output folder"])
    assert (out / "third" / "precious.txt").read_text() == "keep me"


def test_interrupted_write_leaves_nothing_partial(good, tmp_path, monkeypatch, capsys, fit_each_capture_once):
    """An interruption while the results are written leaves neither a partial folder nor a truncated
    result.json; an older complete result survives an interrupted --overwrite."""
    out = tmp_path / "out"
    real = cli_fit.write_result_folder

    def interrupted(folder, *args, **kwargs):
        (folder / "result.json").write_text('{"trunc')
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_fit, "write_result_folder", interrupted)
    assert cli.main(["fit", str(good), "--out", str(out), "--no-plots"]) == 130
    assert not (out / "good").exists()
    _no_leftovers(out)
    monkeypatch.setattr(cli_fit, "write_result_folder", real)
    assert cli.main(["fit", str(good), "--out", str(out), "--no-plots", "--quiet"]) == 0
    before = (out / "good" / "result.json").read_bytes()
    monkeypatch.setattr(cli_fit, "write_result_folder", interrupted)
    assert cli.main(["fit", str(good), "--out", str(out), "--no-plots", "--overwrite"]) == 130
    assert (out / "good" / "result.json").read_bytes() == before
    _no_leftovers(out)
    assert "Traceback" not in capsys.readouterr().err


def test_a_failing_figure_does_not_lose_the_fit(good, tmp_path, monkeypatch, capsys):
    from lightfit import plots

    def broken(*args, **kwargs):
        raise RuntimeError("no canvas")

    monkeypatch.setattr(plots, "view_panels", broken)
    # The claim is about the figures: fit without the cost history that --plots records (no extra compile).
    options = cli_fit.FitSettings.options
    monkeypatch.setattr(cli_fit.FitSettings, "options",
                        lambda self: dataclasses.replace(options(self), record_history=False))
    out = tmp_path / "out"
    assert cli.main(["fit", str(good), "--out", str(out), "--no-plots", "--plots", "--quiet"]) == 0
    data = _result(out, "good")
    assert data["success"] and data["plots_error"] == "RuntimeError: no canvas"
    assert not (out / "good" / "fit.png").exists()
    assert "Traceback" not in capsys.readouterr().err


def test_runtime_failure_and_non_convergence_exit_1(good, tmp_path, monkeypatch, capsys):
    """A fit that raises is reported and the batch goes on; a fit that does not converge is written (with
    its status) and makes the exit status 1. --debug shows the traceback."""
    real_fit = lightfit.fit
    crash, slow, fine = (_copy(good, tmp_path, name) for name in ("crash", "slow", "fine"))

    def fake(capture, **kwargs):
        if capture.root.name == "crash":
            raise FloatingPointError("solver exploded")
        result = real_fit(capture, **kwargs)
        if capture.root.name == "slow":
            result = dataclasses.replace(result, success=False,
                                         status="stopped at max_steps without converging")
        return result

    monkeypatch.setattr(lightfit, "fit", fake)
    out = tmp_path / "out"
    assert cli.main(["fit", str(crash), str(slow), str(fine), "--out", str(out), "--no-plots"]) == 1
    err = capsys.readouterr().err
    _assert_clean_error(err, [str(crash), "the fit failed: FloatingPointError: solver exploded"])
    _assert_clean_error(err, ["did not converge", "slow: stopped at max_steps"])
    assert not (out / "crash").exists()
    assert _result(out, "slow")["success"] is False
    assert _result(out, "fine")["success"] is True
    assert cli.main(["fit", str(crash), "--out", str(tmp_path / "out2"), "--debug"]) == 1
    assert "Traceback" in capsys.readouterr().err


def test_json_lines(good, bad_captures, tmp_path, capsys):
    out = tmp_path / "out"
    bad = bad_captures["invalid json"]
    assert cli.main(["fit", str(good), str(bad), "--out", str(out), "--no-plots", "--json"]) == 2
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    ok, error = map(json.loads, lines)
    assert ok == _result(out, "good")
    assert ok["success"] is True and ok["rig"]["lights"][0]["kind"] == "directional"
    assert set(ok) >= {"parameters", "covariance", "statistics", "versions", "timing", "capture", "options"}
    assert ok["versions"]["jax"] == __import__("jax").__version__
    assert error["status"] == "error" and "invalid JSON" in error["error"]


def test_per_image(good, tmp_path, capsys):
    """--per-image: one independent fit per image, in OUT/<capture>/<image>/ (two identical views here).
    (``--starts 2``, as the module's other batches of two: one compiled batch program for the three.)"""
    capture = _copy(good, tmp_path, "pair")
    _two_identical_views(capture)
    out = tmp_path / "out"
    assert cli.main(["fit", str(capture), "--out", str(out), "--per-image", "--starts", "2", "--no-plots",
                     "--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line["capture"]["view"] for line in lines] == ["view_000", "view_001"]
    for view in ("view_000", "view_001"):
        data = json.loads((out / "pair" / view / "result.json").read_text())
        assert data["success"] and data["capture"]["views"] == [view]
    a, b = (np.array(line["rig"]["lights"][0]["direction"]) for line in lines)
    np.testing.assert_allclose(a, b, atol=1e-5)  # same photo, same fit


def test_default_out_and_plain_summary(good, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["fit", str(good), "--no-plots"]) == 0
    captured = capsys.readouterr()
    assert (tmp_path / "lightfit-out" / "good" / "result.json").is_file()
    assert "[[Fit Statistics]]" in captured.out and "summary:" in captured.out
    assert "\x1b[" not in captured.out  # no terminal control codes when stdout is not a terminal
    summary = captured.out[captured.out.index("summary:"):].splitlines()
    row = next(i for i, line in enumerate(summary) if line.startswith("good "))
    assert "converged" in summary[row] and "±" in summary[row] and "ambient" not in summary[row]
    # one line per light: the ambient term goes on a continuation line under its column, not joined by "; "
    assert summary[row + 1].startswith(" ") and "ambient" in summary[row + 1]
    assert summary[row + 1].index("ambient") == summary[1].index("direction")  # the header


def test_precision_f64_is_enabled_for_the_command_only(good):
    import jax

    assert not jax.config.jax_enable_x64
    with cli_common.precision("f64"):
        capture = cap.read_capture(good)
        assert capture.mesh.vertices.dtype == np.float64
    assert not jax.config.jax_enable_x64
    assert cap.read_capture(good).mesh.vertices.dtype == np.float32


# ------------------------------------------------------------------------------- render, check, demo, version


def test_render_truth_matches_the_photo(good, tmp_path, capsys):
    out = tmp_path / "render"
    assert cli.main(["render", str(good), "--out", str(out), "--truth"]) == 0
    rendered = cv2.imread(str(out / "view_000.png"), cv2.IMREAD_UNCHANGED)
    photo = cv2.imread(str(_image(good)), cv2.IMREAD_UNCHANGED)
    assert rendered.dtype == np.uint8 and rendered.shape == photo.shape == (SIZE, SIZE, 3)
    foreground = rendered.sum(axis=2) > 0
    # noise 0.5% of full scale (read) plus shot noise: a few codes of 255 on average
    assert np.mean(np.abs(rendered.astype(float) - photo)[foreground]) < 4.0
    assert cli.main(["render", str(good), "--out", str(out), "--truth"]) == 2
    _assert_clean_error(capsys.readouterr().err, ["view_000.png: exists; pass --overwrite"])
    assert cli.main(["render", str(good), "--out", str(out), "--initial", "--overwrite"]) == 2
    _assert_clean_error(capsys.readouterr().err, ["scene.json: rig.lights[0].init: missing"])


def test_render_the_bundled_example_with_its_truth_or_a_result(tmp_path, capsys):
    """``lightfit render DIR`` works on examples/sphere_1light (no initial guesses): by default with
    truth.json, or with ``--result`` a fitted rig; the output says which."""
    out = tmp_path / "render"
    assert cli.main(["render", str(EXAMPLE), "--out", str(out)]) == 0
    assert "with truth.json's rig and material" in capsys.readouterr().out
    by_truth = cv2.imread(str(out / "view_000.png"), cv2.IMREAD_UNCHANGED)
    photo = cv2.imread(str(EXAMPLE / "images" / "view_000.png"), cv2.IMREAD_UNCHANGED)
    assert np.mean(np.abs(by_truth.astype(float) - photo)[by_truth.sum(axis=2) > 0]) < 4.0
    truth = cap.read_truth(EXAMPLE)
    darker = lightfit.LightRig([lightfit.DirectionalLight(truth.rig.lights[0].direction, 0.2)],
                               truth.rig.ambient)
    result = tmp_path / "result.json"
    result.write_text(json.dumps({"rig": cap.rig_to_json(darker), "material": {"shininess": 32.0}}))
    assert cli.main(["render", str(EXAMPLE), "--out", str(out), "--result", str(result), "--overwrite"]) == 0
    assert f"with the fitted rig and material of {result}" in capsys.readouterr().out
    by_result = cv2.imread(str(out / "view_000.png"), cv2.IMREAD_UNCHANGED)
    assert by_result.astype(float).mean() < by_truth.astype(float).mean() - 5
    result.write_text(json.dumps({"rig": {"lights": [{"kind": "point", "position": [0, 0, 5]}]}}))
    assert cli.main(["render", str(EXAMPLE), "--out", str(out), "--result", str(result), "--overwrite"]) == 2
    _assert_clean_error(capsys.readouterr().err, [f"{result}: rig: the result has lights ('point',)"])


def test_check(good, bad_captures, capsys):
    assert cli.main(["check", str(good)]) == 0
    expected = f"ok: {good}: 1 view {SIZE}x{SIZE}, sRGB 8-bit, rig: directional + ambient"
    assert expected in capsys.readouterr().out
    bad = bad_captures["missing mesh"]
    assert cli.main(["check", str(good), str(bad)]) == 2
    captured = capsys.readouterr()
    assert captured.out.startswith("ok: ") and "mesh.ply" in captured.err


def test_demo(tmp_path, monkeypatch, capsys):
    """Without --out the demo writes into a new temporary folder and says where it is (it is kept)."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    assert cli.main(["demo", "--size", str(SIZE), "--no-plots"]) == 0
    out = capsys.readouterr().out
    (folder,) = [p for p in tmp_path.iterdir() if p.name.startswith("lightfit-demo-")]
    assert f"demo folder: {folder} (a new temporary folder; it is kept" in out.splitlines()[0]
    assert "[[Fit Statistics]]" in out and "vs truth: direction error" in out
    assert str(folder / "results" / "demo_sphere" / "result.json") in out
    assert json.loads((folder / "results" / "demo_sphere" / "result.json").read_text())["success"]
    assert cli.main(["demo", "--out", str(folder), "--size", str(SIZE), "--no-plots"]) == 2  # no clobbering


def test_version_and_help(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.startswith(f"lightfit {lightfit.__version__} (jax ")
    assert cli.main(["fit", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--per-image" in text and "exit status" in text and "OUT/<capture>/<image name>/" in text


# ---------------------------------------------------------------------------------------------- subprocess


def test_subprocess_bad_input_and_version(bad_captures, tmp_path):
    wrong_type, missing = bad_captures["wrong-typed field"], bad_captures["missing image"]
    done = _run("fit", str(wrong_type), str(missing), "--out", str(tmp_path / "out"), "--no-plots", "--quiet")
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and done.stdout == ""
    assert _error_lines(done.stderr) == [
        f"lightfit: error: {wrong_type / 'scene.json'}: images[0].camera.width: expected an integer >= 1, "
        "got \"48\"",
        f"lightfit: error: {missing / 'images' / 'view_000.png'} ({missing / 'scene.json'}: images[0].file): "
        "file not found"]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    version = _run("--version")
    assert version.returncode == 0 and version.stdout.startswith("lightfit ")


def test_readme_first_command_recovers_the_truth(readme_command):
    """The README's first command, run from the repository: ``lightfit fit examples/sphere_1light --out ...``.

    The bundled example was written by data_synth: a Phong sphere (ks 0.3, n 32), one directional light and
    ambient, 96 x 96 px, sRGB 8-bit, read noise sigma 0.005 of full scale plus shot noise (gain 2.5e-4). The
    fit must find the direction within 1 degree, the intensities within 3 % and the shininess within 4 of its
    reported standard errors (32.14 +- 0.26 when written), and write both pictures.
    """
    done, out = readme_command.finished(), readme_command.out
    stdout, stderr = done.stdout, done.stderr
    assert done.returncode == 0, stderr
    assert "Traceback" not in stderr and "[[Fit Statistics]]" in stdout and "summary:" in stdout
    folder = out / "sphere_1light"
    for name in ("fit.png", "convergence.png"):
        image = cv2.imread(str(folder / name))
        assert image is not None and image.shape[0] > 100 and image.shape[1] > 100, name
    result = json.loads((folder / "result.json").read_text())
    truth = cap.read_truth(EXAMPLE)
    assert result["success"] and len(result["history"]) >= 2
    fitted = result["rig"]["lights"][0]
    true = truth.rig.lights[0]
    assert lightfit.angle_between_deg(fitted["direction"], true.direction) < 1.0
    np.testing.assert_allclose(fitted["intensity"], np.asarray(true.intensity, np.float64), rtol=0.03)
    shininess, shininess_std = result["material"]["shininess"], result["material"]["shininess_std"]
    assert "shininess" in result["material"]["fitted"] and 0 < shininess_std < 1.0
    assert abs(shininess - float(truth.material.shininess)) < 4 * shininess_std, (shininess, shininess_std)
    assert "vs truth: direction error" in (folder / "report.txt").read_text()


CACHE_SCRIPT = """
import json, sys
import jax
events = {"hits": 0, "compiled": [], "traced": []}
jax.monitoring.register_event_listener(
    lambda event, **kw: events.__setitem__("hits",
                                           events["hits"] + (event == "/jax/compilation_cache/cache_hits")))
def on_duration(event, duration, **kw):
    if event == "/jax/core/compile/backend_compile_duration":
        events["compiled"].append(kw.get("fun_name", "?"))
    elif event == "/jax/core/compile/jaxpr_trace_duration":
        events["traced"].append(kw.get("fun_name", "?"))
jax.monitoring.register_event_duration_secs_listener(on_duration)
from lightfit.cli import main
status = main(["fit", sys.argv[1], "--out", sys.argv[2], "--cache-dir", sys.argv[3]])
with open(sys.argv[4], "w") as events_file:
    json.dump(dict(events, status=status), events_file)
"""


def test_command_persistent_cache_serves_a_fresh_process(readme_command, tmp_path):
    """``lightfit fit`` keeps compiled programs in its cache folder: after the README's command filled a fresh
    one (named by ``$LIGHTFIT_CACHE_DIR``), a second, fresh process running the same fit with the same
    folder (``--cache-dir``) loads every program it needs, the fit program included, from it instead of
    compiling, and the traced fit program too (`lightfit.program_store`) instead of tracing it; its numbers
    are those of the first process, to the last bit."""
    assert readme_command.finished().returncode == 0, readme_command.finished().stderr[-3000:]
    assert any(readme_command.cache.iterdir())
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               JAX_PLATFORMS="cpu")
    events = tmp_path / "events.json"
    completed = subprocess.run([sys.executable, "-c", CACHE_SCRIPT, str(EXAMPLE), str(tmp_path / "out"),
                                str(readme_command.cache), str(events)],
                               env=env, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-3000:]
    run = json.loads(events.read_text())
    assert run["status"] == 0
    # XLA's compile event fires for every program a process needs, cache hit or not.
    assert any("fit_program" in name for name in run["compiled"]), run
    assert run["hits"] >= len(run["compiled"]), run  # all from disk
    assert any(name.startswith("_fit_program") for name in
               (path.name for path in (readme_command.cache / "programs").iterdir()))
    assert "stored__fit_program_of_one" in run["traced"], run["traced"]
    assert not any(name.startswith("_fit_program") for name in run["traced"]), run["traced"]
    first = json.loads((readme_command.out / "sphere_1light" / "result.json").read_text())
    second = json.loads((tmp_path / "out" / "sphere_1light" / "result.json").read_text())
    assert second["parameters"] == first["parameters"]


def test_batch_flag_solves_captures_together(good, bad_captures, tmp_path, capsys):
    """--batch: the good captures are solved as one vmapped group and agree with separate fits (to a tenth of
    a standard error); a bad capture among them is still reported on its own line (exit 2). (The batch with
    ``--starts 2``: the program of the module's other batches of two; an easy capture solves one start.)"""
    first, second = _copy(good, tmp_path, "first"), _copy(good, tmp_path, "second")
    bad = bad_captures["missing mesh"]
    out = tmp_path / "out"
    argv = ["fit", str(first), str(bad), str(second), "--batch", "--starts", "2", "--out", str(out),
            "--no-plots"]
    assert cli.main(argv) == 2
    assert len(_error_lines(capsys.readouterr().err)) == 1
    separate = tmp_path / "separate"
    assert cli.main(["fit", str(first), "--out", str(separate), "--no-plots"]) == 0
    reference = _result(separate, "first")
    for name in ("first", "second"):
        data = _result(out, name)
        assert data["success"] is True
        for key, entry in data["parameters"].items():
            expected = reference["parameters"][key]
            if expected["value"] is None:  # a direction's tilts: compared as the angle between the directions
                continue
            assert abs(entry["value"] - expected["value"]) <= 0.1 * expected["std"] + 1e-6, key
        for light, expected in zip(data["lights"], reference["lights"], strict=True):
            if "direction" in light:
                angle = lightfit.angle_between_deg(light["direction"], expected["direction"])
                assert angle <= 0.1 * expected["direction_std_deg"] + 1e-4, angle
        timing = data["timing"]  # this capture's shares of the batch: a total that holds its parts
        assert timing["total_s"] >= timing["read_s"] + timing["fit_s"] >= data["time_s"] > 0, timing
        assert data["solver"]["starts"] >= 1
    assert cli.main(["fit", str(first), "--batch", "--per-image", "--out", str(tmp_path / "x")]) == 2


def test_batch_honours_starts_and_records_the_history(good, tmp_path, monkeypatch):
    """--batch goes through the same engine as a single fit: ``--starts`` is its start budget (the engine
    program is given ``n_starts=2``, and at most that many are solved; before, --batch silently used 1) and
    with plots the convergence history of the final solve is recorded (before: an empty convergence plot)."""
    from lightfit import fitting

    engine_options = []
    run_engine = fitting.fit_on_devices

    def recording(members, free, options, devices):
        engine_options.append(options)
        return run_engine(members, free, options, devices)

    monkeypatch.setattr(fitting, "fit_on_devices", recording)
    first, second = _copy(good, tmp_path, "first"), _copy(good, tmp_path, "second")
    out = tmp_path / "out"
    assert cli.main(["fit", str(first), str(second), "--batch", "--starts", "2", "--out", str(out)]) == 0
    assert engine_options and all(o.n_starts == 2 and o.record_history for o in engine_options), \
        engine_options
    for name in ("first", "second"):
        data = _result(out, name)
        assert data["success"] is True and 1 <= data["solver"]["starts"] <= 2
        assert len(data["history"]) >= 2 and (out / name / "convergence.png").stat().st_size > 0
