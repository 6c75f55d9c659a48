"""Rolling one-sample-at-a-time RTT predictors behind one interface (evaluation and the master daemon).

    p = make_predictor("jump-ar")       # the default (DEFAULT_PREDICTOR); or "last", "moving-mean",
    p.update(rtt_ms)                    #   "moving-median", "srtt", "srtt+4var", "ar24" (the seed:
    p.forecast(h=1) -> ms               #   AR(24) Yule-Walker), "ar-diff", "adaptive" (the old default)
    p.forecast_upper(q=0.95, h=1) -> ms # calibrated one-sided upper q-quantile (CalibSpec)

Policies (the same for every predictor):

* Lost probes: ``update(nan)`` (or any non-finite, negative or absurd (> ``MAX_RTT_MS``) value, or
  something that is not a number) is *skipped*: the sample is not entered, the state and forecasts stay as they were,
  ``lost`` counts it. ``h`` steps therefore count received samples. Nothing raises.
* ``ready`` after the first valid sample: from then on ``forecast`` and ``forecast_upper`` are
  finite (short sessions). The AR predictors forecast the last value until their first fit
  (``fitted``, after ``min_samples``, default ``2 * order + 2``).
* ``forecast_upper(q)``: the online-calibrated bound of :class:`CalibSpec`, the same for every
  predictor (so its coverage measures the calibration, its width the forecast).
* Outliers in the AR fits (timeouts, multi-second spikes): every ``band_every`` samples a band
  ``median +- clip_mads * max(1.4826 * MAD, clip_floor * median)`` of the window is computed (5 MADs,
  at least +-25 % of the median). A value outside it whose neighbours are both inside it (an
  isolated spike) is replaced by the value before it in the fitting series, which the forecast is
  computed from too; the newest value counts as isolated until the next one confirms it (then it is
  restored). Measured on the real traces (README): this beats no treatment, holding every
  out-of-band value (which erases sustained 5G high-delay episodes: MAE 6.13 vs 5.40 ms) and clipping
  to the band edge (which on a test AR(1) with 12 spikes of 3 s in 256 samples moved a_1 from 0.67
  to -0.07; replacing gives 0.69). ``outliers="hold"``/``"clip"`` select the alternatives.
* ``jump-ar`` (:class:`JumpAR`) instead winsorises the differences it models and leaves the
  spike-or-shift decision to a gate that learns it from the path (docs/predictor.md).
* Cost per update: O(1) for the baselines; for AR an O(N) update of the lag sums
  (:class:`probe.ar.IncrementalYuleWalker`) and, every ``refit_every`` samples, one O(N^2)
  Levinson step (+ two O(W) partitions for the band every ``band_every`` samples).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from probe.ar import IncrementalYuleWalker

DEFAULT_PREDICTOR = "jump-ar"


# An RTT above 10^7 ms (2.8 hours) is no measurement of a path; like NaN it counts as a lost probe
# (and keeps the squares in the lag sums far from overflow).
MAX_RTT_MS = 1e7


def _valid(x: float) -> bool:
    return 0.0 <= x <= MAX_RTT_MS  # False for NaN


def _laplace_z(q: float) -> float:
    """The q-quantile of a Laplace error with mean |error| = 1: -ln(2(1 - q)) above the median."""
    return -math.log(2.0 * (1.0 - q)) if q >= 0.5 else math.log(2.0 * q)


@dataclass(frozen=True)
class CalibSpec:
    """The calibrated upper bound every predictor carries (:meth:`Predictor.forecast_upper`).

    The one-step error e = x - forecast is standardised by a running scale s (exponentially weighted
    mean |e|, half-life ``scale_halflife`` samples, each |e| clipped at 8 s so one timeout does not
    blow it up); for each tracked level tau the tau-quantile z_tau of e / s is tracked online, the
    quantile-tracking form of adaptive conformal inference (Gibbs & Candes 2021; Angelopoulos et al.
    2023): z_tau += eta_tau * (1[e/s > z_tau] - (1 - tau)), eta_tau = ``step`` x 0.05 / (1 - tau)
    (``step`` is the 0.95 level's). Whatever the error distribution, the
    long-run share of samples above forecast + z_tau s is then 1 - tau (the sum of the miss
    indicators minus (1 - tau) per sample equals the total movement of z_tau over ``step``), so the
    bound stays calibrated through bursts, level shifts and heavy tails, where a Gaussian or a fixed
    empirical quantile is not. ``z_tau`` starts at the Laplace value -ln(2(1 - tau)), with 4x the
    step at first (the excess halving every 32 samples) so that short sessions calibrate too; the
    scale starts at ``initial_scale`` x the first RTT.
    """

    levels: tuple[float, ...] = (0.5, 0.9, 0.95, 0.99)
    step: float = 0.05
    scale_halflife: float = 16.0
    initial_scale: float = 0.1

    def __post_init__(self) -> None:
        if not self.levels or any(not 0.5 <= q < 1.0 for q in self.levels) or list(self.levels) != sorted(
                set(self.levels)):
            raise ValueError(f"calibration levels must be increasing in [0.5, 1), got {self.levels}")
        if not self.step > 0 or not self.scale_halflife > 0 or not self.initial_scale > 0:
            raise ValueError("calibration step, scale_halflife and initial_scale must be > 0")


class Predictor:
    """Base: the loss policy, the calibrated upper bound (:class:`CalibSpec`) and the interface."""

    name: str = ""
    CALIB = CalibSpec()
    # Predictors that refit an AR take ``compiled`` (the refit through probe.arjit, see make_predictor).
    FITS_AR = False

    def __init__(self) -> None:
        self.n = 0
        self.lost = 0
        self._f1: float | None = None
        c = self.CALIB
        self._levels = c.levels
        self._u = [_laplace_z(q) for q in c.levels]  # the Laplace shape: quantiles linear in u
        self._z = list(self._u)
        self._step = c.step
        # the step of level tau is step * 0.05 / (1 - tau): every tracker then drifts down as fast while
        # covered, and a high level catches up after a burst in as few misses as the 0.95 one
        eta = [c.step * 0.05 / (1.0 - q) for q in c.levels]
        self._miss = [e * q for e, q in zip(eta, c.levels)]  # step up after a miss
        self._cover = [e * (1.0 - q) for e, q in zip(eta, c.levels)]  # step down after a covered sample
        self._g = 1.0 - 0.5 ** (1.0 / c.scale_halflife)
        self._scale = math.nan
        self._boost = 4.0

    @property
    def ready(self) -> bool:
        return self.n >= 1

    def update(self, rtt_ms: float) -> None:
        try:
            x = float(rtt_ms)
        except (TypeError, ValueError):
            x = math.nan
        if not _valid(x):
            self.lost += 1
            return
        if self.n:
            f = self.forecast(1)
            if math.isfinite(f):
                self._calibrate(x - f, x)
        else:
            self._scale = max(self.CALIB.initial_scale * x, 1e-3)
        self._f1 = None
        self._push(x)
        self.n += 1

    def _calibrate(self, e: float, x: float) -> None:
        s = self._scale
        z = e / s
        zs = self._z
        # A larger step while young (4x at first, half the excess every 32 samples): the Laplace start
        # may be far from this path's truth, and a short session must not stay uncalibrated.
        boost = self._boost
        if boost > 1.0:
            self._boost = 1.0 + (boost - 1.0) * 0.9786  # 0.5 ** (1 / 32)
            if self._boost < 1.001:
                self._boost = 1.0
        for i in range(len(zs)):
            if z > zs[i]:
                zs[i] += self._miss[i] * boost
            else:
                zs[i] -= self._cover[i] * boost
        a = abs(e)
        lim = 8.0 * s
        s += self._g * ((a if a < lim else lim) - s)
        floor = 1e-6 * x + 1e-6
        self._scale = s if s > floor else floor

    def forecast(self, h: int = 1) -> float:
        if h == 1:
            # The one-step forecast is asked for again by update() (calibration) and by ensembles; it
            # only changes when a sample arrives.
            if self._f1 is None:
                self._f1 = self._forecast(1) if self.n else math.nan
            return self._f1
        if h < 1:
            raise ValueError(f"horizon must be >= 1, got {h}")
        if not self.n:
            return math.nan
        return self._forecast(h)

    def upper_z(self, q: float = 0.95) -> float:
        """The tracked standardised q-quantile; between the tracked levels piecewise linear in the Laplace
        coordinate -ln(2(1 - q)) over the trackers made monotone, extrapolated beyond them."""
        if not 0.0 < q < 1.0:
            raise ValueError(f"quantile must be in (0, 1), got {q}")
        if q in self._levels:  # each tracker alone carries the coverage guarantee
            return self._z[self._levels.index(q)]
        zs = list(self._z)
        for i in range(1, len(zs)):  # the trackers are independent; a quantile cannot fall with q
            if zs[i] < zs[i - 1]:
                zs[i] = zs[i - 1]
        us = self._u
        u = _laplace_z(q)
        if len(us) == 1:
            return zs[0] + (u - us[0])
        j = 1
        while j < len(us) - 1 and u > us[j]:
            j += 1
        slope = (zs[j] - zs[j - 1]) / (us[j] - us[j - 1])
        return zs[j - 1] + slope * (u - us[j - 1])

    def forecast_upper(self, q: float = 0.95, h: int = 1) -> float:
        """A calibrated one-sided upper q-quantile of the RTT ``h`` samples ahead (ms).

        forecast(h) + z_q * scale * sqrt(h), z_q the online-calibrated quantile of the standardised
        one-step error (:class:`CalibSpec`). Calibrated for h = 1 at the tracked levels
        (0.5, 0.9, 0.95, 0.99); other q are interpolated, and h > 1 widens by sqrt(h) (a random-walk
        error growth, not calibrated). Finite from the first valid sample on.
        """
        z = self.upper_z(q)
        f = self.forecast(h)
        if not math.isfinite(f):
            return math.nan
        return f + z * self._scale * math.sqrt(h)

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
    follows level shifts at once. ``clip_mads``/``clip_floor`` set the outlier band (module doc),
    recomputed every ``band_every`` samples; ``clip_mads=0`` disables the outlier treatment.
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
    band_every: int = 16

    def __post_init__(self) -> None:
        if self.order < 1:
            raise ValueError(f"order must be >= 1, got {self.order}")
        if self.window <= self.order + 1:
            raise ValueError(f"window ({self.window}) must exceed order + 1 ({self.order + 1})")
        if self.refit_every < 1:
            raise ValueError(f"refit_every must be >= 1, got {self.refit_every}")
        if self.band_every < 1:
            raise ValueError(f"band_every must be >= 1, got {self.band_every}")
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
    """The rolling Yule-Walker AR predictor (paper eqs. 2-3) on an :class:`IncrementalYuleWalker`.

    Each sample is classified once, when it arrives, against the current outlier band, and enters the
    fitting series as it is or replaced (module doc); ``"isolated"`` decides one sample late: a value
    outside the band whose predecessor was inside is replaced at once, and restored in the series
    (``revise_last``) if the next value is outside the band too. Until the first fit (``warmup``
    samples) the forecast is the last value, so the predictor is useful from the first sample.
    """

    FITS_AR = True

    def __init__(self, spec: RollingARSpec = RollingARSpec(), name: str = "ar24", compiled: bool = True):
        super().__init__()
        self.spec, self.name = spec, name
        w = spec.window
        self._raw = np.empty(2 * w)  # raw values, for the band: always one contiguous view
        self._rend = 0
        self._yw = IncrementalYuleWalker(spec.order, w - 1 if spec.diff else w, spec.demean, compiled)
        self._since = 0
        self._lo, self._hi, self._med = -math.inf, math.inf, 0.0
        self._band_due = 0
        self.coef: np.ndarray | None = None  # a_1..a_N of the current fit
        self.sigma2 = math.nan
        self.refits = 0
        self.unstable = 0
        self.replaced = 0
        self._rev = np.zeros(spec.order)
        self._revsum = 0.0
        self._mean = 0.0
        self._last_raw = math.nan
        self._last_clean = math.nan
        self._prev_out = False
        self._prov = False  # the newest value was replaced provisionally (isolated until confirmed)
        # Called with the predictor after every accepted refit (the CLI collects Fig. 2 from it).
        self.on_refit: Callable[[RollingAR], None] | None = None

    @property
    def fitted(self) -> bool:
        return self.coef is not None

    def window(self) -> np.ndarray:
        """The last ``window`` raw values."""
        return self._raw[max(self._rend - self.spec.window, 0) : self._rend]

    def _band(self) -> None:
        s = self.spec
        win = self.window()
        n = win.shape[0]
        work = np.array(win)
        med = float(np.partition(work, n // 2)[n // 2])
        np.subtract(win, med, out=work)
        np.abs(work, out=work)
        mad = float(np.partition(work, n // 2)[n // 2])
        band = s.clip_mads * max(1.4826 * mad, s.clip_floor * abs(med))
        self._lo, self._hi, self._med = med - band, med + band, med

    def _enter(self, c: float) -> None:
        if self.spec.diff:
            if not math.isnan(self._last_clean):
                self._yw.push(c - self._last_clean)
        else:
            self._yw.push(c)
        self._last_clean = c

    def _push(self, x: float) -> None:
        s = self.spec
        w = s.window
        if self._rend == 2 * w:
            self._raw[: w - 1] = self._raw[w + 1 :]
            self._rend = w - 1
        self._raw[self._rend] = x
        self._rend += 1
        seen = self.n + 1
        if s.clip_mads > 0 and seen >= s.warmup:
            self._band_due -= 1
            if self._band_due <= 0:
                self._band()
                self._band_due = s.band_every
        out = not (self._lo <= x <= self._hi)
        c = x
        if out:
            mode = s.outliers
            if mode == "clip":
                c = min(max(x, self._lo), self._hi)
            elif mode == "hold":
                c = self._last_clean if not math.isnan(self._last_clean) else self._med
            elif self._prov:  # the previous value was outside too: both are real, restore it
                prev = self._last_raw
                if s.diff:
                    self._yw.revise_last(prev - self._last_clean)
                else:
                    self._yw.revise_last(prev)
                self._last_clean = prev
                self.replaced -= 1
            elif not self._prev_out:  # isolated until the next value says otherwise
                c = self._last_clean if not math.isnan(self._last_clean) else self._med
            if c != x:
                self.replaced += 1
        self._prov = out and c != x and s.outliers == "isolated"
        self._prev_out = out
        self._last_raw = x
        self._enter(c)
        self._since += 1
        if seen >= s.warmup and self._yw.n > s.order and (self.coef is None or self._since >= s.refit_every):
            self._refit()

    def _refit(self) -> None:
        a, stable, sigma2, mean = self._yw.fit_checked()
        self._since = 0
        self.refits += 1
        if not stable:
            self.unstable += 1  # keep the previous (stable) fit; the first fit is taken regardless
            if self.coef is not None:
                return
        self.coef, self.sigma2, self._mean = a, sigma2, mean
        self._rev = a[::-1]
        self._revsum = float(a.sum())
        if self.on_refit is not None:
            self.on_refit(self)

    def _forecast(self, h: int) -> float:
        if self.coef is None:
            return self._last_raw  # before the first fit: the last value
        p = self.spec.order
        yw = self._yw
        # the fitting series' newest p values, demeaned with the fit's mean (the window is anchored)
        rev = self._rev
        if h == 1:  # rev @ (z + anchor - mean) + mean, the constant term from the sum of the coefficients
            y = float(rev @ yw.last(p)) + (yw.anchor - self._mean) * self._revsum + self._mean
            return self._last_clean + y if self.spec.diff else y
        buf = np.empty(p + h)
        buf[:p] = yw.last(p) + (yw.anchor - self._mean)
        for j in range(h):
            buf[p + j] = rev @ buf[j : p + j]
        fut = buf[p:] + self._mean
        return float(self._last_clean + fut.sum()) if self.spec.diff else float(fut[-1])


# --- jump-aware AR (the default) --------------------------------------------------------------------


@dataclass(frozen=True)
class JumpARSpec:
    """A robust AR on the differences with a learned jump gate (see :class:`JumpAR`).

    ``order``/``window``/``refit_every``: the AR(N) on the last W differences (Yule-Walker, no mean).
    ``winsor``: differences are clipped at ``winsor`` x their running scale (mean |difference|,
    half-life ``diff_halflife``) before they enter the fit and the forecast, so a jump moves the level
    but does not teach the AR to oscillate. ``jump``: a one-step error beyond ``jump`` x the running
    error scale (half-life ``error_halflife``) is a jump. ``prior_up``/``prior_down``: pseudo-counts
    (stayed, returned) for upward and downward jumps, forgotten with half-life ``persist_halflife``
    jumps. ``follow``: below P(stay) = follow[0] a jump is ignored, above follow[1] followed, linear
    in between.
    """

    order: int = 8
    window: int = 256
    # refit every 4th sample: 18.4 vs 28.8 us per update for 78 vs 79 of 90 volatile synthetic paths
    # beating last-value and SRTT (mean MAE/last 0.972 vs 0.971), steady and shared traces unchanged
    # (43/48), coverage95 in [0.93, 0.97] on all (measured 2026-12-17, docs/predictor.md)
    refit_every: int = 4
    winsor: float = 3.0
    diff_halflife: float = 32.0
    jump: float = 5.0
    error_halflife: float = 16.0
    persist_halflife: float = 16.0
    prior_up: tuple[float, float] = (1.4, 0.6)
    prior_down: tuple[float, float] = (1.6, 0.4)
    follow: tuple[float, float] = (0.3, 0.6)

    def __post_init__(self) -> None:
        if self.order < 1 or self.window <= 2 * self.order + 2:
            raise ValueError(f"need order >= 1 and window > 2 * order + 2, got {self.order}, {self.window}")
        if self.refit_every < 1:
            raise ValueError(f"refit_every must be >= 1, got {self.refit_every}")
        for f in ("winsor", "diff_halflife", "jump", "error_halflife", "persist_halflife"):
            if not getattr(self, f) > 0:
                raise ValueError(f"{f} must be > 0, got {getattr(self, f)}")
        for f in ("prior_up", "prior_down"):
            v = getattr(self, f)
            if len(v) != 2 or not all(c > 0 for c in v):
                raise ValueError(f"{f} must be two positive pseudo-counts, got {v}")
        lo, hi = self.follow
        if not 0.0 <= lo < hi <= 1.0:
            raise ValueError(f"follow must satisfy 0 <= lo < hi <= 1, got {self.follow}")


class JumpAR(Predictor):
    """Forecast = last value + AR(N) forecast of the winsorised differences, gated at jumps.

    Volatile paths move in jumps: a handover or route change *steps* the RTT and it stays; a
    satellite reconfiguration or a timeout *spikes* it and it returns; bufferbloat ramps it up over
    many samples. Between jumps the jitter is a short-memory process the AR on differences models
    (mean reversion, the overshoot after a switch, the slope of a ramp). At a jump, whether to
    follow the new value or keep the old forecast is the question that decides the MAE, and its
    answer is a property of the path. So the predictor learns it: after each jump (one-step error
    beyond ``jump`` error scales) the next sample tells whether it stayed (nearer the jump value than
    the old forecast) or returned, and P(stay) is estimated separately for upward and downward jumps
    (a queue fills and spikes, it drains for good) from forgetful pseudo-counts. While a jump is
    unresolved the forecast is old + w (core - old) with w = P(stay) mapped through ``follow``. The
    core treats the newest value as real, so a followed level shift costs one sample, as for the
    last value, and a spike the path has taught us to ignore costs nothing twice.
    """

    FITS_AR = True

    def __init__(self, spec: JumpARSpec = JumpARSpec(), name: str = "jump-ar", compiled: bool = True):
        super().__init__()
        self.spec, self.name = spec, name
        self._yw = IncrementalYuleWalker(spec.order, spec.window, demean=False, compiled=compiled)
        self._gd = 1.0 - 0.5 ** (1.0 / spec.diff_halflife)
        self._ge = 1.0 - 0.5 ** (1.0 / spec.error_halflife)
        self._forget = 0.5 ** (1.0 / spec.persist_halflife)
        self._counts = [list(spec.prior_up), list(spec.prior_down)]
        self._x = math.nan
        self._dscale = math.nan
        self._escale = math.nan
        self._pending: tuple[bool, float] | None = None
        self._rev: np.ndarray | None = None
        self._since = 0
        self._core1: float | None = None
        self.coef: np.ndarray | None = None
        self.jumps = 0
        self.stayed = 0
        self.refits = 0

    def p_stay(self, up: bool = True) -> float:
        """The current estimate of P(a jump stays) for upward / downward jumps."""
        a, b = self._counts[0 if up else 1]
        return a / (a + b)

    def _core(self, h: int) -> float:
        if self._rev is None:
            return self._x
        p = self.spec.order
        hist = self._yw.last(p)
        if h == 1:
            return self._x + float(self._rev @ hist)
        buf = np.empty(p + h)
        buf[:p] = hist
        for j in range(h):
            buf[p + j] = self._rev @ buf[j : p + j]
        return self._x + float(buf[p:].sum())

    def _forecast(self, h: int) -> float:
        fc = self._core(h)
        if h == 1:
            self._core1 = fc
        if self._pending is None:
            return fc
        up, old = self._pending
        lo, hi = self.spec.follow
        w = (self.p_stay(up) - lo) / (hi - lo)
        w = 0.0 if w < 0.0 else (1.0 if w > 1.0 else w)
        return old + w * (fc - old)

    def _push(self, v: float) -> None:
        s = self.spec
        if self.n == 0:
            self._x = v
            self._dscale = self._escale = max(0.05 * v, 1e-3)
            return
        fcore = self._core1 if self._core1 is not None else self._core(1)
        self._core1 = None
        floor = 1e-6 * v + 1e-6
        if self._pending is not None:
            up, old = self._pending
            stay = abs(v - self._x) < abs(v - old)
            c = self._counts[0 if up else 1]
            prior = s.prior_up if up else s.prior_down
            f = self._forget
            c[0] = prior[0] + (c[0] - prior[0]) * f + (1.0 if stay else 0.0)
            c[1] = prior[1] + (c[1] - prior[1]) * f + (0.0 if stay else 1.0)
            self.stayed += stay
            self._pending = None
        else:
            e = v - fcore
            ae = e if e >= 0.0 else -e
            es = self._escale
            thr = s.jump * es
            if ae > thr:
                self._pending = (e > 0, fcore)
                self.jumps += 1
            lim = 2.0 * thr
            es += self._ge * ((ae if ae < lim else lim) - es)
            self._escale = es if es > floor else floor
        d = v - self._x
        ad = d if d >= 0.0 else -d
        ds = self._dscale
        lim = s.winsor * ds
        dc = lim if d > lim else (-lim if d < -lim else d)
        lim2 = 2.0 * lim
        ds += self._gd * ((ad if ad < lim2 else lim2) - ds)
        self._dscale = ds if ds > floor else floor
        self._yw.push(dc)
        self._x = v
        self._since += 1
        if self._yw.n >= 2 * s.order + 2 and (self._rev is None or self._since >= s.refit_every):
            a, stable, _, _ = self._yw.fit_checked()
            self._since = 0
            self.refits += 1
            if stable:
                self.coef = a
                self._rev = a[::-1]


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
    FITS_AR = True

    def __init__(self, spec: AdaptiveSpec = AdaptiveSpec(), name: str = "adaptive", compiled: bool = True):
        super().__init__()
        self.spec, self.name = spec, name
        self.members = [make_predictor(c, compiled=compiled) for c in spec.candidates]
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
    "jump-ar": (JumpAR, JumpARSpec()),
}

PREDICTOR_NAMES: tuple[str, ...] = tuple(_REGISTRY)


def default_spec(name: str) -> Any:
    """The frozen spec a name stands for (to inspect or to ``dataclasses.replace``)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown predictor {name!r}; known: {', '.join(_REGISTRY)}")
    return _REGISTRY[name][1]


def make_predictor(name: str, spec: Any = None, *, compiled: bool = True, **overrides: Any) -> Predictor:
    """A fresh predictor by name; ``overrides`` replace fields of its default spec (unknown -> ValueError).

    A complete ``spec`` of the right type may be passed instead (e.g. AR with another order); the
    predictor still reports ``name``. ``compiled``: AR refits through the compiled kernel
    (:mod:`probe.arjit`, numba, loaded here once per process) where available; False keeps numba out of
    the process and refits on the numpy path (the same fits to rounding).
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
    return cls(spec, name, compiled=compiled) if cls.FITS_AR else cls(spec, name)
