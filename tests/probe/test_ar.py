"""AR(N) Yule-Walker: recovers known coefficients, equals statsmodels to 1e-8, fitted models are stable."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter
from statsmodels.regression.linear_model import yule_walker

from probe import arjit
from probe.ar import ARSpec, IncrementalYuleWalker, YuleWalkerKernel, autocovariance, levinson_durbin, select_order


def _path(inc: IncrementalYuleWalker, jit: bool) -> None:
    """Run ``inc`` on the compiled refit (probe.arjit) or the numpy path."""
    if jit and arjit.kernel() is None:
        pytest.skip("numba switched off (WAVETELEOP_JIT=0)")
    inc.use_jit = jit


def simulate(coef, n, seed, mean=0.0, burn=500):
    # x[t] = sum a_i x[t-i] + w[t] (eq. 2) is the all-pole filter 1 / (1 - sum a_i z^-i) applied to w.
    w = np.random.default_rng(seed).normal(size=n + burn)
    x = lfilter([1.0], np.concatenate(([1.0], -np.asarray(coef, float))), w)
    return x[burn:] + mean


@pytest.mark.parametrize(
    "coef, tol",
    [
        ([0.6, -0.3], 0.02),  # YW standard error ~ 1/sqrt(n) = 0.005 at n = 40k
        ([0.5, -0.2, 0.1, 0.05, -0.1], 0.02),
    ],
)
def test_recovers_synthetic_coefficients(coef, tol):
    x = simulate(np.array(coef), 40_000, seed=len(coef), mean=150.0)
    fit = ARSpec(order=len(coef)).fit(x)
    np.testing.assert_allclose(fit.coef, coef, atol=tol)
    assert fit.sigma2 == pytest.approx(1.0, rel=0.03)
    assert fit.mean == pytest.approx(150.0, abs=0.2)
    assert fit.stable and np.all(np.abs(fit.poles()) < 1)


def test_equals_statsmodels_mle_on_real_like_windows():
    rng = np.random.default_rng(0)
    for trial in range(20):
        n = int(rng.integers(30, 400))
        x = 150 + np.cumsum(rng.normal(size=n)) * 0.3 + rng.standard_t(3, size=n)
        order = int(rng.integers(1, min(25, n - 1)))
        for demean in (True, False):
            fit = ARSpec(order, demean).fit(x)
            rho, sigma = yule_walker(x, order, method="mle", demean=demean, result_object=True)[:2]
            np.testing.assert_allclose(fit.coef, rho, atol=1e-8, rtol=0)
            assert np.sqrt(fit.sigma2) == pytest.approx(sigma, abs=1e-8)
            assert fit.stable, (trial, order)
        a, k, s2, m = YuleWalkerKernel(order, 400).fit(x)
        np.testing.assert_allclose(a, ARSpec(order).fit(x).coef, atol=1e-12, rtol=0)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 5000.0), min_size=30, max_size=300), st.integers(1, 24))
def test_fit_is_stable_and_matches_statsmodels_on_arbitrary_data(values, order):
    x = np.array(values)
    fit = ARSpec(order).fit(x)
    assert fit.stable or not np.any(fit.coef)  # constant windows give all-zero coefficients
    if np.var(x) > 1e-6 * max(1.0, np.mean(x) ** 2):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rho, _ = yule_walker(x, order, method="mle", result_object=True)[:2]
        np.testing.assert_allclose(fit.coef, rho, atol=1e-8 * max(1.0, np.abs(rho).max()), rtol=0)


def test_own_levinson_equals_scipy_path_and_gives_all_orders():
    x = simulate(np.array([0.7, -0.2]), 3000, seed=3)
    r, _ = autocovariance(x, 24)
    a, s2, k = levinson_durbin(r, 24)
    fit = ARSpec(24).fit(x)
    np.testing.assert_allclose(a, fit.coef, atol=1e-12)
    np.testing.assert_allclose(k, fit.reflection, atol=1e-12)
    assert s2[-1] == pytest.approx(fit.sigma2, rel=1e-12)
    assert np.all(np.diff(s2) <= 1e-12)  # innovation variance never grows with the order
    assert select_order(x, 24, "bic") == 2


def test_forecast_iterates_equation_2():
    fit = ARSpec(2).fit(simulate(np.array([0.6, -0.3]), 5000, seed=9, mean=100))
    hist = np.array([100.0, 104.0, 98.0])
    a1, a2 = fit.coef
    m = fit.mean
    f1 = m + a1 * (98 - m) + a2 * (104 - m)
    f2 = m + a1 * (f1 - m) + a2 * (98 - m)
    np.testing.assert_allclose(fit.forecast(hist, 2), [f1, f2], rtol=1e-12)


def test_constant_and_bad_input():
    fit = ARSpec(4).fit(np.full(50, 7.0))
    assert fit.stable and not np.any(fit.coef) and fit.forecast(np.full(10, 7.0), 3).tolist() == [7.0] * 3
    with pytest.raises(ValueError):
        ARSpec(0)
    with pytest.raises(ValueError):
        ARSpec(4).fit(np.arange(4.0))
    with pytest.raises(ValueError):
        ARSpec(2).fit(np.array([1.0, np.nan, 2, 3, 4, 5]))
    with pytest.raises(ValueError):
        fit.forecast(np.arange(2.0))


def _yw_ref(w, order, demean):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return yule_walker(w, order, method="mle", demean=demean, result_object=True)[:2]


@pytest.mark.parametrize("order, window", [(24, 256), (8, 255), (3, 10), (1, 3)])
@pytest.mark.parametrize("demean", [True, False])
@pytest.mark.parametrize("jit", [True, False], ids=["compiled", "numpy"])
def test_incremental_equals_statsmodels_sample_by_sample(order, window, demean, jit):
    # a level shift, spikes of 2 s and revisions of the newest value: the sums stay exact to 1e-10
    rng = np.random.default_rng(order + window)
    x = 100 + np.cumsum(rng.normal(size=1200)) * 0.3 + rng.standard_t(3, size=1200)
    x[600:] += 40
    x[::97] += 2000
    inc = IncrementalYuleWalker(order, window, demean)
    _path(inc, jit)
    worst = 0.0
    for i, v in enumerate(x):
        inc.push(v)
        if i % 7 == 3:
            inc.revise_last(v + rng.normal() * 50)
        if inc.n > order and i % 3 == 0:
            a, k, s2, mean = inc.fit()
            w = inc.values()
            assert w.shape[0] == min(i + 1, window)
            rho, sigma = _yw_ref(w, order, demean)
            worst = max(worst, float(np.max(np.abs(a - rho))))
            assert np.sqrt(s2) == pytest.approx(sigma, rel=1e-9, abs=1e-9)
            ac, stable, s2c, meanc = inc.fit_checked()  # the Cholesky solve: same fit, stability flag
            worst = max(worst, float(np.max(np.abs(ac - rho))))
            assert stable == bool(np.all(np.abs(k) < 1.0))
            assert np.sqrt(s2c) == pytest.approx(sigma, rel=1e-9, abs=1e-9) and meanc == mean
            assert mean == pytest.approx(w.mean() if demean else 0.0, abs=1e-9)
            r, _ = inc.autocovariance()
            np.testing.assert_allclose(r, autocovariance(w, order, demean)[0], rtol=1e-10, atol=1e-12)
    assert worst < 1e-10
    assert inc.recomputes >= len(x) // window  # the periodic exact recomputation ran


@pytest.mark.parametrize("demean", [True, False])
@pytest.mark.parametrize("jit", [True, False], ids=["compiled", "numpy"])
def test_incremental_stays_exact_over_a_long_stream_with_irregular_fits(demean, jit):
    # 60k samples (~4 h at 4 Hz): a drifting level, bursts, 100 s spikes, revisions; fits at irregular
    # gaps of 1..300 samples, so the lazy update folds in anything from one value to the most it may
    # (W - N) and the buffer wraps many times. Checked against statsmodels on the exact window.
    order, window = 24, 256
    rng = np.random.default_rng(7)
    n = 60_000
    x = 200 + 50 * np.sin(np.arange(n) / 3000) + np.cumsum(rng.normal(size=n)) * 0.05
    x += rng.standard_t(2, size=n) * 3
    x[rng.integers(0, n, 200)] += 1e5  # 100 s timeouts: their squares dwarf the jitter's
    inc = IncrementalYuleWalker(order, window, demean)
    _path(inc, jit)
    worst, checks, gap = 0.0, 0, 1
    for v in x:
        inc.push(v)
        if rng.random() < 0.05:
            inc.revise_last(v + rng.normal() * 20)
        gap -= 1
        if gap == 0 and inc.n > order:
            gap = int(rng.integers(1, 300))
            a, stable, s2, _ = inc.fit_checked()
            if checks % 4 == 0:  # statsmodels is the slow side: every 4th fit
                rho, sigma = _yw_ref(inc.values(), order, demean)
                worst = max(worst, float(np.max(np.abs(a - rho))))
                assert np.sqrt(s2) == pytest.approx(sigma, rel=1e-9)
            checks += 1
        elif gap == 0:
            gap = 1
    assert checks > 300 and worst < 1e-10, (checks, worst)


def test_lazy_update_equals_a_fit_after_every_sample():
    # folding b pending values in at once is the same arithmetic as b single updates
    rng = np.random.default_rng(3)
    x = 50 + np.cumsum(rng.normal(size=3000))
    x[::131] += 800
    for order, window in ((8, 256), (24, 256), (3, 6)):
        a1, a2 = IncrementalYuleWalker(order, window), IncrementalYuleWalker(order, window)
        for i, v in enumerate(x):
            a1.push(v)
            a2.push(v)
            if a1.n > order:
                c1 = a1.fit_checked()[0]
                if i % 5 == 0:
                    np.testing.assert_allclose(a2.fit_checked()[0], c1, atol=1e-11, rtol=0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 5000.0), min_size=30, max_size=200), st.integers(1, 12), st.integers(14, 60),
       st.booleans())
def test_incremental_matches_the_batch_fit_on_arbitrary_data(values, order, window, jit):
    x = np.array(values)
    inc = IncrementalYuleWalker(order, window)
    inc.use_jit = jit
    for v in x:
        inc.push(v)
    w = x[-window:]
    a, k, s2, mean = inc.fit()
    ref = ARSpec(order).fit(w)
    ac, stable, _, _ = inc.fit_checked()
    if np.var(w) > 1e-6 * max(1.0, np.mean(w) ** 2):
        np.testing.assert_allclose(a, ref.coef, atol=1e-9 * max(1.0, np.abs(ref.coef).max()), rtol=0)
        np.testing.assert_allclose(ac, ref.coef, atol=1e-9 * max(1.0, np.abs(ref.coef).max()), rtol=0)
        assert stable == ref.stable
    else:  # (near-)constant window: no correlation to model
        assert np.all(np.isfinite(a)) and np.all(np.isfinite(ac))


def test_incremental_rejects_bad_use():
    with pytest.raises(ValueError):
        IncrementalYuleWalker(0, 10)
    with pytest.raises(ValueError):
        IncrementalYuleWalker(5, 6)
    inc = IncrementalYuleWalker(3, 10)
    with pytest.raises(ValueError):
        inc.revise_last(1.0)
    for v in (1.0, 2.0, 3.0):
        inc.push(v)
    with pytest.raises(ValueError):
        inc.fit()  # not more than `order` values yet
    inc.push(7.0)
    for _ in range(20):
        inc.push(5.0)
    a, k, s2, m = inc.fit()  # constant window
    assert not np.any(a) and s2 == 0.0 and m == pytest.approx(5.0)

