"""Rolling AR(24) Yule-Walker refit, W = 256: our kernel vs statsmodels ``yule_walker`` on the same windows.

Every update refits on the last 256 samples (refit period 1, the worst case). Both sides fit exactly
the same windows of a real RIPE Atlas trace (a synthetic AR(2) series with spikes if the shared
traces are absent). Times are process CPU time (the 2 cores are shared with other jobs, so wall time
would count their slices), interleaved in rounds; the best round of each side is kept. The
coefficients must agree to 1e-8 (the max difference is printed). For information the line also gives
the full rolling predictor's cost per update (outlier band, refit, forecast, residual record).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

ORDER, WINDOW, UPDATES, ROUNDS = 24, 256, 1500, 5
TARGET = 10.0


def _series() -> tuple[np.ndarray, str]:
    root = Path(__file__).resolve().parents[1]
    for base in (root / ".." / "shared", root / ".." / ".." / "shared"):
        f = base / "data" / "rtt" / "ripe-atlas" / "ripe-11119.csv"
        if f.is_file():
            from common.trace import load_trace

            x = load_trace(f).rtt_ms
            x = x[np.isfinite(x)]
            return x[: WINDOW + UPDATES], f.name
    from scipy.signal import lfilter

    rng = np.random.default_rng(0)
    x = 100 + lfilter([1.0], [1.0, -0.6, 0.3], rng.normal(size=WINDOW + UPDATES))
    x[::97] += 2000.0
    return x, "synthetic AR(2)"


def main() -> int:
    from statsmodels.regression.linear_model import yule_walker

    from probe.ar import YuleWalkerKernel
    from probe.predictors import make_predictor

    x, label = _series()
    windows = [x[i - WINDOW : i] for i in range(WINDOW, WINDOW + UPDATES)]
    kernel = YuleWalkerKernel(ORDER, WINDOW)
    ours_c = np.array([kernel.fit(w)[0] for w in windows])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref_c = np.array([yule_walker(w, ORDER, method="mle", result_object=True)[0] for w in windows])
    maxdiff = float(np.max(np.abs(ours_c - ref_c)))

    best_ours = best_ref = best_pred = float("inf")
    fit = kernel.fit
    for _ in range(ROUNDS):
        t0 = time.process_time_ns()
        for w in windows:
            fit(w)
        best_ours = min(best_ours, (time.process_time_ns() - t0) / UPDATES / 1e3)
        t0 = time.process_time_ns()
        for w in windows:
            yule_walker(w, ORDER, method="mle", result_object=True)
        best_ref = min(best_ref, (time.process_time_ns() - t0) / UPDATES / 1e3)
        p = make_predictor("ar24", order=ORDER, window=WINDOW, refit_every=1)
        for v in x[:WINDOW]:
            p.update(v)
        t0 = time.process_time_ns()
        for v in x[WINDOW:]:
            p.update(v)
            p.forecast()
        best_pred = min(best_pred, (time.process_time_ns() - t0) / UPDATES / 1e3)
    ratio = best_ref / best_ours
    status = "met" if ratio >= TARGET else "MISSED"
    print(
        f"bench_ar: rolling AR({ORDER}) refit, W={WINDOW}, {UPDATES} updates of {label}: "
        f"ours {best_ours:.1f} us/update, statsmodels yule_walker {best_ref:.1f} us/update, "
        f"max |coef diff| {maxdiff:.1e}; whole ar24 predictor (band + refit + forecast) "
        f"{best_pred:.1f} us/update; target {TARGET:.0f}x {status}; speedup {ratio:.1f}x"
    )
    return 0 if maxdiff <= 1e-8 else 1


if __name__ == "__main__":
    raise SystemExit(main())
