"""Causal evaluation: metrics by hand, causality, common scored set, horizon."""

from __future__ import annotations

import math

import numpy as np
import pytest

from probe.evaluate import evaluate, evaluate_upper, run_forecasts, score
from probe.predictors import make_predictor


def test_score_by_hand():
    m = np.array([100.0, 100.0, 50.0, math.nan, 10.0])
    f = np.array([110.0, 70.0, 50.0, 20.0, math.nan])
    s = score(m, f)  # scored: errors 10, 30, 0 on 100, 100, 50
    assert s.samples == 3
    assert s.mae == pytest.approx(40 / 3)
    assert s.rmse == pytest.approx(math.sqrt(1000 / 3))
    assert s.mape == pytest.approx(100 * (0.1 + 0.3 + 0) / 3)
    assert s.within20 == pytest.approx(200 / 3)
    assert s.p95 == pytest.approx(np.percentile([10, 30, 0], 95))


def test_forecasts_are_causal_and_shifted_by_horizon():
    x = np.array([1.0, 2.0, 3.0, math.nan, 5.0, 6.0])
    fc = run_forecasts(x, [make_predictor("last")], horizon=1)[0]
    # The forecast for i is the last value received before i: a lost sample leaves it unchanged.
    assert np.isnan(fc[0]) and fc[1:].tolist() == [1.0, 2.0, 3.0, 3.0, 5.0]
    fc2 = run_forecasts(x, [make_predictor("last")], horizon=2)[0]
    assert np.isnan(fc2[:2]).all() and fc2[2:].tolist() == [1.0, 2.0, 3.0, 3.0]


def test_future_values_do_not_change_past_forecasts():
    rng = np.random.default_rng(0)
    x = 100 + rng.normal(size=400)
    y = x.copy()
    y[300:] += 50
    p = [make_predictor(n) for n in ("ar24", "adaptive", "srtt")]
    q = [make_predictor(n) for n in ("ar24", "adaptive", "srtt")]
    a, b = run_forecasts(x, p), run_forecasts(y, q)
    np.testing.assert_array_equal(a[:, :301], b[:, :301])


def test_all_predictors_scored_on_the_same_samples():
    rng = np.random.default_rng(1)
    x = 100 + rng.normal(size=300)
    x[[10, 200]] = math.nan
    res, fc, mask = evaluate(x, [make_predictor("last"), make_predictor("ar24")])
    assert res["last"].samples == res["ar24"].samples == int(mask.sum())
    # every predictor forecasts from the first sample on (AR: the last value until its first fit)
    assert not mask[0] and mask[1:10].all() and not mask[10] and not mask[200] and mask[201]
    res, _, up, _ = evaluate_upper(x, [make_predictor("last"), make_predictor("jump-ar")])
    assert 0.9 < res["jump-ar"].coverage95 < 1.0 and res["jump-ar"].width95 > 0
    covered = np.mean((x <= up[1])[mask])
    assert res["jump-ar"].coverage95 == pytest.approx(covered)
