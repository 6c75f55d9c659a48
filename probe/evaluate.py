"""Causal evaluation of rolling RTT predictors on a trace (the seed's Fig. 3 test, made quantitative).

For sample index i every predictor has seen exactly the samples before i (lost ones skipped, per the
predictors' policy). The H-step forecast for index i is the one made after sample i-H; with H = 1
that is the one-step forecast. A forecast is scored only where the measured value at i exists, and,
so that all predictors are judged on the same samples, only where *every* predictor had a forecast
(the AR warm-up decides where scoring starts).

Metrics (milliseconds unless stated): ``mae``, ``rmse``, ``p95`` (95th percentile of |error|),
``mape`` (mean |error| / measured, in %), ``within20`` (% of forecasts within 20 % of the measured
value, the seed's criterion), ``samples`` (forecasts scored).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from probe.predictors import Predictor


@dataclass(frozen=True)
class Scores:
    mae: float
    rmse: float
    p95: float
    mape: float
    within20: float
    samples: int

    def as_dict(self) -> dict[str, float | int]:
        return {"mae": self.mae, "rmse": self.rmse, "p95": self.p95, "mape": self.mape,
                "within20": self.within20, "samples": self.samples}


def score(measured: np.ndarray, forecast: np.ndarray) -> Scores:
    """Metrics of ``forecast`` against ``measured`` over the positions where both are finite."""
    m = np.asarray(measured, float)
    f = np.asarray(forecast, float)
    ok = np.isfinite(m) & np.isfinite(f)
    if not np.any(ok):
        nan = math.nan
        return Scores(nan, nan, nan, nan, nan, 0)
    e = np.abs(f[ok] - m[ok])
    mm = m[ok]
    pos = mm > 0
    rel = e[pos] / mm[pos]
    return Scores(
        mae=float(e.mean()),
        rmse=float(math.sqrt(float(np.mean(e * e)))),
        p95=float(np.percentile(e, 95)),
        mape=float(100.0 * rel.mean()) if rel.size else math.nan,
        within20=float(100.0 * np.mean(e <= 0.2 * mm)),
        samples=int(ok.sum()),
    )


def run_forecasts(rtt_ms: np.ndarray, predictors: Sequence[Predictor], horizon: int = 1,
                  on_step: Callable[[Predictor, int], None] | None = None) -> np.ndarray:
    """Feed the trace to each predictor causally; row j: predictor j's H-step forecast for index i.

    ``on_step(p, i)`` is called after predictor ``p`` has absorbed sample i (for plots: AR coefficients).
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    x = np.asarray(rtt_ms, float)
    n = x.shape[0]
    out = np.full((len(predictors), n), math.nan)
    for j, p in enumerate(predictors):
        row = out[j]
        fc = p.forecast
        up = p.update
        for i in range(n):
            up(x[i])
            if on_step is not None:
                on_step(p, i)
            t = i + horizon
            if t < n:
                row[t] = fc(horizon)
    return out


def evaluate(rtt_ms: np.ndarray, predictors: Sequence[Predictor], horizon: int = 1
             ) -> tuple[dict[str, Scores], np.ndarray, np.ndarray]:
    """Scores per predictor name on the common scored set, the forecasts, and the scored mask."""
    x = np.asarray(rtt_ms, float)
    fc = run_forecasts(x, predictors, horizon)
    mask = np.isfinite(x) & np.all(np.isfinite(fc), axis=0)
    res = {}
    for j, p in enumerate(predictors):
        f = np.where(mask, fc[j], math.nan)
        res[p.name] = score(x, f)
    return res, fc, mask
