"""The global search and the adequacy verdict (`lightfit.init.search_starts`, `lightfit.engine.verdict`).

* `nonnegative_solve` (the search's closed-form intensities) against SciPy's NNLS;
* multi-light captures that the old candidate search fitted in a wrong basin and called ``converged``
  reach the global basin (cost within the 99.9% chi-square quantile of the cost at the true rig);
* a fit the data contradict is never a success: with a known noise model and too few lights the status
  says ``inadequate`` with the reduced chi-square, ``success`` is false and ``lightfit fit`` exits 1;
* a rig fitted with the parts of two lights dealt wrong (a far point light doing a directional light's work,
  the directional light where the point light is) is dealt back by the exchange moves
  (`lightfit.init.exchange_moves`), which the engine solves from after the search; so are two area lights
  of different shapes, each at the other's place;
* a small subset of the randomized recovery suite (`benchmarks/recovery.py`; the full run is a benchmark).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lightfit as lf
from lightfit.capture import read_capture
from lightfit.compiler import jit
from lightfit.engine import select_starts
from lightfit.fitting import engine_input, prepare
from lightfit.init import (
    DISTANCE_LADDER,
    SHININESS_LADDER,
    SHININESS_SCAN,
    exchange_moves,
    masked_quantile,
    nonnegative_solve,
    solve_intensities,
)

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


@pytest.mark.parametrize("size", [1, 2, 7, 300])
def test_masked_quantile_is_the_lower_quantile_of_the_used_values(size):
    """Against NumPy's sorted order, ``sorted(values[use])[floor(q (n - 1))]``, for quantiles on both sides
    of the median (`masked_quantile` orders only the near side), with ties, nothing used (+inf), one value
    used and every value used; the exact element, not an approximation."""
    rng = np.random.default_rng(size)
    quantile = jit(masked_quantile, static_argnames="q")
    for q in (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0):
        for fraction in (0.0, 0.02, 0.5, 1.0):
            values = rng.normal(size=size).astype(np.float32)
            values[rng.random(size) < 0.2] = 1.5  # ties
            use = rng.random(size) < fraction
            got = float(quantile(jnp.asarray(values), jnp.asarray(use), q=q))
            used = np.sort(values[use])
            expected = np.inf if used.size == 0 else float(used[int(np.floor(q * (used.size - 1)))])
            assert got == expected, (q, fraction, got, expected)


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


TO_DIRECTIONAL = np.array([-0.45, 0.35, 0.82]) / np.linalg.norm([-0.45, 0.35, 0.82])
TO_POINT = np.array([0.6, -0.25, 0.76]) / np.linalg.norm([0.6, -0.25, 0.76])


DEALT_MATERIAL = lf.Material(ka=1.0, kd=(0.7, 0.65, 0.6), ks=0.0, shininess=1.0)
DEALT_AMBIENT = lf.AmbientLight((0.03, 0.03, 0.03))


def _photographed(mesh, truth, seed: int):
    """``truth`` photographed on the diffuse ``DEALT_MATERIAL`` (40^2, 16-bit linear, shot + read noise, drawn
    from ``seed``): the built problem, the free parameters and the noise model."""
    from data_synth.noise import apply_noise, decode

    camera = lf.Camera.look_at((0.0, 0.0, 3.0), width=40, height=40, fov_y_degrees=45)
    noise = lf.NoiseModel(gain=2e-4, read_sigma=2e-3, bit_depth=16, srgb=False)
    clean = np.asarray(lf.render(lf.Scene(mesh, DEALT_MATERIAL, rig=truth), camera))
    photo = decode(apply_noise(clean, noise, np.random.default_rng(seed)), noise)
    effects, free, _ = prepare(mesh, DEALT_MATERIAL, kinds=truth.kinds, fit_shininess=False)
    observation = lf.Observation(camera, np.asarray(photo, np.float32))
    problem, _ = lf.build_problem(mesh, DEALT_MATERIAL, [observation], effects, lf.Sensor(), noise)
    return problem, free, noise


@pytest.fixture(scope="module")
def dealt_wrong(icosphere):
    """A diffuse unit sphere (`_photographed`) under one directional light and one point light at 3 radii, 80
    degrees apart; its problem, free parameters, material and noise, the true rig, and the rig with the parts
    dealt wrong: the point light 100 radii out toward the directional light, the directional light toward
    the point light."""
    truth = lf.LightRig([lf.DirectionalLight(TO_DIRECTIONAL, (0.6, 0.55, 0.5)),
                         lf.PointLight(3.0 * TO_POINT, (5.0, 5.0, 5.0))], DEALT_AMBIENT)
    wrong = lf.LightRig([lf.DirectionalLight(TO_POINT, (0.5, 0.5, 0.5)),
                         lf.PointLight(100.0 * TO_DIRECTIONAL, (5000.0, 5000.0, 5000.0))], DEALT_AMBIENT)
    problem, free, noise = _photographed(icosphere(subdivisions=4), truth, seed=3)
    return problem, free, DEALT_MATERIAL, noise, truth, wrong


def test_exchange_moves_deal_the_parts_back(dealt_wrong):
    """The one exchange move of a directional + point rig dealt wrong is the true geometry: each light at the
    other's direction, the point light at a rung of the distance ladder; its closed-form cost is far below the
    wrong rig's."""
    problem, _, material, _, truth, wrong = dealt_wrong
    moves = jit(exchange_moves, static_argnames="fit_ambient")
    moved, costs = moves(problem, wrong, material, fit_ambient=True)
    assert costs.shape == (1,)
    directional, point = moved.lights[0], moved.lights[1]
    np.testing.assert_allclose(np.asarray(directional.direction)[0], TO_DIRECTIONAL, atol=1e-5)
    offset = np.asarray(point.position)[0] - np.asarray(problem.center)
    radius = float(np.linalg.norm(offset))
    np.testing.assert_allclose(offset / radius, TO_POINT, atol=1e-5)
    assert min(abs(radius - rung * float(problem.length_scale)) for rung in DISTANCE_LADDER) < 1e-4
    score = jit(solve_intensities, static_argnames="fit_ambient")
    wrong_cost = float(score(problem, wrong, material, fit_ambient=True)[1])
    true_cost = float(score(problem, truth, material, fit_ambient=True)[1])
    assert float(costs[0]) < true_cost + 0.25 * (wrong_cost - true_cost), (float(costs[0]), true_cost,
                                                                          wrong_cost)


TO_WIDE = np.array([0.15, 0.1, 0.98]) / np.linalg.norm([0.15, 0.1, 0.98])
TO_SMALL = np.array([-0.55, -0.3, 0.78]) / np.linalg.norm([-0.55, -0.3, 0.78])


def _area(direction, distance, size, intensity, facing=None):
    """An area light ``distance`` radii toward ``direction``, facing ``-facing`` (default: the center)."""
    facing = direction if facing is None else facing
    return lf.AreaLight(center=distance * direction, normal=-facing, size=(size, size),
                        intensity=(intensity,) * 3, samples_per_side=3)


@pytest.fixture(scope="module")
def areas_dealt_wrong(icosphere):
    """A diffuse unit sphere (`_photographed`) under a wide (1.6) area light near the camera axis and a small
    (0.5) one 50 degrees away, each 3 radii out and facing the center; its problem, material, the true rig
    and the rig with the two dealt wrong (each at the other's place, with its own size and orientation: the
    recovery suite's scene 293)."""
    truth = lf.LightRig([_area(TO_WIDE, 3.0, 1.6, 2.0), _area(TO_SMALL, 3.0, 0.5, 8.0)], DEALT_AMBIENT)
    wrong = lf.LightRig([_area(TO_SMALL, 3.0, 1.6, 2.0, facing=TO_WIDE),
                         _area(TO_WIDE, 3.0, 0.5, 8.0, facing=TO_SMALL)], DEALT_AMBIENT)
    problem, _, _ = _photographed(icosphere(subdivisions=4), truth, seed=5)
    return problem, DEALT_MATERIAL, truth, wrong


def test_exchange_moves_swap_two_area_lights_of_different_shapes(areas_dealt_wrong):
    """Two area lights of different sizes and orientations, each at the other's place: the one exchange move
    puts each back at its own place (keeping its size and orientation), and its closed-form cost is far
    below the wrong rig's. Two area lights of the same shape only relabel: that move is not offered (cost
    inf)."""
    problem, material, truth, wrong = areas_dealt_wrong
    moves = jit(exchange_moves, static_argnames="fit_ambient")
    moved, costs = moves(problem, wrong, material, fit_ambient=True)
    assert costs.shape == (1,)
    center = np.asarray(problem.center)
    for fitted, true in zip(moved.lights, truth.lights, strict=True):
        np.testing.assert_allclose(np.asarray(fitted.center)[0] - center, np.asarray(true.center) - center,
                                   atol=1e-4)
        np.testing.assert_allclose(np.asarray(fitted.size)[0], np.asarray(true.size))
    score = jit(solve_intensities, static_argnames="fit_ambient")
    wrong_cost = float(score(problem, wrong, material, fit_ambient=True)[1])
    true_cost = float(score(problem, truth, material, fit_ambient=True)[1])
    assert wrong_cost - true_cost > 100.0, (wrong_cost, true_cost)  # the wrong deal is clearly worse
    assert float(costs[0]) < true_cost + 0.05 * (wrong_cost - true_cost), (float(costs[0]), true_cost,
                                                                          wrong_cost)

    twins = lf.LightRig([_area(TO_WIDE, 3.0, 1.0, 2.0, facing=TO_WIDE),
                         _area(TO_SMALL, 3.0, 1.0, 8.0, facing=TO_WIDE)], truth.ambient)
    _, twin_costs = moves(problem, twins, material, fit_ambient=True)
    assert np.isposinf(np.asarray(twin_costs)).all()


def test_the_engine_solves_the_exchange_after_the_search(dealt_wrong):
    """With the dealt-wrong rig as its only start, a plain solve stays in that basin (chi-square far above the
    true rig's), while the engine's solve loop, which solves the exchange moves after the search's starts,
    ends at the true lights and counts the exchange's solve as a start."""
    from lightfit.engine import solve_from_starts, solve_one
    from lightfit.fitting import engine_input
    from lightfit.numerics import chi2_quantile_999
    from lightfit.options import Thresholds
    from lightfit.params import Parameterization

    problem, free, material, noise, truth, wrong = dealt_wrong
    options = lf.FitOptions()
    member = engine_input(problem, free, initial_rig=wrong, noise=noise)
    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], (wrong, material))
    loop = jit(solve_from_starts, static_argnames=("free", "options"))
    _, param, theta, _, _, solved, _ = loop(member, *one, jnp.zeros(1), free=free, options=options,
                                            thresholds=Thresholds.of(options, problem.observed.dtype))
    rig, _ = param.unpack(theta)
    assert int(solved) >= 2
    for fitted, true in zip(rig.lights, truth.lights, strict=True):
        toward = np.asarray(initial_toward(fitted, problem.center))
        assert np.degrees(np.arccos(np.clip(toward @ initial_toward(true, problem.center), -1, 1))) < 1.0

    plain = jit(solve_one, static_argnames="options")
    anchored = Parameterization.anchored(wrong, material, free, problem.length_scale)
    _, _, plain_cost, *_ = plain(problem, anchored, options=options)
    true_anchor = Parameterization.anchored(truth, material, free, problem.length_scale)
    _, _, true_cost, *_ = plain(problem, true_anchor, options=options)
    chi2_limit = float(chi2_quantile_999(free.size))
    assert 2 * (float(plain_cost) - float(true_cost)) > 10 * chi2_limit, (float(plain_cost), float(true_cost))


def initial_toward(light, center):
    from lightfit.init import unit_direction_toward

    return np.asarray(unit_direction_toward(light, jnp.asarray(center)))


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
    # searched again with the grid turned twice (seed 1, then 2), and still not a success
    turned = [word for word in result.held if word.startswith("search: fitted again with the grid turned")]
    assert [("seed 1" in turned[0]), ("seed 2" in turned[-1]), len(turned)] == [True, True, 2], result.held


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


def test_the_first_start_begins_at_the_shininess_its_cost_prefers(icosphere):
    """Shininess free, the guess says n = 20 and the truth is a broad lobe (n = 1.4), below the ladder's
    lowest rung (8): the best start begins at a `SHININESS_SCAN` value next to the truth, at a closed-form
    cost below its own geometry's at the ladder's rungs. (Scene 94 of the recovery draw, two lights: started
    at a rung, the fit stopped 70 above the true rig's chi-square and called it a success.)"""
    mesh = icosphere(subdivisions=3)
    truth_material = lf.Material(ka=1.0, kd=(0.6, 0.55, 0.5), ks=0.4, shininess=1.4)
    guess = eqx.tree_at(lambda m: m.shininess, truth_material, jnp.asarray(20.0, jnp.float32))
    direction = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    truth = lf.LightRig([lf.DirectionalLight(direction, (0.7, 0.65, 0.6))],
                        lf.AmbientLight((0.04, 0.04, 0.05)))
    camera = lf.Camera.look_at((0.0, 0.0, 3.0), width=SIZE, height=SIZE, fov_y_degrees=45)
    noise = lf.NoiseModel(gain=0.0, read_sigma=0.005, bit_depth=32, srgb=False)
    clean = np.asarray(lf.render(lf.Scene(mesh, truth_material, rig=truth), camera))
    photo = np.clip(clean + np.random.default_rng(0).normal(0.0, 0.005, clean.shape), 0.0, 1.0)
    effects, free, _ = prepare(mesh, guess, kinds=truth.kinds)
    problem, _ = lf.build_problem(mesh, guess, [lf.Observation(camera, photo.astype(np.float32))], effects,
                                  lf.Sensor(), noise)
    options = lf.FitOptions()
    rigs, materials, costs = jit(select_starts, static_argnames=("free", "options"))(
        engine_input(problem, free, noise=noise), free, options)
    start_n, start_cost = float(materials.shininess[0]), float(costs[0])
    below, above = max(n for n in SHININESS_SCAN if n <= 1.4), min(n for n in SHININESS_SCAN if n >= 1.4)
    assert below * (1 - 1e-6) <= start_n <= above * (1 + 1e-6), start_n  # (float32)
    rig = jax.tree_util.tree_map(lambda x: x[0], rigs)
    for rung in (20.0, *SHININESS_LADDER):
        at_rung = eqx.tree_at(lambda m: m.shininess, guess, jnp.asarray(rung, jnp.float32))
        assert start_cost < float(solve_intensities(problem, rig, at_rung, True)[1]), rung


def test_giving_up_on_hopeless_solves_keeps_the_solution_and_saves_steps():
    """A Phong sphere under two directional lights and a point light (64², 16-bit linear, n fitted:
    `benchmarks.search_cost.scene_problem`): the engine's solve loop with the default `ABANDON_MARGIN` (a
    further start or exchange move still 25% above the best solution after ten steps is given up) ends at
    the same solution as the loop that solves every start and move to its end, in at most 80% of its
    steps."""
    from benchmarks.search_cost import scene_problem
    from lightfit.engine import solve_from_starts
    from lightfit.options import Thresholds

    problem, free, member = scene_problem(("directional", "directional", "point"), 64)
    options = lf.FitOptions()
    starts = jit(select_starts, static_argnames=("free", "options"))(member, free=free, options=options)
    loop = jit(solve_from_starts, static_argnames=("free", "options", "abandon_margin"))
    thresholds = Thresholds.of(options, problem.observed.dtype)
    solutions = {}
    for margin in (float("inf"), None):  # every solve to its end; the default
        extra = {} if margin is None else {"abandon_margin": margin}
        _, param, theta, _, steps, _, _ = loop(member, *starts, free=free, options=options,
                                               thresholds=thresholds, **extra)
        solutions[margin] = (param.unpack(theta)[0], int(steps))
    (full, full_steps), (kept, kept_steps) = solutions[float("inf")], solutions[None]
    for a, b in zip(full.lights, kept.lights, strict=True):
        toward_a, toward_b = initial_toward(a, problem.center), initial_toward(b, problem.center)
        assert np.degrees(np.arccos(np.clip(toward_a @ toward_b, -1.0, 1.0))) < 0.05
        np.testing.assert_allclose(np.asarray(b.intensity), np.asarray(a.intensity), rtol=2e-3)
    assert kept_steps <= 0.8 * full_steps, (kept_steps, full_steps)


def test_the_search_unrolled_for_accelerators_scores_and_picks_as_on_the_cpu(dealt_wrong, monkeypatch):
    """`lightfit.numerics.fixed_loop` unrolls the search's small loops (the non-negative solves' elimination
    and sweeps, the beam's picks) and scores candidates in wider chunks on accelerators; rolled on the CPU.
    Both forms, traced on this machine, select the same starts of the directional + point rig: the same
    kinds and directions, closed-form costs equal to float32 rounding. (Each form is traced afresh:
    `jax.clear_caches`.)"""
    from lightfit import numerics

    problem, free, _, noise, _, _ = dealt_wrong
    options = lf.FitOptions().for_engine()
    member = engine_input(problem, free, noise=noise)
    picked = {}
    for unrolled in (False, True):
        monkeypatch.setattr(numerics, "UNROLL_FIXED_LOOPS", unrolled)
        jax.clear_caches()
        rigs, _, costs = jax.jit(lambda m: select_starts(m, free, options))(member)
        picked[unrolled] = (np.stack([np.asarray(light.direction if hasattr(light, "direction")
                                                 else light.position) for light in rigs.lights], 1),
                            np.asarray(costs))
    jax.clear_caches()
    (rolled_lights, rolled_costs), (unrolled_lights, unrolled_costs) = picked[False], picked[True]
    finite = np.isfinite(rolled_costs)
    assert finite.sum() >= 2 and np.array_equal(finite, np.isfinite(unrolled_costs))
    np.testing.assert_allclose(unrolled_costs[finite], rolled_costs[finite], rtol=1e-4)
    np.testing.assert_allclose(unrolled_lights[finite], rolled_lights[finite], atol=1e-5)


def _result(success: bool, chi2: float, status: str = "converged") -> lf.FitResult:
    """A bare `FitResult` with the fields `_better_attempt` reads (one fitted parameter)."""
    one = np.ones(1)
    return lf.FitResult(rig=lf.LightRig([], lf.AmbientLight(0.1)), material=lf.Material(), names=("a",),
                        values=one, std=one, constrained=one.astype(bool), covariance=np.eye(1),
                        correlation=np.eye(1), direction_std_deg=(), cost=0.5 * chi2, chi2=chi2,
                        reduced_chi2=chi2 / 100.0, ndata=101, nfree=100, status=status, success=success,
                        steps=1, starts=1, flags=(), held=("h",), time_s=1.0, solver="lm",
                        linear_solver="structured", precision="float32", noise_known=True)


def test_the_better_of_two_searches_is_kept_and_a_contradicted_success_is_not_one():
    """`lightfit.fitting._better_attempt` (the turned-grid searches and the shadowed second attempt's rule):
    a success is kept unless the other fit's chi-square is lower by more than the 99.9% quantile of a
    chi-square with as many degrees of freedom as parameters (10.8 for one); of two failures the lower."""
    from lightfit.fitting import _better_attempt

    failed = _result(False, 150.0, "inadequate: reduced chi-square 1.5")
    kept = _better_attempt(failed, _result(True, 100.0), "grid turned (seed 1)")
    assert kept.success and kept.chi2 == 100.0 and kept.time_s == 2.0
    assert kept.held[-1].startswith("search: fitted again with the grid turned (seed 1)")
    assert "the second is kept" in kept.held[-1]
    near = _better_attempt(_result(False, 95.0, "inadequate: x"), _result(True, 100.0), "grid")
    assert near.success and near.chi2 == 100.0  # 5 above the failure: within the quantile
    contradicted = _better_attempt(_result(False, 80.0, "inadequate: x"), _result(True, 100.0), "grid")
    assert not contradicted.success and contradicted.chi2 == 80.0
    assert "the first is kept" in contradicted.held[-1]
    both = _better_attempt(_result(False, 120.0, "inadequate: a"), _result(False, 130.0, "inadequate: b"),
                           "grid")
    assert not both.success and both.chi2 == 120.0
