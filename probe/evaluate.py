"""Causal evaluation of rolling RTT predictors on a trace (the seed's Fig. 3 test, made quantitative).

For sample index i every predictor has seen exactly the samples before i (lost ones skipped, per the
predictors' policy). The H-step forecast for index i is the one made after sample i-H; with H = 1
that is the one-step forecast. A forecast is scored only where the measured value at i exists, and,
so that all predictors are judged on the same samples, only where *every* predictor had a forecast
(the AR warm-up decides where scoring starts).

Metrics (milliseconds unless stated): ``mae``, ``rmse``, ``p95`` (95th percentile of |error|),
``mape`` (mean |error| / measured, in %), ``within20`` (% of forecasts within 20 % of the measured
value, the seed's criterion), ``samples`` (forecasts scored); for the upper bound
``forecast_upper(0.95)`` made at the same time: ``coverage95`` (share of scored samples at or below
it) and ``width95`` (mean of bound minus point forecast, ms).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from probe.predictors import Predictor


@dataclass(frozen=True)
class Scores:
    """A predictor's scores (module docstring).

    Attributes
    ----------
    mae, rmse, p95 : float
        Mean, RMS and 95th percentile of the absolute error (ms).
    mape : float
        Mean absolute error relative to the measured value (%).
    within20 : float
        Forecasts within 20 % of the measured value (%).
    samples : int
        Forecasts scored.
    coverage95 : float
        Share of scored samples at or below the upper bound (0..1; NaN without bounds).
    width95 : float
        Mean of the bound minus the point forecast (ms).
    """
    mae: float
    rmse: float
    p95: float
    mape: float
    within20: float
    samples: int
    coverage95: float = math.nan
    width95: float = math.nan

    def as_dict(self) -> dict[str, float | int]:
        """The scores as a dict, for JSON.

        Returns
        -------
        dict
        """
        return {"mae": self.mae, "rmse": self.rmse, "p95": self.p95, "mape": self.mape,
                "within20": self.within20, "coverage95": self.coverage95, "width95": self.width95,
                "samples": self.samples}


def score(measured: np.ndarray, forecast: np.ndarray, upper: np.ndarray | None = None) -> Scores:
    """Metrics of a forecast (and of its upper bound) against the measured values, over the positions where
    both measured and forecast are finite.

    Parameters
    ----------
    measured : ndarray
        Measured RTTs (ms; NaN: lost).
    forecast : ndarray
        The forecasts for the same indices (ms; NaN: none).
    upper : ndarray, optional
        Upper bounds made with the forecasts (ms).

    Returns
    -------
    Scores
    """
    m = np.asarray(measured, float)
    f = np.asarray(forecast, float)
    ok = np.isfinite(m) & np.isfinite(f)
    if not np.any(ok):
        nan = math.nan
        return Scores(nan, nan, nan, nan, nan, 0)
    cov = width = math.nan
    if upper is not None:
        u = np.asarray(upper, float)[ok]
        fin = np.isfinite(u)
        if fin.any():
            cov = float(np.mean(m[ok][fin] <= u[fin]))
            width = float(np.mean(u[fin] - f[ok][fin]))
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
        coverage95=cov,
        width95=width,
    )


def run_forecasts(rtt_ms: np.ndarray, predictors: Sequence[Predictor], horizon: int = 1,
                  on_step: Callable[[Predictor, int], None] | None = None) -> np.ndarray:
    """Feed the trace to each predictor causally.

    Parameters
    ----------
    rtt_ms : ndarray
        The trace (ms; NaN: lost).
    predictors : sequence of Predictor
        Fresh predictors (their state advances).
    horizon : int
        H (samples, >= 1).
    on_step : callable, optional
        ``on_step(p, i)`` after predictor ``p`` has absorbed sample i (for plots: AR coefficients).

    Returns
    -------
    ndarray
        Row j: predictor j's H-step forecast for index i (ms; NaN where none was made).
    """
    return run_forecasts_upper(rtt_ms, predictors, horizon, on_step, None)[0]


def run_forecasts_upper(rtt_ms: np.ndarray, predictors: Sequence[Predictor], horizon: int = 1,
                        on_step: Callable[[Predictor, int], None] | None = None, q: float | None = 0.95
                        ) -> tuple[np.ndarray, np.ndarray | None]:
    """As :func:`run_forecasts`, plus each predictor's ``forecast_upper(q, H)`` made at the same moment as its
    forecast.

    Parameters
    ----------
    rtt_ms : ndarray
        The trace (ms).
    predictors : sequence of Predictor
        Fresh predictors.
    horizon : int
        H (samples, >= 1).
    on_step : callable, optional
        As for :func:`run_forecasts`.
    q : float or None
        The bound's quantile (None: no bounds).

    Returns
    -------
    forecasts : ndarray
        (predictors, samples) (ms).
    upper : ndarray or None
        The bounds, the same shape (ms).
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    x = np.asarray(rtt_ms, float)
    n = x.shape[0]
    out = np.full((len(predictors), n), math.nan)
    upper = None if q is None else np.full((len(predictors), n), math.nan)
    for j, p in enumerate(predictors):
        row = out[j]
        urow = None if upper is None else upper[j]
        fc = p.forecast
        fu = p.forecast_upper
        up = p.update
        for i in range(n):
            up(x[i])
            if on_step is not None:
                on_step(p, i)
            t = i + horizon
            if t < n:
                row[t] = fc(horizon)
                if urow is not None:
                    urow[t] = fu(q, horizon)
    return out, upper


def evaluate(rtt_ms: np.ndarray, predictors: Sequence[Predictor], horizon: int = 1
             ) -> tuple[dict[str, Scores], np.ndarray, np.ndarray]:
    """Score each predictor on the common scored set.

    Parameters
    ----------
    rtt_ms : ndarray
        The trace (ms; NaN: lost).
    predictors : sequence of Predictor
        Fresh predictors.
    horizon : int
        H (samples).

    Returns
    -------
    scores : dict of str to Scores
        By predictor name.
    forecasts : ndarray
        (predictors, samples) (ms).
    mask : ndarray of bool
        The samples scored (measured, and every predictor had a forecast).
    """
    res, fc, _, mask = evaluate_upper(rtt_ms, predictors, horizon)
    return res, fc, mask


def evaluate_upper(rtt_ms: np.ndarray, predictors: Sequence[Predictor], horizon: int = 1, q: float = 0.95
                   ) -> tuple[dict[str, Scores], np.ndarray, np.ndarray, np.ndarray]:
    """:func:`evaluate` (the same arguments, scores, forecasts and mask) with the upper bounds at quantile
    ``q``: ``(scores, forecasts, upper, mask)``, ``upper`` shaped like the forecasts, (predictors, samples) (ms)."""
    x = np.asarray(rtt_ms, float)
    fc, upper = run_forecasts_upper(x, predictors, horizon, None, q)
    mask = np.isfinite(x) & np.all(np.isfinite(fc), axis=0)
    res = {}
    for j, p in enumerate(predictors):
        f = np.where(mask, fc[j], math.nan)
        res[p.name] = score(x, f, upper[j])
    return res, fc, upper, mask
