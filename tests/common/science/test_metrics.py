"""common.science.metrics: the objective (the reference costs 1), the force bound of divergence, and the
verdict's thresholds are the ones the simulator applies."""

from __future__ import annotations

import numpy as np
import pytest

from common.science.metrics import COST_KEYS, StabilityBounds, VerdictRule, normalised_cost
from common.science.sim import default_scenario, simulate

REF = {"pos_rms": 0.02, "F_rms": 1.5, "xdot_rms": 0.08}


def test_the_reference_costs_one_and_each_metric_weighs_a_third():
    assert COST_KEYS == ("pos_rms", "F_rms", "xdot_rms")
    assert normalised_cost(REF, REF) == pytest.approx(1.0)
    assert normalised_cost({**REF, "pos_rms": 0.04}, REF) == pytest.approx(4 / 3)
    assert normalised_cost({k: v / 2 for k, v in REF.items()}, REF) == pytest.approx(0.5)
    # configurations x cells broadcast against one reference
    m = {k: np.outer([1.0, 2.0, 3.0], [v, v]) for k, v in REF.items()}
    assert np.allclose(normalised_cost(m, REF), [[1, 1], [2, 2], [3, 3]])
    assert np.isfinite(normalised_cost(REF, {k: 0.0 for k in REF}))  # a zero reference does not divide by 0


def test_force_limit():
    b = StabilityBounds()
    assert b.force_limit(2.0) == 41.0 and np.allclose(b.force_limit(np.array([-2.0, 0.0])), [41.0, 1.0])


def run(**kw):
    return simulate(default_scenario(duration=4.0), record=False, **kw)[0]


def test_the_simulator_judges_by_these_thresholds():
    assert run().stable and run().verdict.startswith("stable")
    r = run(rule=VerdictRule(min_rtts=1e6))
    assert not r.stable and r.verdict.startswith("inconclusive: 2 s evaluated < 1e+06 RTTs")
    r = run(bounds=StabilityBounds(force_factor=0.0, force_abs=0.5))  # a 2 N push exceeds a 0.5 N bound
    assert not r.stable and r.verdict.startswith("unstable: state diverged") and "0.5 N" in r.verdict
    r = run(rule=VerdictRule(power_w=-1.0, fluct_j=0.0, wander_k=0.0))  # demand -1 W: nothing passes
    assert not r.stable and r.verdict.startswith("unstable: sustained active power")
