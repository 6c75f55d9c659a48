"""The incremental Yule-Walker refit compiled in one call (numba), for :class:`probe.ar.IncrementalYuleWalker`.

Why compiled: the refit is a few hundred flops (N = 24), but from Python each step is a numpy call of
0.5-1 us whatever its size, and the fastest solve reachable from numpy/scipy (one LAPACK ``dposv``, or
scipy's Levinson kernel) alone costs 1/30-1/38 of a statsmodels refit (docs/benchmarks.md). One compiled
function that folds the pending lag products in (O(N) per sample), forms the autocovariance of the
demeaned window from the lag and prefix sums and runs Durbin's recursion (O(N^2)) costs about one call.

Same arithmetic as the numpy path of :class:`~probe.ar.IncrementalYuleWalker` (``_sync``, ``_lagsums``, a
Levinson solve); only the summation order differs (rounding level). Whatever the kernel cannot decide
alone goes back to that path: a re-anchoring (``recompute``), a degenerate (constant) window, and any fit
whose recursion meets a reflection coefficient outside the open unit circle (unstable or singular: the
numpy path decides what to return, as before). So the results are the numpy path's to rounding, and the
tests hold both to statsmodels to 1e-10.

:func:`kernel` loads numba on first use and returns the compiled function, or None without numba or
with ``WAVETELEOP_JIT=0`` in the environment (the caller then uses the numpy path). Numba is imported
lazily because it is heavy: +110 MB RSS and ~0.3 s per process (measured here), which a process that
never refits often (the master daemon: 20 fits a second, ~0.01 % of a core either way) should not pay.
The function is compiled from an explicit signature when loaded and cached on disk (numba's
``cache=True``: ``__pycache__`` beside this file, or ``NUMBA_CACHE_DIR``), so no compilation happens
inside a loop; the first process on a fresh install compiles it (~1.5 s).
"""

from __future__ import annotations

import functools
import os

# Status codes of the kernel: what the caller does next.
OK = 0  # coefficients (and reflection coefficients) written, fit stable
RECOMPUTE = 1  # the sums must be recomputed from the window (rounding guard); call again after
DEGENERATE = 2  # constant window: no correlation to model
FALLBACK = 3  # the recursion left the unit circle (unstable or singular): the numpy path decides


def _refit(buf, cs, S, rn, a, k, e0, e, s0, n, demean, cum, mag):
    """Fold buf[e0:e] in and buf[s0:e-n] out of the lag sums S, then fit AR(N), N = len(a).

    Returns ``(status, mag, sigma2, m)``: the rounding-guard magnitude after the fold, the noise
    variance of the fit (status OK), and the window mean relative to the anchor (demean only).
    Writes ``rn`` (n r[0..N]), ``a`` (a_1..a_N) and ``k`` (k_1..k_N) when status is OK.
    """
    p = a.shape[0]
    s = e - n
    # New pairs: each pending value buf[u] with buf[u - j], j = 0..N (IncrementalYuleWalker._sync).
    for u in range(e0, e):
        z = buf[u]
        for j in range(p + 1):
            S[j] += z * buf[u - j]
        mag += z * z
    # Leaving pairs: each value buf[t] that left with buf[t + j].
    if s > s0:
        for t in range(s0, s):
            z = buf[t]
            for j in range(p + 1):
                S[j] -= z * buf[t + j]
            mag += z * z
    m = 0.0
    if demean:
        T = cum - cs[s]
        m = T / n
        r0n = S[0] - T * m
        if mag > 1e4 * r0n or n * m * m > 1e3 * r0n:
            return RECOMPUTE, mag, 0.0, m
        # n r[j] = S[j] + m (C[s + j] - C[e - j]) - m^2 j   (IncrementalYuleWalker._lagsums)
        m2 = m * m
        for j in range(p + 1):
            rn[j] = S[j] + m * (cs[s + j] - cs[e - j]) - m2 * j
    else:
        if mag > 1e4 * S[0]:
            return RECOMPUTE, mag, 0.0, m
        for j in range(p + 1):
            rn[j] = S[j]
    r0 = rn[0]
    if not r0 > 1e-300 or not r0 > 1e-12 * abs(S[0]):
        return DEGENERATE, mag, 0.0, m
    # Durbin's recursion on n r (the 1/n cancels in the coefficients), a updated in place.
    err = r0
    for q in range(1, p + 1):
        acc = rn[q]
        for i in range(q - 1):
            acc -= a[i] * rn[q - 1 - i]
        kq = acc / err
        if not abs(kq) < 1.0:
            return FALLBACK, mag, 0.0, m
        half = (q - 1) // 2
        for i in range(half):
            lo = a[i]
            hi = a[q - 2 - i]
            a[i] = lo - kq * hi
            a[q - 2 - i] = hi - kq * lo
        if (q - 1) % 2 == 1:
            a[half] -= kq * a[half]
        a[q - 1] = kq
        k[q - 1] = kq
        err *= 1.0 - kq * kq
        if not err > 0.0:
            return FALLBACK, mag, 0.0, m
    acc = r0
    for i in range(p):
        acc -= rn[i + 1] * a[i]
    return OK, mag, max(acc / n, 0.0), m


_SIGNATURE = ("Tuple((int64, float64, float64, float64))(float64[::1], float64[::1], float64[::1], float64[::1], "
              "float64[::1], float64[::1], int64, int64, int64, int64, boolean, float64, float64)")


@functools.cache
def kernel():
    """:func:`_refit` compiled (once per process), or None: numba missing, ``WAVETELEOP_JIT=0``, or it
    could not compile here (the numpy path gives the same fits, only slower)."""
    if os.environ.get("WAVETELEOP_JIT", "1") == "0":
        return None
    try:
        from numba import njit
    except ImportError:  # numba is a dependency; a platform without its wheels runs the numpy path
        return None
    for cache in (True, False):
        try:
            return njit(_SIGNATURE, cache=cache, nogil=True)(_refit)
        except RuntimeError:  # no writable cache directory (e.g. ProtectSystem=strict): compile uncached
            continue
        except Exception:  # noqa: BLE001 -- a broken numba install must not stop a daemon or a tool
            return None
    return None
