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
    before = p.forecast(1), p.forecast(3), p.forecast_upper(0.95)
    for bad in (math.nan, math.inf, -1.0, 1e300, None, "x"):
        p.update(bad)
    assert (p.forecast(1), p.forecast(3), p.forecast_upper(0.95)) == before
    assert p.lost == 6 and p.ready


def test_ar_fitted_after_warmup_last_value_before_and_tracks_an_ar_process():
    p = make_predictor("ar24")
    assert p.spec.warmup == 50 and math.isnan(p.forecast()) and math.isnan(p.forecast_upper())
    rng = np.random.default_rng(1)
    x = 100 + lfilter([1.0], [1.0, -0.3], rng.normal(size=2000))
    errs, errs_last = [], []
    for i, v in enumerate(x):
        if p.fitted:
            errs.append(abs(p.forecast() - v))
            errs_last.append(abs(x[i - 1] - v))
        p.update(v)
        if i < 49:  # short sessions: the last value (and a finite bound) until the first fit
            assert p.ready and not p.fitted and p.forecast() == v and math.isfinite(p.forecast_upper())
    assert p.fitted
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


def test_forecast_upper_is_above_forecast_and_monotone_in_q():
    p = make_predictor("ar24")
    rng = np.random.default_rng(3)
    for v in 100 + rng.normal(size=300):
        p.update(v)
    assert p.forecast_upper(0.95) > p.forecast() > 95
    qs = [0.6, 0.93, 0.975, 0.995, 0.999]  # interpolated levels are monotone
    ups = [p.forecast_upper(q) for q in qs]
    assert ups == sorted(ups)
    assert p.forecast_upper(0.95, h=4) > p.forecast_upper(0.95, h=1) - 1.0
    with pytest.raises(ValueError):
        p.forecast_upper(1.5)


@pytest.mark.parametrize("name", PREDICTOR_NAMES)
@pytest.mark.parametrize("noise", ["gauss", "heavy", "bursts"])
def test_upper_bound_is_calibrated(name, noise):
    # the quantile tracker's guarantee: the long-run miss rate is 1 - q whatever the errors look like
    rng = np.random.default_rng(7)
    n = 4000
    if noise == "gauss":
        x = 50 + 2 * rng.normal(size=n)
    elif noise == "heavy":
        x = 50 + 2 * rng.standard_t(1.5, size=n).clip(-40, 400)
    else:  # level shifts and bursts that ramp up and drain
        x = 40 + np.repeat(rng.uniform(0, 100, n // 200), 200) + rng.normal(size=n)
        for s in range(100, n, 333):
            x[s : s + 30] += np.concatenate((np.linspace(0, 500, 15), np.linspace(500, 0, 15)))
    x = np.maximum(x, 1.0)
    p = make_predictor(name)
    hits = {0.9: 0, 0.95: 0, 0.99: 0}
    for v in x:
        if p.ready:
            for q in hits:
                hits[q] += v <= p.forecast_upper(q)
        p.update(v)
    # srtt+4var is biased high by design: its z starts far from the truth and takes ~1000 samples to get there
    tol = 0.025 if name == "srtt+4var" else 0.015
    for q in (0.9, 0.95):
        assert abs(hits[q] / (n - 1) - q) < tol, (q, hits[q] / (n - 1))
    # 0.99 after 30-sample bursts of 500 ms: the smoothers lag, and the tracker needs several misses a burst
    assert abs(hits[0.99] / (n - 1) - 0.99) < (0.03 if noise == "bursts" else tol)


@pytest.mark.parametrize("name", PREDICTOR_NAMES)
def test_useful_from_the_first_sample(name):
    p = make_predictor(name)
    assert math.isnan(p.forecast()) and math.isnan(p.forecast_upper())
    p.update(math.nan)
    p.update(42.0)
    point = name != "srtt+4var"  # an upper forecast by design (SRTT + 4 RTTVAR = 3 R at first)
    assert p.forecast() == pytest.approx(42.0 if point else 126.0, rel=0.2)
    assert p.forecast_upper() > p.forecast()
    for v in (44.0, 43.0, 41.0, 45.0):
        p.update(v)
    assert 38 < p.forecast() < (48 if point else 100) and math.isfinite(p.forecast_upper(0.99))


def _mae(name, x):
    p = make_predictor(name)
    e = []
    for v in x:
        if p.ready and np.isfinite(v):
            e.append(abs(p.forecast() - v))
        p.update(v)
    return float(np.mean(e))


def test_jump_ar_follows_level_shifts_like_last_value_and_learns_to_ignore_spikes():
    rng = np.random.default_rng(11)
    # handover-like steps between two levels with AR(1) jitter: every step persists
    levels = np.repeat(np.where(np.arange(60) % 2, 200.0, 40.0), 40)
    jit = lfilter([1.0], [1.0, -0.8], rng.normal(0, 2, levels.size))
    steps = levels + jit
    assert _mae("jump-ar", steps) < 1.03 * _mae("last", steps) and _mae("jump-ar", steps) < 0.5 * _mae("srtt", steps)
    assert _mae("jump-ar", steps) < 0.8 * _mae("ar-diff", steps)  # the old rule ignored a step's first sample
    # isolated spikes on a flat path: they always return, so after a few the gate ignores them
    flat = 80 + rng.normal(0, 0.5, 3000)
    flat[rng.choice(np.arange(10, 3000), 60, replace=False)] += rng.uniform(50, 300, 60)
    p = make_predictor("jump-ar")
    for v in flat:
        p.update(v)
    assert p.p_stay(up=True) < 0.3 and p.jumps >= 50
    assert _mae("jump-ar", flat) < 0.7 * _mae("last", flat)


def test_jump_ar_extrapolates_ramps():
    # bufferbloat: the RTT ramps up over 40 samples and drains; the AR on differences learns the slope
    ramp = np.concatenate([np.linspace(50, 650, 40), np.full(20, 650), np.linspace(650, 50, 40), np.full(60, 50)])
    x = np.tile(ramp, 10) + np.random.default_rng(2).normal(0, 1, ramp.size * 10)
    assert _mae("jump-ar", x) < 0.8 * _mae("last", x)


@pytest.mark.parametrize("name", ["adaptive", DEFAULT_PREDICTOR])
def test_default_follows_a_level_shift(name):
    assert DEFAULT_PREDICTOR in PREDICTOR_NAMES and "adaptive" in PREDICTOR_NAMES
    p = make_predictor(name)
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
    bads = ({"order": 0}, {"refit_every": 0}, {"outliers": "drop"}, {"clip_mads": -1}, {"min_samples": 3},
            {"band_every": 0})
    for bad in bads:
        with pytest.raises(ValueError):
            make_predictor("ar24", **bad)
    for bad in ({"window": 10}, {"jump": 0}, {"follow": (0.7, 0.2)}, {"prior_up": (1.0, 0.0)}, {"refit_every": 0}):
        with pytest.raises(ValueError):
            make_predictor("jump-ar", **bad)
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
        small = {"order": 4, "window": 40} if name in ("ar24", "ar-diff", "jump-ar") else {}
        p = make_predictor(name, **small)
        for v in values:
            p.update(v)
        assert p.ready == any(math.isfinite(v) and v >= 0 for v in values)
        for h in (1, 3):
            f, u = p.forecast(h), p.forecast_upper(0.95, h)
            assert (math.isfinite(f) and math.isfinite(u)) if p.ready else (math.isnan(f) and math.isnan(u))
        p.update("garbage")  # not even a number: counted as lost
