"""The slow tier: long property sweeps and the float64 hard-case catalogue, excluded from the default run.

Every test here is marked ``slow`` and skipped unless the run asks for it::

    python -m pytest -m slow tests/slow        # or: LIGHTFIT_SLOW=1 python -m pytest tests/slow

so the default ``python -m pytest -q`` (CI) collects these files but runs none of them (they show as skipped
with this reason). Results of the last full run are in benchmarks/results/hard_cases_slow.md.
"""

from __future__ import annotations

import os

import pytest


def slow_enabled(config) -> bool:
    """``-m`` selects slow tests (``-m slow``, not ``-m "not slow"``), or ``LIGHTFIT_SLOW=1``."""
    expression = (config.getoption("markexpr") or "").replace(" ", "")
    return os.environ.get("LIGHTFIT_SLOW") == "1" or ("slow" in expression and "notslow" not in expression)


def pytest_runtest_setup(item):
    if not slow_enabled(item.config):
        pytest.skip("slow tier: run with `-m slow` or LIGHTFIT_SLOW=1")
