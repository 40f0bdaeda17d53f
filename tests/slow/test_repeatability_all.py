"""The slow variant of tests/test_repeatability.py: the nine solver / linear-solver combinations the default
run leaves out (it checks two: lm-structured and dogleg-qr; see tests/slow/conftest.py)."""

from __future__ import annotations

import pytest
import test_repeatability as repeatability  # a module, so that its tests are not collected twice

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::DeprecationWarning")]

REST = [combination for combination in repeatability.COMBINATIONS if combination not in repeatability.CI]


@pytest.mark.parametrize("solver, linear_solver", REST, ids=[f"{s}-{ls}" for s, ls in REST])
def test_same_fit_twenty_times_is_bit_identical_rest(solver, linear_solver):
    repeatability.check_bit_identical(solver, linear_solver)
