"""The compiled refit (probe.arjit): present, switchable, equal to the numpy path, and it hands what it
cannot decide (unstable, singular, constant windows) back to that path. Equality with statsmodels on
both paths: tests/probe/test_ar.py."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from probe import arjit
from probe.ar import IncrementalYuleWalker
from probe.predictors import PREDICTOR_NAMES, make_predictor

COMPILED = arjit.kernel() is not None


def test_compiled_refit_is_there_unless_switched_off():
    # numba is a dependency: a missing or broken kernel must fail here, not silently cost 10x
    if os.environ.get("WAVETELEOP_JIT", "1") == "0":
        assert not COMPILED and not IncrementalYuleWalker(3, 10).use_jit
    else:
        assert COMPILED and IncrementalYuleWalker(3, 10).use_jit
    assert not IncrementalYuleWalker(3, 10, compiled=False).use_jit


def test_switching_the_compiler_off_in_the_environment_takes_the_numpy_path():
    code = "from probe import arjit, ar; print(arjit.kernel() is None, ar.IncrementalYuleWalker(3, 10).use_jit)"
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "WAVETELEOP_JIT": "0"},
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "False"]


@pytest.mark.parametrize("name", PREDICTOR_NAMES)
def test_predictors_without_the_compiler_keep_numba_out_of_the_process(name):
    # what the master daemon does (probe.compiled_ar = false): +110 MB of LLVM for 20 fits a second
    code = (f"import sys; from probe.predictors import make_predictor; p = make_predictor({name!r}, compiled=False)\n"
            "for i in range(600): p.update(50.0 + (i * 7919) % 13)\n"
            "print('numba' in sys.modules, p.forecast(1) > 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True"]


@pytest.mark.skipif(not COMPILED, reason="numba switched off (WAVETELEOP_JIT=0)")
@pytest.mark.parametrize("name", PREDICTOR_NAMES)
def test_every_predictor_forecasts_the_same_compiled_or_not(name):
    rng = np.random.default_rng(5)
    x = 60 + np.cumsum(rng.normal(size=1500)) * 0.3 + rng.standard_t(3, size=1500)
    x[700:] += 25
    x[::89] += 400
    pc, pn = make_predictor(name), make_predictor(name, compiled=False)
    for v in x:
        pc.update(v)
        pn.update(v)
        assert pc.forecast(1) == pytest.approx(pn.forecast(1), rel=1e-9, abs=1e-9)
        assert pc.forecast_upper(0.95) == pytest.approx(pn.forecast_upper(0.95), rel=1e-9, abs=1e-9)


@pytest.mark.skipif(not COMPILED, reason="numba switched off (WAVETELEOP_JIT=0)")
@pytest.mark.parametrize("demean", [True, False])
def test_compiled_and_numpy_paths_agree_to_rounding(demean):
    # the same stream through both paths, fitted at the same samples (so both fold the same pending
    # values and re-anchor at the same points): equal to rounding, and the compiled one is really used
    # (without demeaning, the differences of a path, as JumpAR fits: a level of 80 undemeaned would make
    # R near-singular, where even the numpy path is 2.5e-10 from statsmodels)
    rng = np.random.default_rng(11)
    x = 80 + np.cumsum(rng.normal(size=5001)) * 0.2 + rng.standard_t(3, size=5001)
    x[rng.integers(0, 5001, 40)] += 5e4
    x = x[1:] if demean else np.diff(x)
    c, n = IncrementalYuleWalker(24, 256, demean), IncrementalYuleWalker(24, 256, demean)
    n.use_jit = False
    calls = 0
    real = c._kernel

    def counting(*a):
        nonlocal calls
        calls += 1
        return real(*a)

    c._kernel = counting
    for i, v in enumerate(x):
        c.push(v)
        n.push(v)
        if c.n > 24 and i % 3 == 0:
            ac, kc, s2c, mc = c.fit()
            an, kn, s2n, mn = n.fit()
            np.testing.assert_allclose(ac, an, atol=1e-11, rtol=0)
            np.testing.assert_allclose(kc, kn, atol=1e-11, rtol=0)
            assert s2c == pytest.approx(s2n, rel=1e-9) and mc == pytest.approx(mn, rel=1e-12, abs=1e-12)
    assert calls > 1000
    assert c.recomputes == n.recomputes  # the rounding guard fires at the same samples


@pytest.mark.skipif(not COMPILED, reason="numba switched off (WAVETELEOP_JIT=0)")
def test_compiled_refit_leaves_unstable_and_constant_windows_to_the_numpy_path():
    # lag sums of no real window (r1 > r0): the recursion leaves the unit circle, the kernel says so,
    # and the answer is the numpy path's, with the instability reported
    def crafted(jit):
        inc = IncrementalYuleWalker(2, 10, demean=False)
        inc.use_jit = jit
        for v in (1.0, 2.0, 3.0, 4.0):
            inc.push(v)
        inc._sync()
        inc._S[:] = [1.0, 2.0, 0.5]
        inc._mag = 0.0
        return inc

    p, a, k = 2, np.empty(2), np.empty(2)
    inc = crafted(True)
    status = arjit.kernel()(inc._buf, inc._cs, inc._S, inc._rn, a, k, inc._e0, inc._end, inc._s0, inc.n, False,
                         inc._cum, 0.0)[0]
    assert status == arjit.FALLBACK and p == 2
    for got, want in zip(crafted(True).fit(), crafted(False).fit(), strict=True):
        np.testing.assert_array_equal(got, want)
    ac, stable, _, _ = crafted(True).fit_checked()
    assert not stable and np.array_equal(ac, crafted(False).fit_checked()[0])
    const = IncrementalYuleWalker(3, 10)
    for _ in range(12):
        const.push(5.0)
    a, k, s2, m = const.fit()
    assert not np.any(a) and s2 == 0.0 and m == pytest.approx(5.0)


def test_the_kernel_as_plain_python_is_the_compiled_one():
    # the same function body runs uncompiled: equal results (what numba compiles is what is tested here)
    rng = np.random.default_rng(2)
    inc = IncrementalYuleWalker(6, 40, compiled=False)
    for v in 30 + rng.normal(size=37):
        inc.push(v)
    inc._sync()
    for v in 30 + rng.normal(size=9):  # pending values for the fold
        inc.push(v)
    outs = []
    for fn in [arjit._refit] + ([arjit.kernel()] if COMPILED else []):
        S, rn, a, k = inc._S.copy(), np.zeros(7), np.zeros(6), np.zeros(6)
        got = fn(inc._buf, inc._cs, S, rn, a, k, inc._e0, inc._end, inc._s0, inc.n, True, inc._cum, inc._mag)
        outs.append((got, a, k))
    assert outs[0][0][0] == arjit.OK
    want = IncrementalYuleWalker(6, 40, compiled=False)
    for v in inc.values():
        want.push(v)
    np.testing.assert_allclose(outs[0][1], want.fit()[0], atol=1e-12)
    for got, a, k in outs[1:]:
        assert got[0] == outs[0][0][0] and got[2] == pytest.approx(outs[0][0][2], rel=1e-12)
        np.testing.assert_allclose(a, outs[0][1], atol=1e-13)
        np.testing.assert_allclose(k, outs[0][2], atol=1e-13)


@pytest.mark.skipif(not COMPILED, reason="numba switched off (WAVETELEOP_JIT=0)")
def test_no_writable_cache_compiles_for_the_process_and_a_broken_numba_means_the_numpy_path(monkeypatch):
    import numba

    real = numba.njit

    def no_cache(*a, **kw):
        if kw.get("cache"):
            raise RuntimeError("cannot cache function '_refit': no locator available")
        return real(*a, **kw)

    monkeypatch.setattr(numba, "njit", no_cache)
    fn = arjit.kernel.__wrapped__()
    assert fn is not None and hasattr(fn, "signatures") and len(fn.signatures) == 1

    def broken(*a, **kw):
        raise TypeError("numba broke")

    monkeypatch.setattr(numba, "njit", broken)
    assert arjit.kernel.__wrapped__() is None
