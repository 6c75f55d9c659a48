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

from probe import arjit

try:  # the compiled kernel behind scipy.linalg.solve_toeplitz (private, present since scipy 0.17)
    from scipy.linalg._solve_toeplitz import levinson as _scipy_levinson
except ImportError:  # pragma: no cover - depends on the scipy release
    _scipy_levinson = None
# The kernel is a Cython fused function; its float64 specialisation skips the per-call type dispatch.
_levinson64 = getattr(_scipy_levinson, "__signatures__", {}).get("float64_t", _scipy_levinson)
try:  # LAPACK's Cholesky solve (public scipy API); only a fallback path runs without it
    from scipy.linalg.lapack import dposv as _dposv
except ImportError:  # pragma: no cover
    _dposv = None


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
    date: a new value adds its N + 1 lag products, the values leaving the window subtract theirs
    (O(N) per sample instead of the O(N W) autocovariance of :class:`YuleWalkerKernel`). The update
    is lazy: :meth:`push` only stores the value (and a running prefix sum when demeaning), and the
    next fit folds all pending values in at once with two ``np.correlate`` calls (the newest ``b``
    values against their N predecessors, the ``b`` leaving values against their N successors). That
    is the same arithmetic as one update per sample, but a predictor refitting every 4th sample pays
    the numpy call overhead once per fit, not per sample. With the prefix sums C of z, the biased
    autocovariance of the *demeaned* window is, exactly,

        n r[k] = S[k] + m (C[s + k] - C[e - k]) - m^2 k,      m = T / n, T = C[e] - C[s]

    for the window z[s:e] (the first-k and last-k sums of the demeaning identity written through C;
    the constant terms cancel at m = T / n): one matrix-vector product over the rows [S, D, -k].

    Two solvers: :meth:`fit` (the compiled Levinson kernel, O(N^2), with the reflection coefficients)
    and :meth:`fit_checked` (one LAPACK ``dposv`` on the (N+1) x (N+1) Toeplitz matrix of r[0..N]:
    its Cholesky factorisation succeeds iff that matrix is positive definite, iff every reflection
    coefficient is inside the unit circle, i.e. the fit is stable; the first column of the inverse
    is [1, -a_1 .. -a_N] / sigma^2). Both give the coefficients of
    ``statsmodels.regression.linear_model.yule_walker(window, N, method="mle", demean=...)`` to 1e-10.
    With ``compiled`` (numba, :mod:`probe.arjit`; ``use_jit`` tells whether it loaded) both first
    try the whole refit in one compiled call (fold, autocovariance, Durbin's recursion), which returns
    stable fits only; a constant, unstable or singular window still goes through the solvers above.

    Rounding: adding and subtracting products accumulates error proportional to their size. So the
    sums are recomputed from the window (and the anchor c moved to the window mean) every ``window``
    values, and earlier whenever the magnitude added since the last recomputation exceeds
    ``1e4 x n r[0]`` or the anchor is far from the mean (``n m^2 > 1e3 x n r[0]``): the relative
    error of r stays near 1e-12, and a window with a huge spike passing through is simply recomputed
    more often. ``recomputes`` counts them.

    ``revise_last(y)`` replaces the newest value (an outlier rule that decides one sample late).
    """

    def __init__(self, order: int, window: int, demean: bool = True, compiled: bool = True):
        if order < 1 or window <= order + 1:
            raise ValueError(f"need 1 <= order < window - 1, got order={order}, window={window}")
        self.order, self.window, self.demean = order, window, demean
        p, p1 = order, order + 1
        # The window is always the contiguous view buf[end - n : end]. The first value goes to index p,
        # behind p zeros, so the products of a growing window with "values before it" are zero.
        self._cap = 2 * window + p
        self._buf = np.zeros(self._cap)
        self._cs = np.zeros(self._cap + 1)  # prefix sums: cs[i + 1] - cs[i] = buf[i] (demean only)
        self._pad = np.zeros(window + p)  # scratch for the exact recomputation
        self._end = p
        self.n = 0
        self._e0 = self._s0 = p  # the lag sums cover buf[s0:e0]; buf[e0:end] are pending
        # At most window - N values pending: then a pair of a pending value and its partner is never
        # split across the window start (see _sync).
        self._maxpend = window - p
        self._c = 0.0  # anchor: z = y - c
        self._cum = 0.0  # cs[end]
        # rows S, D, -k; n r = [1, m, m^2] @ M
        self._M = np.zeros((3, p1))
        self._M[2] = -np.arange(p1)
        self._S = self._M[0]
        self._coef = np.ones(3)
        self._mag = 0.0
        self._since = 0
        # [r_{N-1} .. r_1, r_0 .. r_{N-1}]: the layout of the Levinson kernel's Toeplitz argument
        self._lev_idx = np.concatenate((np.arange(order - 1, 0, -1), np.arange(order)))
        # |i - j| for the (N+1) x (N+1) Toeplitz matrix of r[0..N], and its right-hand side e_1
        self._toep = np.abs(np.subtract.outer(np.arange(p1), np.arange(p1)))
        self._e1 = np.zeros(p1)
        self._e1[0] = 1.0
        self.recomputes = 0
        self._rn = np.zeros(p1)  # scratch of the compiled refit: n r[0..N]
        self._kernel = arjit.kernel() if compiled else None

    @property
    def use_jit(self) -> bool:
        """Whether fits try the compiled refit (:mod:`probe.arjit`) first. Set False for the numpy path;
        set True loads numba (once per process) and stays False where it is unavailable."""
        return self._kernel is not None

    @use_jit.setter
    def use_jit(self, on: bool) -> None:
        self._kernel = arjit.kernel() if on else None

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
        e = self._end
        if e == self._cap:
            e = self._shift()
        self._buf[e] = z
        e += 1
        self._end = e
        if self.n < self.window:
            self.n += 1
        if self.demean:
            cum = self._cum + z
            self._cum = cum
            self._cs[e] = cum
        self._since += 1
        if self._since >= self.window:
            self.recompute()
        elif e - self._e0 >= self._maxpend:
            self._sync()

    def _shift(self) -> int:
        """Move buf[s0:end] (the summed window and the pending values) to the front (once every
        ~W values); returns the new end."""
        s0, e = self._s0, self._end
        k = e - s0
        self._buf[:k] = self._buf[s0:e]
        if self.demean:
            cs = self._cs
            base = float(cs[s0])
            np.subtract(cs[s0 : e + 1], base, out=cs[: k + 1])
            self._cum -= base
        self._e0 -= s0
        self._s0 = 0
        self._end = k
        return k

    def _sync(self) -> None:
        """Fold the pending values into the lag sums (and the values that left since the last sync
        out of them).

        New pairs: each pending value z_u with z_{u-k}, k = 0..N. Since at most W - N values are
        pending, u - k is inside the current window (or, while it is still filling, in the zeros in
        front of it). Leaving pairs: each value z_a that left with z_{a+k}; a + k is older than every
        pending value, so each pair in the old sums but not in the new ones is subtracted once.
        """
        e, e0 = self._end, self._e0
        if e == e0:
            return
        buf, p, S = self._buf, self.order, self._S
        s, s0 = e - self.n, self._s0
        new = np.correlate(buf[e0 - p : e], buf[e0:e])  # new[j]: the lag-(N - j) products
        S += new[::-1]
        mag = float(new[p])
        if s > s0:
            old = np.correlate(buf[s0 : s + p], buf[s0:s])  # old[k]: the lag-k products
            S -= old
            mag += float(old[0])
        self._mag += mag
        self._e0, self._s0 = e, s

    def revise_last(self, y: float) -> None:
        """Replace the newest value by ``y`` (O(N))."""
        n = self.n
        if n == 0:
            raise ValueError("no value to revise")
        e = self._end
        buf = self._buf
        old = float(buf[e - 1])
        z = y - self._c
        dz = z - old
        buf[e - 1] = z
        if self.demean:
            self._cum += dz
            self._cs[e] = self._cum
        if self._e0 == e:  # already in the lag sums: correct its products
            m = min(self.order + 1, n)
            S = self._S
            S[0] += z * z - old * old
            if m > 1:
                S[1:m] += buf[e - 2 : e - m - 1 : -1] * dz
            self._mag += z * z + old * old

    def recompute(self) -> None:
        """Exact lag sums from the window, re-anchored at its mean (or 0 without demeaning)."""
        n = self.n
        self._since = 0
        self._mag = 0.0
        self.recomputes += 1
        e = self._end
        s = e - n
        self._e0, self._s0 = e, s
        if n == 0:
            return
        w = self._buf[s:e]
        if self.demean:
            shift = float(w.sum()) / n
            w -= shift
            self._c += shift
            cs = self._cs
            cs[s] = 0.0
            np.add.accumulate(w, out=cs[s + 1 : e + 1])
            self._cum = float(cs[e])
        p = self.order
        pad = self._pad
        pad[:n] = w
        pad[n : n + p] = 0.0
        self._S[:] = np.correlate(pad[: n + p], w)  # S[k] = sum_i w[i + k] w[i]

    def _lagsums(self) -> tuple[np.ndarray, float]:
        """``n r[0..N]`` (unscaled: the coefficients do not need the 1/n) and the mean removed.
        The array may be the internal lag sums: read it, do not keep or change it."""
        n = self.n
        p = self.order
        if n <= p:
            raise ValueError(f"need more than {p} values, have {n}")
        self._sync()
        S = self._S
        if not self.demean:  # the anchor stays 0: r is the lag sums
            if self._mag > 1e4 * S[0]:
                self.recompute()
            return S, 0.0
        e = self._end
        s = e - n
        cs = self._cs
        T = self._cum - cs.item(s)
        m = T / n
        r0n = S.item(0) - T * m
        if self._mag > 1e4 * r0n or n * m * m > 1e3 * r0n:
            self.recompute()
            T = self._cum - cs.item(s)
            m = T / n
        M = self._M
        np.subtract(cs[s : s + p + 1], cs[e : e - p - 1 : -1], out=M[1])
        c = self._coef
        c[1] = m
        c[2] = m * m
        return np.dot(c, M), m + self._c

    def autocovariance(self) -> tuple[np.ndarray, float]:
        """Biased autocovariance r[0..N] of the (demeaned if ``demean``) window, and the mean removed."""
        rn, mean = self._lagsums()
        return rn / self.n, mean

    def _degenerate(self, r: np.ndarray) -> bool:
        # A constant window (r0 at rounding level): no correlation to model, the forecast is the mean.
        r0 = r.item(0)
        return not r0 > 1e-300 or not r0 > 1e-12 * abs(self._S.item(0))

    def _compiled(self) -> tuple[np.ndarray, np.ndarray, float, float] | None:
        """The whole refit in one compiled call (:mod:`probe.arjit`): ``(coef, reflection, sigma2,
        mean)`` of a stable fit, or None when the numpy path must decide (numba absent, a constant
        window, an unstable or singular fit). Re-anchors first if the rounding guard asks for it."""
        refit = self._kernel
        if refit is None or self.n <= self.order:
            return None
        p = self.order
        a, k = np.empty(p), np.empty(p)
        for _ in range(2):
            e = self._end
            status, self._mag, s2, m = refit(self._buf, self._cs, self._S, self._rn, a, k, self._e0, e, self._s0,
                                             self.n, self.demean, self._cum, self._mag)
            self._e0, self._s0 = e, e - self.n
            if status == arjit.OK:
                return a, k, s2, m + self._c
            if status != arjit.RECOMPUTE:
                return None
            self.recompute()  # then the sums are exact and the guard cannot fire again
        return None  # pragma: no cover - a recomputed window passes the guard

    def fit(self, sigma2: bool = True) -> tuple[np.ndarray, np.ndarray, float, float]:
        """``(coef, reflection, sigma2, mean)`` of the window's Yule-Walker AR(N) fit (as
        :meth:`YuleWalkerKernel.fit`) by Levinson; all-zero coefficients for a constant window.
        ``sigma2=False`` skips the noise variance (returned as NaN) for callers that do not use it."""
        got = self._compiled()
        if got is not None:
            return got
        r, mean = self._lagsums()
        p = self.order
        n = self.n
        if self._degenerate(r):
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

    def fit_checked(self) -> tuple[np.ndarray, bool, float, float]:
        """``(coef, stable, sigma2, mean)``: the same fit as :meth:`fit`, with ``stable`` (every
        reflection coefficient inside the unit circle) instead of the reflection coefficients.

        One LAPACK ``dposv`` on the (N+1) x (N+1) Toeplitz matrix R of r[0..N] solves R x = e_1:
        x = [1, -a_1 .. -a_N] / (n sigma^2). The Cholesky factorisation inside it succeeds iff R is
        positive definite, i.e. iff the fit is stable. Measured (bench_ar): half the time of the
        Levinson kernel call at N = 8, a fifth less at N = 24, where the kernel's fixed cost
        (argument checks, four output allocations) dominates. If R is not positive definite (a
        singular or rounding-level window), :meth:`fit` decides, as before.
        """
        got = self._compiled()
        if got is not None:  # the compiled recursion only returns stable fits
            return got[0], True, got[2], got[3]
        r, mean = self._lagsums()
        if self._degenerate(r):
            return np.zeros(self.order), True, 0.0, mean
        if _dposv is not None:
            # r.take(...) is symmetric, so its transpose is the Fortran-ordered matrix dposv works in
            x, info = _dposv(r.take(self._toep).T, self._e1, overwrite_a=1)[1:]
            if info == 0:
                x0 = x.item(0)
                return x[1:] * (-1.0 / x0), True, 1.0 / (self.n * x0), mean
        a, k, s2, mean = self.fit()
        return a, bool(np.all(np.abs(k) < 1.0)), s2, mean
