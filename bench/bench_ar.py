"""Rolling AR(24) Yule-Walker refit, W = 256: our incremental kernel vs statsmodels ``yule_walker``.

Every update refits on the last 256 samples (refit period 1, the worst case). Both sides fit exactly
the same windows of a real RIPE Atlas trace (a synthetic AR(2) series with spikes if the shared
traces are absent). Ours: :class:`probe.ar.IncrementalYuleWalker`, ``push`` (add the newest lag
products, drop the leaving ones: O(N)) + ``fit`` (autocovariance of the demeaned window from the lag
sums + the compiled Levinson step: O(N^2)); for reference the O(N W) refit of the whole window
(:class:`probe.ar.YuleWalkerKernel`, one ``np.correlate``) too. Times are process CPU time (the 2
cores are shared with other jobs, so wall time would count their slices), interleaved in rounds; the
best round of each side is kept. The coefficients must agree to 1e-10 (the max difference is
printed). The line also gives the whole ``ar24`` predictor's cost per update (outlier band, lag-sum
update, refit, forecast, calibrated-bound bookkeeping) and the floor set by the Levinson call alone.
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

    from probe.ar import IncrementalYuleWalker, YuleWalkerKernel, _levinson64
    from probe.predictors import make_predictor

    x, label = _series()
    windows = [x[i - WINDOW : i] for i in range(WINDOW, WINDOW + UPDATES)]
    inc = IncrementalYuleWalker(ORDER, WINDOW)
    for v in x[:WINDOW - 1]:
        inc.push(v)
    ours_c = []
    for v in x[WINDOW - 1 : WINDOW - 1 + UPDATES]:
        inc.push(v)
        ours_c.append(inc.fit()[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref_c = np.array([yule_walker(w, ORDER, method="mle", result_object=True)[0] for w in windows])
    maxdiff = float(np.max(np.abs(np.array(ours_c) - ref_c)))

    tail = x[WINDOW - 1 : WINDOW - 1 + UPDATES]
    kernel = YuleWalkerKernel(ORDER, WINDOW)
    r = inc.autocovariance()[0]
    toep, rhs = r.take(inc._lev_idx), np.ascontiguousarray(r[1:])
    best = {"inc": np.inf, "ref": np.inf, "full": np.inf, "pred": np.inf, "lev": np.inf, "fit": np.inf}
    for _ in range(ROUNDS):
        k = IncrementalYuleWalker(ORDER, WINDOW)
        for v in x[:WINDOW - 1]:
            k.push(v)
        push, fit = k.push, k.fit

        def run_inc(push=push, fit=fit) -> None:
            for v in tail:
                push(v)
                fit()

        best["inc"] = min(best["inc"], _cpu_us(run_inc, UPDATES))

        def run_fit(fit=fit) -> None:  # the refit alone, from the maintained sums (refit_every > 1)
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
        p = make_predictor("ar24", order=ORDER, window=WINDOW, refit_every=1)
        for v in x[:WINDOW]:
            p.update(v)
        up, fc = p.update, p.forecast

        def run_pred(up=up, fc=fc) -> None:
            for v in x[WINDOW:]:
                up(v)
                fc()

        best["pred"] = min(best["pred"], _cpu_us(run_pred, len(x) - WINDOW))
    ratio = best["ref"] / best["inc"]
    print(
        f"bench_ar: rolling AR({ORDER}) refit, W={WINDOW}, {UPDATES} updates of {label}: "
        f"incremental {best['inc']:.1f} us/update (push + refit; the refit from the sums alone {best['fit']:.1f}, "
        f"{best['ref'] / best['fit']:.1f}x; O(W) refit {best['full']:.1f}; Levinson call alone {best['lev']:.1f}), "
        f"statsmodels yule_walker {best['ref']:.1f} us/update, max |coef diff| {maxdiff:.1e}; "
        f"whole ar24 predictor {best['pred']:.1f} us/update (target {TARGET_PREDICTOR_US:.0f}: "
        f"{'met' if best['pred'] <= TARGET_PREDICTOR_US else 'MISSED'}); speedup {ratio:.1f}x "
        f"(target {TARGET_RATIO:.0f}x {'met' if ratio >= TARGET_RATIO else 'MISSED'}; the Levinson call alone "
        f"bounds it at {best['ref'] / best['lev']:.1f}x)"
    )
    return 0 if maxdiff <= 1e-10 else 1


if __name__ == "__main__":
    raise SystemExit(main())
