"""The solvers tests/test_fit.py leaves out of the default run: Gauss-Newton and Dogleg reach LM's optimum."""

from __future__ import annotations

import pytest
import test_fit as fit  # a module, so that its tests are not collected twice
import trimesh

import lightfit as lf

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("solver", ["gn", "dogleg"])
def test_solvers_reach_the_lm_solution_rest(solver):
    sphere = lf.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=4, radius=1.0))
    fit.test_solvers_reach_the_lm_solution(sphere, solver)
