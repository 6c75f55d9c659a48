"""Rolling AR(24) Yule-Walker refit, W = 256: our incremental kernel vs statsmodels ``yule_walker``.

Every update refits on the last 256 samples (refit period 1, the worst case). Both sides fit exactly
the same windows of a real RIPE Atlas trace (a synthetic AR(2) series with spikes if the shared
traces are absent). Ours: :class:`probe.ar.IncrementalYuleWalker`, ``push`` (store the value) +
``fit_checked`` (fold the pending lag products in and the leaving ones out: O(N); the autocovariance
of the demeaned window from the lag sums and prefix sums; Durbin's recursion: O(N^2)), all in one
compiled call (:mod:`probe.arjit`, numba). Beside it the same class on its numpy path (``use_jit =
False``: the same steps as numpy calls and one LAPACK ``dposv`` on the (N+1) Toeplitz matrix, the
fastest solve reachable from numpy/scipy), which is what runs without numba. For reference: the
O(N W) refit of the whole window (:class:`probe.ar.YuleWalkerKernel`), and the solve calls alone
(``dposv`` with its matrix built, scipy's compiled Levinson kernel), which bound any refit that calls
them. Times are process CPU time (the 2 cores are shared with other jobs, so wall time would count
their slices), interleaved in rounds; the best round of each is kept. The coefficients (both solvers)
must agree with statsmodels to 1e-10. Second and third lines: the whole default ``jump-ar`` and the
``ar24`` predictor per update, as the master runs them per probe result (update + forecast +
forecast_upper), against one statsmodels refit of the same run.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

ORDER, WINDOW, UPDATES, ROUNDS = 24, 256, 1500, 5
TARGET_RATIO, TARGET_PREDICTOR_US = 30.0, 10.0


def _series() -> tuple[np.ndarray, str]:
    root = Path(__file__).resolve().parents[1]
    for base in (root / ".." / "shared", root / ".." / ".." / "shared"):
        f = base / "data" / "rtt" / "ripe-atlas" / "ripe-11119.csv"
        if f.is_file():
            from common.wire.trace import load_trace

            x = load_trace(f).rtt_ms
            x = x[np.isfinite(x)]
            return x[: WINDOW + UPDATES], f.name
    from scipy.signal import lfilter

    rng = np.random.default_rng(0)
    x = 100 + lfilter([1.0], [1.0, -0.6, 0.3], rng.normal(size=WINDOW + UPDATES))
    x[::97] += 2000.0
    return x, "synthetic AR(2)"


def _cpu_us(fn, count: int) -> float:
    t0 = time.process_time_ns()
    fn()
    return (time.process_time_ns() - t0) / count / 1e3


def main() -> int:
    from statsmodels.regression.linear_model import yule_walker

    from probe import arjit
    from probe.ar import IncrementalYuleWalker, YuleWalkerKernel, _dposv, _levinson64
    from probe.predictors import make_predictor

    x, label = _series()
    windows = [x[i - WINDOW : i] for i in range(WINDOW, WINDOW + UPDATES)]
    ours_c, lev_c = [], []
    for jit in (True, False):
        inc = IncrementalYuleWalker(ORDER, WINDOW)
        inc.use_jit = jit
        for v in x[:WINDOW - 1]:
            inc.push(v)
        for v in x[WINDOW - 1 : WINDOW - 1 + UPDATES]:
            inc.push(v)
            ours_c.append(inc.fit_checked()[0])
            lev_c.append(inc.fit()[0])
    ref_c = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref_c = np.array([yule_walker(w, ORDER, method="mle", result_object=True)[0] for w in windows] * 2)
    maxdiff = max(float(np.max(np.abs(np.array(ours_c) - ref_c))), float(np.max(np.abs(np.array(lev_c) - ref_c))))

    tail = x[WINDOW - 1 : WINDOW - 1 + UPDATES]
    kernel = YuleWalkerKernel(ORDER, WINDOW)
    r = inc._lagsums()[0].copy()
    toep, rhs, tidx, e1 = r.take(inc._lev_idx), np.ascontiguousarray(r[1:]), inc._toep, inc._e1
    keys = ("inc", "np", "ref", "full", "lev", "chol", "fit", "ar24", "jump")
    best = dict.fromkeys(keys, np.inf)
    for _ in range(ROUNDS):
        for key, jit in (("np", False), ("inc", True)):
            k = IncrementalYuleWalker(ORDER, WINDOW)
            k.use_jit = jit
            for v in x[:WINDOW - 1]:
                k.push(v)
            push, fit = k.push, k.fit_checked

            def run_inc(push=push, fit=fit) -> None:
                for v in tail:
                    push(v)
                    fit()

            best[key] = min(best[key], _cpu_us(run_inc, UPDATES))
            if jit:
                compiled_fit = fit

        def run_fit(fit=compiled_fit) -> None:  # the refit alone, from up-to-date sums (refit_every > 1)
            for _ in range(UPDATES):
                fit()

        best["fit"] = min(best["fit"], _cpu_us(run_fit, UPDATES))

        def run_ref() -> None:
            for w in windows:
                yule_walker(w, ORDER, method="mle", result_object=True)

        best["ref"] = min(best["ref"], _cpu_us(run_ref, UPDATES))
        kfit = kernel.fit

        def run_full(kfit=kfit) -> None:
            for w in windows:
                kfit(w)

        best["full"] = min(best["full"], _cpu_us(run_full, UPDATES))

        def run_lev() -> None:
            for _ in range(UPDATES):
                _levinson64(toep, rhs)

        best["lev"] = min(best["lev"], _cpu_us(run_lev, UPDATES))

        def run_chol() -> None:  # what fit_checked's solve costs: building the matrix + one dposv
            for _ in range(UPDATES):
                _dposv(r.take(tidx).T, e1, overwrite_a=1)

        best["chol"] = min(best["chol"], _cpu_us(run_chol, UPDATES))
        for name, key in (("ar24", "ar24"), ("jump-ar", "jump")):
            p = make_predictor(name)
            for v in x[:WINDOW]:
                p.update(v)
            up, fc, fu = p.update, p.forecast, p.forecast_upper

            def run_pred(up=up, fc=fc, fu=fu) -> None:  # what the master does per probe result
                for v in x[WINDOW:]:
                    up(v)
                    fc(1)
                    fu(0.95)

            best[key] = min(best[key], _cpu_us(run_pred, len(x) - WINDOW))
    compiled = arjit.kernel() is not None
    ratio = best["ref"] / best["inc"]
    floor = best["ref"] / best["chol"]
    print(
        f"bench_ar: rolling AR({ORDER}), W={WINDOW}, refit after every one of {UPDATES} updates of {label}: "
        f"push + refit {best['inc']:.1f} us ({'compiled' if compiled else 'numba OFF: numpy path'}; the "
        f"refit alone {best['fit']:.1f} us, {best['ref'] / best['fit']:.1f}x statsmodels; the numpy path "
        f"{best['np']:.1f} us, {best['ref'] / best['np']:.1f}x; O(N W) refit {best['full']:.1f} us; the solve alone: "
        f"dposv {best['chol']:.1f} us, Levinson {best['lev']:.1f} us, {floor:.1f}x), statsmodels yule_walker "
        f"{best['ref']:.1f} us, max |coef diff| {maxdiff:.1e}; speedup {ratio:.1f}x (target {TARGET_RATIO:.0f}x "
        f"{'met' if ratio >= TARGET_RATIO else 'MISSED'})"
    )
    for key, name in (("jump", "jump-ar (default)"), ("ar24", "ar24")):
        us = best[key]
        print(f"bench_ar: whole {name} predictor, update + forecast + forecast_upper: {us:.1f} us/update "
              f"(target {TARGET_PREDICTOR_US:.0f} us {'met' if us <= TARGET_PREDICTOR_US else 'MISSED'}); "
              f"{best['ref'] / us:.1f}x one statsmodels refit")
    return 0 if maxdiff <= 1e-10 else 1


if __name__ == "__main__":
    raise SystemExit(main())
