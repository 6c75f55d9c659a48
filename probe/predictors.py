"""Rolling one-sample-at-a-time RTT predictors behind one interface (evaluation and the master daemon).

    p = make_predictor("adaptive")      # or "last", "moving-mean", "moving-median", "srtt", "srtt+4var",
    p.update(rtt_ms)                    #    "ar24" (the seed: AR(24) Yule-Walker), "ar-diff"
    p.forecast(h=1) -> ms               # NaN until ``p.ready``
    p.forecast_upper(q=0.95) -> ms      # forecast + the q-quantile of its recent one-step errors

Policies (the same for every predictor):

* Lost probes: ``update(nan)`` (or any non-finite or negative value) is *skipped*: the sample is not
  entered, the state and forecasts stay as they were, ``lost`` counts it. ``h`` steps therefore
  count received samples.
* ``ready``: after 1 sample for last/moving/SRTT/adaptive, after ``min_samples`` (default
  ``2 * order + 2``) for the AR predictors.
* Outliers (timeouts, multi-second spikes): at each AR refit a band
  ``median +- clip_mads * max(1.4826 * MAD, clip_floor * median)`` of the window is computed (5 MADs,
  at least +-25 % of the median). A value outside it whose neighbours are both inside it (an
  isolated spike; the newest value counts as isolated until the next one confirms it) is replaced by
  the value before it, in the fitting copy of the window and in the recent values the forecast is
  computed from. Measured on the real traces (README): this beats no treatment, holding every
  out-of-band value (which erases sustained 5G high-delay episodes: MAE 6.13 vs 5.40 ms) and clipping
  to the band edge (which on a test AR(1) with 12 spikes of 3 s in 256 samples moved a_1 from 0.67
  to -0.07; replacing gives 0.69). ``outliers="hold"``/``"clip"`` select the alternatives.
* Cost per update: O(1) for the baselines; for AR a ring-buffer append and, every ``refit_every``
  samples, one O(N^2) Levinson refit of the window (+ two O(W) partitions for the band).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from probe.ar import YuleWalkerKernel

DEFAULT_PREDICTOR = "adaptive"


def _valid(x: float) -> bool:
    return math.isfinite(x) and x >= 0.0


class Predictor:
    """Base: the loss policy, the residual record behind :meth:`forecast_upper`, and the interface."""

    name: str = ""
    RESIDUALS = 128

    def __init__(self) -> None:
        self.n = 0
        self.lost = 0
        self._resid: deque[float] = deque(maxlen=self.RESIDUALS)
        self._f1: float | None = None

    @property
    def ready(self) -> bool:
        return self.n >= 1

    def update(self, rtt_ms: float) -> None:
        x = float(rtt_ms)
        if not _valid(x):
            self.lost += 1
            return
        if self.ready:
            f = self.forecast(1)
            if math.isfinite(f):
                self._resid.append(x - f)
        self._f1 = None
        self._push(x)
        self.n += 1

    def forecast(self, h: int = 1) -> float:
        if h == 1:
            # The one-step forecast is asked for again by update() (residuals) and by the adaptive
            # chooser; it only changes when a sample arrives.
            if self._f1 is None:
                self._f1 = self._forecast(1) if self.ready else math.nan
            return self._f1
        if h < 1:
            raise ValueError(f"horizon must be >= 1, got {h}")
        if not self.ready:
            return math.nan
        return self._forecast(h)

    def forecast_upper(self, q: float = 0.95, h: int = 1) -> float:
        """Forecast plus the q-quantile of the last 128 one-step errors (scaled by sqrt(h) for h > 1).

        Empirical, so it is honest about the heavy tails the Gaussian AR noise variance misses; NaN
        until 8 errors have been seen.
        """
        if not 0.0 < q < 1.0:
            raise ValueError(f"quantile must be in (0, 1), got {q}")
        f = self.forecast(h)
        if len(self._resid) < 8 or not math.isfinite(f):
            return math.nan
        return f + max(float(np.quantile(np.fromiter(self._resid, float), q)), 0.0) * math.sqrt(h)

    def _push(self, x: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _forecast(self, h: int) -> float:  # pragma: no cover - abstract
        raise NotImplementedError


# --- baselines -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LastSpec:
    """The last received RTT is the forecast for every horizon."""


class LastValue(Predictor):
    def __init__(self, spec: LastSpec = LastSpec(), name: str = "last"):
        super().__init__()
        self.spec, self.name = spec, name
        self._last = math.nan

    def _push(self, x: float) -> None:
        self._last = x

    def _forecast(self, h: int) -> float:
        return self._last


@dataclass(frozen=True)
class MovingSpec:
    """Mean or median of the last ``window`` received RTTs."""

    window: int = 16
    statistic: str = "mean"

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if self.statistic not in ("mean", "median"):
            raise ValueError(f"statistic must be 'mean' or 'median', got {self.statistic!r}")


class Moving(Predictor):
    def __init__(self, spec: MovingSpec = MovingSpec(), name: str = "moving-mean"):
        super().__init__()
        self.spec, self.name = spec, name
        self._buf: deque[float] = deque(maxlen=spec.window)
        self._sum = 0.0

    def _push(self, x: float) -> None:
        if len(self._buf) == self._buf.maxlen:
            self._sum -= self._buf[0]
        self._buf.append(x)
        self._sum += x
        if self.n % 4096 == 0:  # re-add now and then so the running sum cannot drift
            self._sum = math.fsum(self._buf)

    def _forecast(self, h: int) -> float:
        if self.spec.statistic == "mean":
            return self._sum / len(self._buf)
        return float(np.median(np.fromiter(self._buf, float)))


@dataclass(frozen=True)
class SRTTSpec:
    """RFC 6298 section 2: alpha = 1/8, beta = 1/4, first sample SRTT = R, RTTVAR = R/2.

    The forecast is SRTT + k * RTTVAR: k = 0 is ``srtt``, k = 4 ``srtt+4var`` (the RTO without its
    1 s floor and clock granularity, i.e. a conservative upper forecast).
    """

    alpha: float = 1 / 8
    beta: float = 1 / 4
    k: float = 0.0


class SRTT(Predictor):
    def __init__(self, spec: SRTTSpec = SRTTSpec(), name: str = "srtt"):
        super().__init__()
        self.spec, self.name = spec, name
        self.srtt = math.nan
        self.rttvar = math.nan

    def _push(self, x: float) -> None:
        if self.n == 0:
            self.srtt, self.rttvar = x, x / 2
        else:  # RTTVAR first, with the old SRTT (RFC 6298 2.3)
            self.rttvar = (1 - self.spec.beta) * self.rttvar + self.spec.beta * abs(self.srtt - x)
            self.srtt = (1 - self.spec.alpha) * self.srtt + self.spec.alpha * x

    def _forecast(self, h: int) -> float:
        return self.srtt + self.spec.k * self.rttvar


# --- rolling AR ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RollingARSpec:
    """AR(``order``) by Yule-Walker on the last ``window`` samples, refitted every ``refit_every``.

    ``diff=True`` models the first differences (forecast = last value + forecast difference), which
    follows level shifts at once. ``clip_mads``/``clip_floor`` set the outlier band (module doc);
    ``clip_mads=0`` disables clipping.
    """

    order: int = 24
    window: int = 256
    refit_every: int = 1
    demean: bool = True
    diff: bool = False
    clip_mads: float = 5.0
    clip_floor: float = 0.05
    outliers: str = "isolated"
    min_samples: int | None = None

    def __post_init__(self) -> None:
        if self.order < 1:
            raise ValueError(f"order must be >= 1, got {self.order}")
        if self.window <= self.order + 1:
            raise ValueError(f"window ({self.window}) must exceed order + 1 ({self.order + 1})")
        if self.refit_every < 1:
            raise ValueError(f"refit_every must be >= 1, got {self.refit_every}")
        if self.outliers not in ("isolated", "hold", "clip"):
            raise ValueError(f"outliers must be 'isolated', 'hold' or 'clip', got {self.outliers!r}")
        if self.clip_mads < 0 or self.clip_floor < 0:
            raise ValueError("clip_mads and clip_floor must be >= 0")
        if self.min_samples is not None and not self.order + 2 <= self.min_samples <= self.window:
            raise ValueError(f"min_samples must be in [order + 2, window], got {self.min_samples}")

    @property
    def warmup(self) -> int:
        return self.min_samples if self.min_samples is not None else min(2 * self.order + 2, self.window)


class RollingAR(Predictor):
    def __init__(self, spec: RollingARSpec = RollingARSpec(), name: str = "ar24"):
        super().__init__()
        self.spec, self.name = spec, name
        w = spec.window
        # Twice the window, shifted down when full: the window is always one contiguous view.
        self._buf = np.empty(2 * w)
        self._end = 0
        self._kernel = YuleWalkerKernel(spec.order, w - 1 if spec.diff else w, spec.demean)
        self._since = 0
        self._lo, self._hi, self._med = -math.inf, math.inf, 0.0
        self.coef: np.ndarray | None = None  # a_1..a_N of the current fit
        self.sigma2 = math.nan
        self.refits = 0
        self.unstable = 0
        self._rev = np.zeros(spec.order)
        self._mean = 0.0
        self._work = np.empty(w)
        # Called with the predictor after every accepted refit (the CLI collects Fig. 2 from it).
        self.on_refit: Callable[[RollingAR], None] | None = None

    @property
    def ready(self) -> bool:
        return self.coef is not None

    def window(self) -> np.ndarray:
        return self._buf[max(self._end - self.spec.window, 0) : self._end]

    def _push(self, x: float) -> None:
        w = self.spec.window
        if self._end == 2 * w:
            self._buf[: w - 1] = self._buf[w + 1 :]
            self._end = w - 1
        self._buf[self._end] = x
        self._end += 1
        self._since += 1
        if self.n + 1 >= self.spec.warmup and (self.coef is None or self._since >= self.spec.refit_every):
            self._refit()

    def _refit(self) -> None:
        s = self.spec
        win = self.window()
        n = win.shape[0]
        work = self._work[:n]
        if s.clip_mads > 0:
            np.copyto(work, win)
            med = float(np.partition(work, n // 2)[n // 2])
            np.subtract(win, med, out=work)
            np.abs(work, out=work)
            mad = float(np.partition(work, n // 2)[n // 2])
            band = s.clip_mads * max(1.4826 * mad, s.clip_floor * abs(med))
            self._lo, self._hi, self._med = med - band, med + band, med
            work = self._hold(win)
        else:
            np.copyto(work, win)
        y = np.diff(work) if s.diff else work
        a, k, sigma2, mean = self._kernel.fit(y)
        self._since = 0
        self.refits += 1
        if not (np.all(np.isfinite(a)) and np.all(np.abs(k) < 1.0)):
            self.unstable += 1  # keep the previous (stable) fit; the first fit is taken regardless
            if self.coef is not None:
                return
        self.coef, self.sigma2, self._mean = a, sigma2, mean
        self._rev = a[::-1].copy()
        if self.on_refit is not None:
            self.on_refit(self)

    def _hold(self, x: np.ndarray) -> np.ndarray:
        """``x`` with outliers replaced by the value before them (the window median for the first).

        ``outliers="hold"``: every value outside the band is an outlier. ``"isolated"``: only a value
        outside the band whose neighbours are both inside it (the newest value counts as isolated
        until the next one confirms it), so sustained high-delay episodes are modelled, not erased.
        Replacing, unlike clipping to the band edge, leaves no artificial 5-sigma excursions behind.
        """
        ok = (x >= self._lo) & (x <= self._hi)
        if ok.all():
            return x.copy()
        mode = self.spec.outliers
        if mode == "clip":
            return np.clip(x, self._lo, self._hi)
        if mode == "hold":
            idx = np.where(ok, np.arange(x.shape[0]), -1)
            np.maximum.accumulate(idx, out=idx)
            return np.where(idx >= 0, x[np.maximum(idx, 0)], self._med)
        bad = ~ok
        bad[1:] &= ok[:-1]
        bad[:-1] &= ok[1:]
        out = x.copy()
        idx = np.flatnonzero(bad)
        out[idx] = np.where(idx > 0, x[idx - 1], self._med)
        return out

    def _tail(self, m: int) -> np.ndarray:
        return self._hold(self._buf[self._end - m : self._end])

    def _forecast(self, h: int) -> float:
        p = self.spec.order
        if self.spec.diff:
            t = self._tail(p + 1)
            hist = np.diff(t) - self._mean
            level = t[-1]
        else:
            hist = self._tail(p) - self._mean
            level = 0.0
        rev = self._rev
        if h == 1:
            y = float(rev @ hist) + self._mean
            return level + y if self.spec.diff else y
        buf = np.empty(p + h)
        buf[:p] = hist
        for j in range(h):
            buf[p + j] = rev @ buf[j : p + j]
        fut = buf[p:] + self._mean
        return float(level + fut.sum()) if self.spec.diff else float(fut[-1])


# --- adaptive --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AdaptiveSpec:
    """Forecast with whichever candidate has the smallest recent absolute one-step error.

    The error of each candidate is an exponentially weighted mean with the given ``halflife``
    (in samples); candidates are names from the registry. Before a candidate is ready it is not
    eligible; the adaptive predictor is ready as soon as one candidate is (moving-median: 1 sample).
    """

    # Chosen on the real traces (README): with "last" among them the RMSE was the worst of all
    # (8.84 ms pooled: it follows every spike); with ar24 added nothing changed but the cost.
    candidates: tuple[str, ...] = ("moving-median", "ar-diff")
    halflife: float = 8.0

    def __post_init__(self) -> None:
        if not self.candidates:
            raise ValueError("adaptive needs at least one candidate")
        if "adaptive" in self.candidates:  # unknown names fail in make_predictor when it is built
            raise ValueError("adaptive cannot be its own candidate")
        if not self.halflife > 0:
            raise ValueError(f"halflife must be > 0, got {self.halflife}")


class Adaptive(Predictor):
    def __init__(self, spec: AdaptiveSpec = AdaptiveSpec(), name: str = "adaptive"):
        super().__init__()
        self.spec, self.name = spec, name
        self.members = [make_predictor(c) for c in spec.candidates]
        self._err = [math.nan] * len(self.members)
        self._lam = 0.5 ** (1.0 / spec.halflife)
        self.choice = 0

    @property
    def ready(self) -> bool:
        return any(m.ready for m in self.members)

    def _push(self, x: float) -> None:
        lam = self._lam
        for i, m in enumerate(self.members):
            if m.ready:
                e = abs(x - m.forecast(1))
                old = self._err[i]
                self._err[i] = e if math.isnan(old) else lam * old + (1 - lam) * e
            m.update(x)
        best, besterr = None, math.inf
        for i, m in enumerate(self.members):
            if m.ready and not math.isnan(self._err[i]) and self._err[i] < besterr:
                best, besterr = i, self._err[i]
        if best is None:
            best = next(i for i, m in enumerate(self.members) if m.ready)
        self.choice = best

    def _forecast(self, h: int) -> float:
        return self.members[self.choice].forecast(h)

    @property
    def chosen(self) -> str:
        return self.members[self.choice].name


# --- registry --------------------------------------------------------------------------------------

_REGISTRY: dict[str, tuple[type, Any]] = {
    "last": (LastValue, LastSpec()),
    "moving-mean": (Moving, MovingSpec(16, "mean")),
    "moving-median": (Moving, MovingSpec(16, "median")),
    "srtt": (SRTT, SRTTSpec(k=0.0)),
    "srtt+4var": (SRTT, SRTTSpec(k=4.0)),
    "ar24": (RollingAR, RollingARSpec(order=24, window=256, refit_every=1)),
    # No mean on the differences: a drift term has no business in an RTT model (measured: 0.5 % better).
    "ar-diff": (RollingAR, RollingARSpec(order=8, window=256, refit_every=1, diff=True, demean=False)),
    "adaptive": (Adaptive, AdaptiveSpec()),
}

PREDICTOR_NAMES: tuple[str, ...] = tuple(_REGISTRY)


def default_spec(name: str) -> Any:
    """The frozen spec a name stands for (to inspect or to ``dataclasses.replace``)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown predictor {name!r}; known: {', '.join(_REGISTRY)}")
    return _REGISTRY[name][1]


def make_predictor(name: str, spec: Any = None, **overrides: Any) -> Predictor:
    """A fresh predictor by name; ``overrides`` replace fields of its default spec (unknown -> ValueError).

    A complete ``spec`` of the right type may be passed instead (e.g. AR with another order); the
    predictor still reports ``name``.
    """
    cls, base = _REGISTRY.get(name, (None, None))
    if cls is None:
        raise ValueError(f"unknown predictor {name!r}; known: {', '.join(_REGISTRY)}")
    if spec is None:
        spec = base
    elif type(spec) is not type(base):
        raise ValueError(f"predictor {name!r} takes a {type(base).__name__}, got {type(spec).__name__}")
    if overrides:
        fields = {f.name for f in dataclasses.fields(spec)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise ValueError(f"predictor {name!r} has no parameter {', '.join(bad)}; it has {sorted(fields)}")
        spec = dataclasses.replace(spec, **overrides)
    return cls(spec, name)
