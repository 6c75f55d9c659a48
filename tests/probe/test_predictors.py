"""Rolling predictors: RFC 6298 by hand, loss policy, outliers, the factory, the adaptive default."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from probe.predictors import DEFAULT_PREDICTOR, PREDICTOR_NAMES, make_predictor


def test_rfc6298_hand_computed():
    p, q = make_predictor("srtt"), make_predictor("srtt+4var")
    assert math.isnan(p.forecast()) and not p.ready
    # R = 100: SRTT = 100, RTTVAR = 50.  R = 120: RTTVAR = .75*50 + .25*20 = 42.5, SRTT = 102.5.
    # R = 80: RTTVAR = .75*42.5 + .25*22.5 = 37.5, SRTT = .875*102.5 + .125*80 = 99.6875.
    expected = [(100.0, 300.0), (102.5, 272.5), (99.6875, 249.6875)]
    for r, (s, s4) in zip((100.0, 120.0, 80.0), expected, strict=True):
        p.update(r)
        q.update(r)
        assert p.forecast() == pytest.approx(s, abs=1e-12)
        assert q.forecast() == pytest.approx(s4, abs=1e-12)


def test_baselines():
    last, mean, med = make_predictor("last"), make_predictor("moving-mean", window=3), make_predictor(
        "moving-median", window=3)
    for r in (10.0, 20.0, 90.0, 30.0):
        for p in (last, mean, med):
            p.update(r)
    assert last.forecast() == 30.0 and last.forecast(5) == 30.0
    assert mean.forecast() == pytest.approx(140 / 3)
    assert med.forecast() == 30.0


@pytest.mark.parametrize("name", PREDICTOR_NAMES)
def test_lost_samples_are_skipped(name):
    p = make_predictor(name)
    x = 50 + 5 * np.sin(np.arange(200) / 5)
    for v in x:
        p.update(v)
    before = p.forecast(1), p.forecast(3)
    for bad in (math.nan, math.inf, -1.0):
        p.update(bad)
    assert (p.forecast(1), p.forecast(3)) == before
    assert p.lost == 3 and p.ready


def test_ar_ready_after_warmup_and_tracks_an_ar_process():
    p = make_predictor("ar24")
    assert p.spec.warmup == 50
    rng = np.random.default_rng(1)
    x = 100 + lfilter([1.0], [1.0, -0.3], rng.normal(size=2000))
    errs, errs_last = [], []
    for i, v in enumerate(x):
        if p.ready:
            errs.append(abs(p.forecast() - v))
            errs_last.append(abs(x[i - 1] - v))
        p.update(v)
        if i < 49:
            assert not p.ready and math.isnan(p.forecast())
    assert p.ready
    # AR(1), a = 0.3: optimal one-step error sd 1, last value's sd sqrt(2 / (1 + a)) = 1.24 (ratio 0.81).
    assert np.mean(errs) < 0.9 * np.mean(errs_last)
    assert p.refits == 2000 - 49


def test_outliers_do_not_wreck_the_ar_fit():
    rng = np.random.default_rng(2)
    x = 100 + lfilter([1.0], [1.0, -0.7], rng.normal(size=600))
    spiky = x.copy()
    spiky[300:600:25] = 3000.0  # timeouts / multi-second spikes
    clean, robust, naive = make_predictor("ar24"), make_predictor("ar24"), make_predictor("ar24", clip_mads=0)
    for a, b in zip(x, spiky, strict=True):
        clean.update(a)
        robust.update(b)
        naive.update(b)
    # A few spikes leave the robust coefficients close to the clean fit; unclipped they do not.
    assert np.max(np.abs(robust.coef - clean.coef)) < 0.25
    assert np.max(np.abs(naive.coef - clean.coef)) > np.max(np.abs(robust.coef - clean.coef))
    assert abs(robust.forecast() - clean.forecast()) < 5.0


def test_forecast_upper_is_above_forecast():
    p = make_predictor("ar24")
    rng = np.random.default_rng(3)
    for v in 100 + rng.normal(size=300):
        p.update(v)
    assert p.forecast_upper(0.95) > p.forecast() > 95
    with pytest.raises(ValueError):
        p.forecast_upper(1.5)


def test_adaptive_default_follows_a_level_shift():
    assert DEFAULT_PREDICTOR in PREDICTOR_NAMES
    p = make_predictor(DEFAULT_PREDICTOR)
    for _ in range(5):
        p.update(50.0)
    assert p.ready and p.forecast() == pytest.approx(50.0)
    for _ in range(20):
        p.update(80.0)
    assert p.forecast() == pytest.approx(80.0, abs=1.0)


def test_factory_rejects_unknown_names_and_parameters():
    with pytest.raises(ValueError, match="unknown predictor"):
        make_predictor("nope")
    with pytest.raises(ValueError, match="no parameter wnidow"):
        make_predictor("ar24", wnidow=10)
    with pytest.raises(ValueError, match="window"):
        make_predictor("ar24", window=10)
    assert make_predictor("ar24", order=4, refit_every=8).spec.order == 4


def test_rolling_ar_equals_a_fresh_fit_on_its_window():
    from probe.ar import ARSpec

    rng = np.random.default_rng(4)
    x = 100 + lfilter([1.0], [1.0, -0.5, 0.2], rng.normal(size=700))
    p = make_predictor("ar24")
    for v in x:
        p.update(v)
    win = x[-256:]
    fit = ARSpec(24).fit(win)
    np.testing.assert_allclose(p.coef, fit.coef, atol=1e-10)
    for h in (1, 3):
        assert p.forecast(h) == pytest.approx(fit.forecast(win, h)[-1], abs=1e-9)
    d = make_predictor("ar-diff")
    for v in x:
        d.update(v)
    dfit = ARSpec(8, demean=False).fit(np.diff(win))
    np.testing.assert_allclose(d.coef, dfit.coef, atol=1e-10)
    assert d.forecast(2) == pytest.approx(x[-1] + dfit.forecast(np.diff(win), 2).sum(), abs=1e-9)


def test_spec_validation():
    bads = ({"order": 0}, {"refit_every": 0}, {"outliers": "drop"}, {"clip_mads": -1}, {"min_samples": 3})
    for bad in bads:
        with pytest.raises(ValueError):
            make_predictor("ar24", **bad)
    with pytest.raises(ValueError):
        make_predictor("adaptive", candidates=("adaptive",))
    with pytest.raises(ValueError):
        make_predictor("moving-mean", statistic="mode")


@settings(max_examples=40, deadline=None)
@given(st.lists(st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0]),
                          st.floats(0.0, 1e6)), min_size=1, max_size=120))
def test_predictors_survive_arbitrary_input(values):
    # Any mix of losses, negatives, zeros and values up to 1000 s: no exception, and a ready
    # predictor gives a finite forecast.
    for name in PREDICTOR_NAMES:
        small = {"order": 4, "window": 40} if name in ("ar24", "ar-diff") else {}
        p = make_predictor(name, **small)
        for v in values:
            p.update(v)
        for h in (1, 3):
            f = p.forecast(h)
            assert math.isfinite(f) if p.ready else math.isnan(f)
        p.forecast_upper(0.9)
