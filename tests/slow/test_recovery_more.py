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
