"""More scenes of the randomized recovery suite than CI runs (tests/test_search.py runs the first one);
the whole suite is `benchmarks/recovery.py`."""

from __future__ import annotations

import pytest
import test_search as search  # a module, so that its tests are not collected twice

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("index", range(1, 12))
def test_randomized_recovery_more(index):
    cases = search.small_cases()
    if index >= len(cases):
        pytest.skip(f"the draw has {len(cases)} small scenes")
    row = search.recovery.run_case(cases[index])
    assert not row["wrong_success"], row
    assert row["global_basin"], row


@pytest.mark.parametrize("index", [242, 262, 45])
def test_recovery_scenes_that_regressed(index):
    """Scenes of the seed-2026 draw (benchmarks/recovery.py) that a change once broke: 242 and 262 (three
    area lights on an ellipsoid) lost their global basin when starts were given up on behind an inadequate
    best; 45 (a torus, four lights) was a wrong success with its lit set still changing."""
    case = search.recovery.draw_cases(index + 1, seed=2026)[index]
    row = search.recovery.run_case(case)
    assert not row["wrong_success"], row
    if index != 45:  # 45 is not found (see benchmarks/results/recovery_cpu-s21.md), only not called success
        assert row["global_basin"] and row["success"], row


@pytest.mark.parametrize("index", [9, 225])
def test_a_turned_search_grid_finds_what_the_first_missed(index):
    """Convex scenes of the seed-2026 draw that the first search leaves outside the global basin (9: an
    ellipsoid under a directional light at the terminator and two point lights; 225: a sphere, a directional
    and two area lights): `lightfit.fitting._turned_searches` fits them again with the grid turned, and
    the turned fit is kept."""
    case = search.recovery.draw_cases(index + 1, seed=2026)[index]
    row = search.recovery.run_case(case)
    assert row["global_basin"] and row["success"], row
    assert "kept" in row["turned_search"], row
