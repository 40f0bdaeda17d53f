"""Slow tier: the robust (Huber) default of ``lightfit fit`` on a ``rig.per_image`` capture does not judge the
chi-square (outliers are declared expected), so photos with a noise model that is too optimistic still give a
success; ``--robust none`` on the same photos is inadequate (`tests/test_per_image_cli.py`)."""

from __future__ import annotations

import json
import shutil

import pytest
import test_per_image_cli as per_image  # a module, so that its tests are not collected twice

from lightfit import cli

capture_dir = per_image.capture_dir  # the module's fixture

pytestmark = pytest.mark.slow


def test_robust_default_does_not_judge_the_chi_square(capture_dir, tmp_path, capsys):
    folder = tmp_path / "tight"
    shutil.copytree(capture_dir, folder)
    scene = json.loads((folder / "scene.json").read_text())
    scene["sensor"]["noise"]["read_sigma"] = per_image.SIGMA / 10
    (folder / "scene.json").write_text(json.dumps(scene))
    assert cli.main(["fit", str(folder), "--out", str(tmp_path / "out"), "--no-plots", "--quiet"]) == 0
    data = json.loads((tmp_path / "out" / "tight" / "result.json").read_text())
    assert data["options"]["robust"] == "huber" and data["success"] and data["status"] == "converged"
    assert data["statistics"]["reduced_chi2"] > 10  # reported, not judged
    assert any("reduced chi-square" in flag for flag in data["flags"])
    capsys.readouterr()
