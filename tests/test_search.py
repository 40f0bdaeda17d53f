"""The global search and the adequacy verdict (`lightfit.init.search_starts`, `lightfit.engine.verdict`).

* `nonnegative_solve` (the search's closed-form intensities) against SciPy's NNLS;
* multi-light captures that the old candidate search fitted in a wrong basin and called ``converged``
  reach the global basin (cost within the 99.9% chi-square quantile of the cost at the true rig);
* a fit the data contradict is never a success: with a known noise model and too few lights the status
  says ``inadequate`` with the reduced chi-square, ``success`` is false and ``lightfit fit`` exits 1;
* a small subset of the randomized recovery suite (`benchmarks/recovery.py`; the full run is a benchmark).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import lightfit as lf
from lightfit.capture import read_capture
from lightfit.compiler import jit
from lightfit.init import nonnegative_solve

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
recovery = pytest.importorskip("benchmarks.recovery", reason="benchmarks/ is part of the repository")
scipy_optimize = pytest.importorskip("scipy.optimize")

SIZE = 48


def test_nonnegative_solve_matches_scipy_nnls():
    """200 random designs of 2-5 columns (about half the true coefficients negative, so constraints bind):
    within 1% of SciPy's NNLS cost. The designs of one size are solved as one batch (the function's
    leading axes), under jit, as the search calls it."""
    rng = np.random.default_rng(0)
    designs: dict[int, list] = {}
    for _ in range(200):
        n = int(rng.integers(2, 6))
        a = rng.normal(size=(40, n)) + (rng.uniform() < 0.5) * 2.0  # some positively correlated designs
        x_true = rng.normal(size=n)  # about half the true coefficients negative: constraints bind
        b = a @ x_true + 0.1 * rng.normal(size=40)
        designs.setdefault(n, []).append((a, b))
    solve = jit(nonnegative_solve)
    worst, count = 0.0, 0
    for group in designs.values():
        grams = np.stack([a.T @ a for a, _ in group]).astype(np.float32)
        rhss = np.stack([a.T @ b for a, b in group]).astype(np.float32)
        solutions = np.asarray(solve(jnp.asarray(grams), jnp.asarray(rhss)))
        for (a, b), x in zip(group, solutions, strict=True):
            expected, _ = scipy_optimize.nnls(a, b)
            assert np.all(x >= 0)
            cost, best = np.sum((a @ x - b) ** 2), np.sum((a @ expected - b) ** 2)
            worst = max(worst, (cost - best) / best)
            count += 1
    assert count == 200 and worst < 0.01, f"worst relative excess cost over NNLS {worst:.3g}"


def _case(placements, *, scene="sphere", specular=False, shininess=1.0, bits=16, views=1, seed=1):
    return recovery.Case(index=0, scene=scene, placements=placements, placement_notes="", specular=specular,
                         shininess=shininess, ks=0.3 if specular else 0.0, views=views, bits=bits, size=SIZE,
                         noise=0.005, seed=seed)


@pytest.mark.parametrize("case", [
    # The first report: one directional and one point light, Phong n = 40, 16-bit linear.
    _case((("directional", 35.0, 0.0, 1.0, 4.0, 0.8), ("point", 55.0, 120.0, 0.7, 3.0, 0.8)),
          specular=True, shininess=40.0),
    # Two diffuse directional lights on the ellipsoid, 8-bit sRGB.
    _case((("directional", 20.0, 30.0, 1.0, 4.0, 0.8), ("directional", 60.0, 200.0, 0.6, 4.0, 0.8)),
          scene="ellipsoid", bits=8),
], ids=["directional+point-phong", "two-directional-ellipsoid"])
def test_multi_light_fits_reach_the_global_basin(case):
    row = recovery.run_case(case)
    assert row["global_basin"], row
    assert row["success"], row
    assert row["max_angle_deg"] < 2.0, row
    assert row["max_sigma"] < 6.0, row


def _two_light_capture(tmp_path):
    from data_synth.suite import write_spec

    spec = recovery._spec(_case((("directional", 25.0, 0.0, 1.0, 4.0, 0.8),
                                 ("directional", 60.0, 180.0, 0.8, 4.0, 0.8)), bits=16))
    return write_spec(spec, tmp_path / "two_lights")


def test_a_fit_the_data_contradict_is_not_a_success(tmp_path):
    capture = read_capture(_two_light_capture(tmp_path))
    result = lf.fit(capture, kinds=("directional",))  # one light for two: no basin explains the photo
    assert "inadequate: reduced chi-square" in result.status, result.status
    assert not result.success
    assert result.reduced_chi2 > float(lf.FitOptions().reduced_chi2_limit(result.nfree))
    assert f"{result.reduced_chi2:.3g}" in result.status


def test_cli_exits_1_on_an_inadequate_fit(tmp_path, capsys):
    from lightfit.cli import main

    folder = _two_light_capture(tmp_path)
    out = tmp_path / "out"
    code = main(["fit", str(folder), "--rig", "directional:1", "--out", str(out), "--no-plots", "--no-cache"])
    assert code == 1
    report = json.loads(next(out.rglob("result.json")).read_text())
    assert report["success"] is False and "inadequate" in report["status"]


def small_cases():
    """Scenes of the randomized suite with one or two lights on the convex objects (small images)."""
    return [c for c in recovery.draw_cases(60, seed=7, size=SIZE) if len(c.placements) <= 2
            and c.scene in ("sphere", "ellipsoid")]


@pytest.mark.parametrize("index", [0])  # more of them: tests/slow/test_recovery_more.py
def test_randomized_recovery_subset(index):
    """Cases of the randomized suite: global basin, and never a wrong answer reported as success."""
    row = recovery.run_case(small_cases()[index])
    assert not row["wrong_success"], row
    assert row["global_basin"], row


def test_auto_rig_finds_two_lights_and_says_why_not_three(tmp_path):
    from lightfit.fitting import choose_rig

    capture = read_capture(_two_light_capture(tmp_path))
    result = choose_rig(capture, kinds=("directional",), max_lights=3)
    assert result.rig.kinds == ("directional", "directional"), result.rig_evidence
    assert result.success, result.status
    assert len(result.rig_evidence) == 3 and "light 3 not detected" in result.rig_evidence[2]
    assert "kept" in result.rig_evidence[1]
    assert lf.result_to_json(result)["rig_evidence"] == list(result.rig_evidence)
    assert "[[Rig chosen from the data]]" in lf.fit_report(result)


def test_cli_parses_rig_auto():
    from lightfit.cli.common import parse_rig

    assert parse_rig("auto") == "auto" and parse_rig("directional:2") == ("directional", "directional")
