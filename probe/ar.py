"""Autoregressive AR(N) model of the RTT fitted by Yule-Walker (paper eqs. 2-3). Pure: no I/O, no clock.

    x[n] = sum_{i=1..N} a_i x[n-i] + w[n],    E[w[n] w[n]] = sigma_w^2           (eqs. 2, 3)

with x the (optionally demeaned) RTT. The coefficients solve the Yule-Walker system R a = r, where
r[k] is the *biased* autocovariance (divided by the window length n, statsmodels' ``method="mle"``)
and R the N x N symmetric Toeplitz matrix of r[0..N-1]. The biased estimate keeps R positive
definite, so the fitted model is stable (all reflection coefficients |k_i| < 1) unless the window is
degenerate; :attr:`ARFit.stable` checks it.

The Toeplitz system is solved by Levinson-Durbin in O(N^2). Two implementations exist here:
:func:`levinson_durbin` (our own recursion, pure Python, returns every intermediate order, which
order selection needs) and scipy's compiled Levinson kernel, the one ``scipy.linalg.solve_toeplitz``
calls after its argument checks. Measured for N = 24, W = 256 on the project machine (2 shared
cores): own recursion ~110-180 us, ``solve_toeplitz`` ~45-75 us, the kernel called directly ~5 us
(the autocovariance takes ~7 us). So :meth:`ARSpec.fit` calls the kernel directly and falls back to
``solve_toeplitz`` if a scipy release moves it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import as_strided
from scipy.linalg import solve_toeplitz

try:  # the compiled kernel behind scipy.linalg.solve_toeplitz (private, present since scipy 0.17)
    from scipy.linalg._solve_toeplitz import levinson as _scipy_levinson
except ImportError:  # pragma: no cover - depends on the scipy release
    _scipy_levinson = None
# The kernel is a Cython fused function; its float64 specialisation skips the per-call type dispatch.
_levinson64 = getattr(_scipy_levinson, "__signatures__", {}).get("float64_t", _scipy_levinson)


def autocovariance(x: np.ndarray, maxlag: int, demean: bool = True) -> tuple[np.ndarray, float]:
    """Biased autocovariance r[0..maxlag] (divided by n) and the mean that was removed (0.0 if not)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    if x.ndim != 1 or n <= maxlag:
        raise ValueError(f"need a 1-D history longer than {maxlag} samples, got shape {x.shape}")
    buf = np.zeros(n + maxlag)
    mean = float(np.add.reduce(x)) / n if demean else 0.0
    xd = buf[:n]
    np.subtract(x, mean, out=xd)
    # Row k of this view is xd shifted by k with zeros behind: one matrix-vector product gives all lags.
    lagged = as_strided(buf, shape=(maxlag + 1, n), strides=(buf.strides[0], buf.strides[0]), writeable=False)
    r = lagged @ xd
    r *= 1.0 / n
    return r, mean


def levinson_durbin(r: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Our own Levinson-Durbin recursion on autocovariances r[0..order].

    Returns ``(a, sigma2, k)``: ``a`` the order-``order`` coefficients a_1..a_N, ``sigma2[p]`` the
    innovation variance of the order-p fit for p = 0..order (what AIC/BIC need), ``k`` the reflection
    coefficients (= partial autocorrelations) k_1..k_N. If the recursion meets a non-positive error
    (a singular window) the higher orders are left at zero and their variance repeats the last one.
    """
    rr = [float(v) for v in np.asarray(r, dtype=np.float64)[: order + 1]]
    if len(rr) < order + 1:
        raise ValueError(f"need {order + 1} autocovariances, got {len(rr)}")
    a: list[float] = []
    err = rr[0]
    sig = [err]
    refl: list[float] = []
    for p in range(1, order + 1):
        if not err > 0.0:
            break
        acc = rr[p]
        for i in range(p - 1):
            acc -= a[i] * rr[p - 1 - i]
        kp = acc / err
        a = [a[i] - kp * a[p - 2 - i] for i in range(p - 1)] + [kp]
        err *= 1.0 - kp * kp
        sig.append(err)
        refl.append(kp)
    got = len(a)
    a_out = np.zeros(order)
    a_out[:got] = a
    k_out = np.zeros(order)
    k_out[:got] = refl
    sig_out = np.full(order + 1, sig[-1])
    sig_out[: len(sig)] = sig
    return a_out, sig_out, k_out


def _solve(r: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients and reflection coefficients of the Yule-Walker system for autocovariances r."""
    if order == 0:
        return np.zeros(0), np.zeros(0)
    if _scipy_levinson is not None:
        # The kernel takes the Toeplitz matrix as [r_{N-1} .. r_1, r_0 .. r_{N-1}].
        c = np.concatenate((r[order - 1 : 0 : -1], r[:order]))
        try:
            a, k = _scipy_levinson(c, np.ascontiguousarray(r[1 : order + 1]))
            return a, k[1:]
        except np.linalg.LinAlgError:
            pass
    else:  # pragma: no cover
        try:
            a = solve_toeplitz(r[:order], r[1 : order + 1], check_finite=False)
            _, _, k = levinson_durbin(r, order)
            return a, k
        except np.linalg.LinAlgError:
            pass
    a, _, k = levinson_durbin(r, order)  # singular: our recursion stops at the last sound order
    return a, k


@dataclass(frozen=True)
class ARFit:
    """One fitted AR(N) model. ``coef[i-1]`` is a_i (eq. 2); ``sigma2`` the noise variance (eq. 3)."""

    order: int
    demean: bool
    coef: np.ndarray
    sigma2: float
    mean: float
    reflection: np.ndarray
    n: int

    @property
    def stable(self) -> bool:
        """All reflection coefficients inside the unit circle <=> all AR poles inside it (Schur-Cohn)."""
        k = self.reflection
        return bool(np.all(np.isfinite(self.coef)) and np.all(np.abs(k) < 1.0))

    def poles(self) -> np.ndarray:
        """Roots of z^N - a_1 z^{N-1} - ... - a_N (the AR poles); stable iff all |pole| < 1."""
        return np.roots(np.concatenate(([1.0], -self.coef)))

    def forecast(self, history: np.ndarray, h: int = 1) -> np.ndarray:
        """Forecasts of the next ``h`` values after ``history`` (iterating eq. 2 with w = 0).

        ``history`` is in the original units (e.g. ms); its last N values are used. Returns an array of
        length ``h``: element j is the (j+1)-step-ahead forecast.
        """
        if h < 1:
            raise ValueError(f"horizon must be >= 1, got {h}")
        x = np.asarray(history, dtype=np.float64)
        n = self.order
        if x.ndim != 1 or x.shape[0] < n:
            raise ValueError(f"need at least {n} past values to forecast an AR({n})")
        buf = np.empty(n + h)
        buf[:n] = x[x.shape[0] - n :]
        buf[:n] -= self.mean
        rev = self.coef[::-1]
        for j in range(h):
            buf[n + j] = rev @ buf[j : n + j]
        return buf[n:] + self.mean


@dataclass(frozen=True)
class ARSpec:
    """An AR(``order``) model fitted by Yule-Walker; ``demean`` removes the window mean first."""

    order: int = 24
    demean: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.order, int) or isinstance(self.order, bool) or self.order < 1:
            raise ValueError(f"AR order must be a positive integer, got {self.order!r}")

    def fit(self, history: np.ndarray) -> ARFit:
        """Fit on ``history`` (needs more than ``order`` samples, all finite)."""
        x = np.asarray(history, dtype=np.float64)
        if x.ndim != 1 or x.shape[0] <= self.order:
            raise ValueError(f"AR({self.order}) needs more than {self.order} samples, got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("history must be finite (drop lost samples before fitting)")
        r, mean = autocovariance(x, self.order, self.demean)
        return self._from_acov(r, mean, x.shape[0])

    def _from_acov(self, r: np.ndarray, mean: float, n: int) -> ARFit:
        # A constant window has r[0] = 0: no correlation to model, the forecast is the mean.
        if not r[0] > 1e-300:
            z = np.zeros(self.order)
            return ARFit(self.order, self.demean, z, 0.0, mean, z.copy(), n)
        a, k = _solve(r, self.order)
        sigma2 = float(r[0] - r[1 : self.order + 1] @ a)
        a.setflags(write=False)
        k.setflags(write=False)
        return ARFit(self.order, self.demean, a, max(sigma2, 0.0), mean, k, n)


def select_order(history: np.ndarray, max_order: int, criterion: str = "bic", demean: bool = True) -> int:
    """The order 0..max_order minimising AIC (n ln s2 + 2p) or BIC (n ln s2 + p ln n) of the YW fits.

    One Levinson-Durbin pass gives the innovation variance of every order, so this costs one fit.
    """
    if criterion not in ("aic", "bic"):
        raise ValueError(f"criterion must be 'aic' or 'bic', got {criterion!r}")
    x = np.asarray(history, dtype=np.float64)
    r, _ = autocovariance(x, max_order, demean)
    n = x.shape[0]
    if not r[0] > 0:
        return 0
    _, s2, _ = levinson_durbin(r, max_order)
    pen = 2.0 if criterion == "aic" else math.log(n)
    p = np.arange(max_order + 1)
    score = n * np.log(np.maximum(s2, 1e-300)) + pen * p
    return int(np.argmin(score))


class YuleWalkerKernel:
    """The allocation-light Yule-Walker refit used by the rolling predictors and the benchmark.

    Same arithmetic as :meth:`ARSpec.fit` (biased autocovariance, Levinson), but the buffer is made once
    for windows of up to ``max_window`` samples. One ``np.correlate`` of the zero-padded, demeaned window
    with itself yields r[N-1..1], r[0], r[1..N] in exactly the layout the Levinson kernel takes, so a
    refit is a handful of numpy calls. ``fit(x)`` returns ``(coef, reflection, sigma2, mean)``.
    """

    def __init__(self, order: int, max_window: int, demean: bool = True):
        if order < 1 or max_window <= order:
            raise ValueError(f"need 1 <= order < max_window, got order={order}, max_window={max_window}")
        self.order = order
        self.max_window = max_window
        self.demean = demean
        # [N-1 zeros][window][N zeros]: correlating against the window gives lags -(N-1)..N.
        self._buf = np.zeros(max_window + 2 * order - 1)
        self._ones = np.ones(max_window)  # x @ ones is a BLAS dot: half the time of np.sum here

    def fit(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        n = x.shape[0]
        p = self.order
        if not p < n <= self.max_window:
            raise ValueError(f"window of {n} samples outside ({p}, {self.max_window}]")
        buf = self._buf
        if n < self.max_window:
            buf[p - 1 + n :] = 0.0
        mean = float(x @ self._ones[:n]) / n if self.demean else 0.0
        xd = buf[p - 1 : p - 1 + n]
        np.subtract(x, mean, out=xd)
        # out[j] = n * r[|j - (N-1)|]; the 1/n cancels in the coefficients.
        out = np.correlate(buf[: n + 2 * p - 1], xd, "valid")
        r0 = out[p - 1]
        if not r0 > 1e-300:
            z = np.zeros(p)
            return z, z.copy(), 0.0, mean
        rhs = out[p:]
        if _scipy_levinson is not None:
            try:
                a, k = _scipy_levinson(out[: 2 * p - 1], rhs)
                return a, k[1:], max(float(r0 - rhs @ a) / n, 0.0), mean
            except np.linalg.LinAlgError:
                pass
        r = out[p - 1 :] / n
        a, k = _solve(r, p)
        return a, k, max(float(r[0] - r[1:] @ a), 0.0), mean


class IncrementalYuleWalker:
    """Rolling Yule-Walker AR(``order``) over the last ``window`` values, updated sample by sample.

    The lag sums S[k] = sum_t z_t z_{t-k} (k = 0..N) of the anchored window z = y - c are kept up to
    date: a new value adds its N + 1 lag products, the value leaving the window subtracts its own
    (O(N) per sample instead of the O(N W) autocovariance of :class:`YuleWalkerKernel`). So are P[k]
    and Q[k], the sums of the first and the last k values. :meth:`fit` turns them into the biased
    autocovariance of the *demeaned* window exactly,

        n r[k] = S[k] + m (P[k] + Q[k]) - (2 T m - n m^2) - m^2 k,     m = T / n, T = sum z,

    one matrix-vector product over the stacked rows [S, P, Q, 1, k], and solves the Toeplitz system
    with the compiled Levinson kernel (O(N^2)), so the coefficients are those of
    ``statsmodels.regression.linear_model.yule_walker(window, N, method="mle", demean=...)``.

    Rounding: adding and subtracting products accumulates error proportional to their size. So the
    sums are recomputed from the window (and the anchor c moved to the window mean) every ``window``
    values, and earlier whenever the magnitude added since the last recomputation exceeds
    ``1e4 x n r[0]`` or the anchor is far from the mean (``n m^2 > 1e3 x n r[0]``): the relative
    error of r stays near 1e-12, and a window with a huge spike passing through is simply recomputed
    more often. ``recomputes`` counts them.

    ``revise_last(y)`` replaces the newest value (an outlier rule that decides one sample late).
    """

    def __init__(self, order: int, window: int, demean: bool = True):
        if order < 1 or window <= order + 1:
            raise ValueError(f"need 1 <= order < window - 1, got order={order}, window={window}")
        self.order, self.window, self.demean = order, window, demean
        p1 = order + 1
        self._buf = np.zeros(2 * window)  # the window is always the contiguous view [end - n, end)
        self._end = 0
        self.n = 0
        self._c = 0.0  # anchor: z = y - c
        # rows S, P, Q, 1, k (P has one element more, so that it can slide: see push)
        self._M = np.zeros((5, p1))
        self._M[3] = 1.0
        self._M[4] = np.arange(p1)
        self._S, self._P, self._Q = self._M[0], self._M[1], self._M[2]
        self._Pl = 0.0  # P[N + 1]: the sum of the first N + 1 values (P slides onto it)
        self._coef = np.zeros(5)
        self._T = 0.0
        self._mag = 0.0
        self._since = 0
        self._tmp = np.empty(p1)
        # [r_{N-1} .. r_1, r_0 .. r_{N-1}]: the layout of the Levinson kernel's Toeplitz argument
        self._lev_idx = np.concatenate((np.arange(order - 1, 0, -1), np.arange(order)))
        self.recomputes = 0

    def values(self) -> np.ndarray:
        """The window in the original units (a copy)."""
        return self._buf[self._end - self.n : self._end] + self._c

    def last(self, m: int) -> np.ndarray:
        """The newest ``m`` values of the anchored window (z, i.e. minus the anchor), a view."""
        return self._buf[self._end - m : self._end]

    @property
    def anchor(self) -> float:
        return self._c

    def push(self, y: float) -> None:
        z = y - self._c
        p1 = self.order + 1
        buf = self._buf
        tmp = self._tmp
        S = self._S
        n = self.n
        end = self._end
        if n == self.window:
            start = end - n
            old = buf[start]
            np.multiply(buf[start : start + p1], old, out=tmp)
            S -= tmp
            self._T -= old
            self._mag += old * old
            # P[k] of the window without `old` = P[k + 1] - old; the new last element adds one value
            P = self._P
            np.subtract(P[2:], old, out=P[1:-1])
            pl = self._Pl - old
            P[-1] = pl
            self._Pl = pl + buf[start + p1]
            if end == 2 * self.window:  # shift the window down (once every W values)
                buf[: n - 1] = buf[start + 1 : end]
                end = n - 1
        else:
            n += 1
            self.n = n
        buf[end] = z
        end += 1
        self._end = end
        if n > p1:
            np.multiply(buf[end - 1 : end - p1 - 1 : -1], z, out=tmp)
            S += tmp
        else:
            np.multiply(buf[end - n : end][::-1], z, out=tmp[:n])
            S[:n] += tmp[:n]
            if n < p1:  # the head of the window is still growing
                self._P[n] = self._P[n - 1] + z
            else:
                self._Pl = self._P[-1] + z
        Q = self._Q
        np.add(Q[:-1], z, out=Q[1:])  # the last k values: the newest one plus the last k - 1
        self._T += z
        self._mag += z * z
        self._since += 1
        if self._since >= self.window:
            self.recompute()

    def revise_last(self, y: float) -> None:
        """Replace the newest value by ``y`` (O(N))."""
        n = self.n
        if n == 0:
            raise ValueError("no value to revise")
        end = self._end
        old = self._buf[end - 1]
        z = y - self._c
        dz = z - old
        p1 = self.order + 1
        m = min(p1, n)
        S = self._S
        S[0] += z * z - old * old
        if m > 1:
            np.multiply(self._buf[end - m : end - 1][::-1], dz, out=self._tmp[: m - 1])
            S[1:m] += self._tmp[: m - 1]
        self._buf[end - 1] = z
        self._T += dz
        self._mag += z * z + old * old
        self._Q[1:] += dz  # every "last k" sum holds the newest value
        if n < p1:  # ... and so do the "first k" sums that reach it
            self._P[n:] += dz
        if n <= p1:
            self._Pl += dz

    def recompute(self) -> None:
        """Exact lag sums from the window, re-anchored at its mean (or 0 without demeaning)."""
        n = self.n
        self._since = 0
        self._mag = 0.0
        self.recomputes += 1
        if n == 0:
            return
        w = self._buf[self._end - n : self._end]
        if self.demean:
            shift = float(w.sum()) / n
            w -= shift
            self._c += shift
        p1 = self.order + 1
        m = min(p1, n)
        S = self._S
        S[:] = 0.0
        S[:m] = [float(w[k:] @ w[: n - k]) for k in range(m)]
        P, Q = self._P, self._Q
        # P[k] / Q[k]: the sums of the first / last min(k, n) values, k = 0..N (P[N + 1] in _Pl)
        head = np.concatenate(([0.0], np.add.accumulate(w[: min(p1, n)])))
        P[:] = head[np.minimum(np.arange(p1), head.size - 1)]
        self._Pl = float(head[-1])
        tail = np.concatenate(([0.0], np.add.accumulate(w[::-1][: min(p1 - 1, n)])))
        Q[:] = tail[np.minimum(np.arange(p1), tail.size - 1)]
        self._T = float(w.sum())

    def _lagsums(self) -> tuple[np.ndarray, float]:
        """``n r[0..N]`` (unscaled: the coefficients do not need the 1/n) and the mean removed."""
        n = self.n
        p = self.order
        if n <= p:
            raise ValueError(f"need more than {p} values, have {n}")
        m = self._T / n if self.demean else -self._c
        T = self._T
        r0n = self._S[0] - m * (2 * T) + n * m * m
        if self._mag > 1e4 * r0n or n * m * m > 1e3 * r0n:
            self.recompute()
            T = self._T
            m = T / n if self.demean else -self._c
        M = self._M
        c = self._coef
        c[0] = 1.0
        c[1] = c[2] = m
        c[3] = n * m * m - 2.0 * T * m
        c[4] = -m * m
        return c @ M, (m + self._c if self.demean else 0.0)

    def autocovariance(self) -> tuple[np.ndarray, float]:
        """Biased autocovariance r[0..N] of the (demeaned if ``demean``) window, and the mean removed."""
        rn, mean = self._lagsums()
        return rn / self.n, mean

    def fit(self, sigma2: bool = True) -> tuple[np.ndarray, np.ndarray, float, float]:
        """``(coef, reflection, sigma2, mean)`` of the window's Yule-Walker AR(N) fit (as
        :meth:`YuleWalkerKernel.fit`); all-zero coefficients for a constant window. ``sigma2=False``
        skips the noise variance (returned as NaN) for callers that do not use it."""
        r, mean = self._lagsums()
        p = self.order
        n = self.n
        # A constant window (r0 at rounding level): no correlation to model, the forecast is the mean.
        if not r[0] > 1e-300 or not r[0] > 1e-12 * abs(self._S[0]):
            z = np.zeros(p)
            return z, z.copy(), 0.0, mean
        rhs = r[1:]
        if _levinson64 is not None:
            try:
                a, k = _levinson64(r.take(self._lev_idx), rhs)
                return a, k[1:], max(float(r[0] - rhs @ a) / n, 0.0) if sigma2 else math.nan, mean
            except np.linalg.LinAlgError:
                pass
        a, k = _solve(r / n, p)
        return a, k, max(float(r[0] - rhs @ a) / n, 0.0), mean
