"""The bias the shadow effect removes: the shadowed two-object capture of tests/test_shadow_fit.py fitted
without cast shadows lands many standard errors off with an inadequate chi-square; with them it does not.
(Figures at 64 px: benchmarks/results/shadows_cpu.md.)"""

from __future__ import annotations

import numpy as np
import pytest
import test_shadow_fit as shadowed  # a module, so that its tests are not collected twice

import lightfit as lf

pytestmark = pytest.mark.slow


def test_without_shadows_the_fit_is_biased():
    with_effect, synth = shadowed.fit(None, size=64)
    without, _ = shadowed.fit(False, size=64)
    truth = synth.rig.lights[0].direction
    error_on = lf.angle_between_deg(with_effect.rig.lights[0].direction, truth)
    error_off = lf.angle_between_deg(without.rig.lights[0].direction, truth)
    assert error_on < 3.0 * with_effect.direction_std_deg[0]
    assert error_off > 10.0 * without.direction_std_deg[0], (error_off, without.direction_std_deg)
    assert without.reduced_chi2 > 3.0 and with_effect.reduced_chi2 < 1.5
    assert np.isfinite(error_off)
