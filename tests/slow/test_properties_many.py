"""The slow variant of tests/test_properties.py and tests/test_hard_cases.py (see tests/slow/conftest.py).

* 2000 hypothesis examples of forward values and gradients at parameter edges;
* 200 hypothesis examples of default-pipeline fits of random one-light scenes near their edges;
* 500 hypothesis examples of rasterization from arbitrary cameras (inside the object, far, wide);
* the whole hard-case catalogue in float64 (the default run has two float64 rows).

Same strategies and checks as the default tests, only more of them.
"""

from __future__ import annotations

import pytest
import test_hard_cases as catalogue  # a module, so that its tests are not collected twice
from hypothesis import given, settings
from test_properties import (
    ALL_STRUCTURES,
    camera_cases,
    check_fit,
    check_forward,
    check_rasterize,
    fit_cases,
    forward_cases,
)

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::DeprecationWarning")]

FORWARD_EXAMPLES = 2000
FIT_EXAMPLES = 200
RASTER_EXAMPLES = 500


@settings(max_examples=FORWARD_EXAMPLES)
@given(forward_cases(structures=ALL_STRUCTURES))
def test_forward_values_and_gradients_finite_many(case):
    check_forward(case)


@settings(max_examples=FIT_EXAMPLES)
@given(fit_cases())
def test_fit_finite_many(case):
    check_fit(case)


@settings(max_examples=RASTER_EXAMPLES)
@given(camera_cases())
def test_rasterize_any_camera_finite_many(camera):
    check_rasterize(camera)


@pytest.mark.parametrize("case", catalogue.CASES, ids=[case.id for case in catalogue.CASES])
def test_hard_case_float64(case):
    catalogue.test_forward_and_gradients_finite(case, "float64")
    catalogue.test_fit_terminates_flags_and_errors(case, "float64")
