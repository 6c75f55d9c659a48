"""Synthetic RTT traces of volatile paths (pure: numpy in, :class:`common.wire.trace.Trace` out).

The shared real traces are steady (RIPE wide-area paths) or mildly variable (indoor 5G). The paths where
forecasting the delay can pay are volatile, and real traces of them are not in the repo, so these
generators model the physics that makes them volatile, each with a seed:

``cellular``
    A base RTT (40-70 ms) with AR(1) jitter, plus **bufferbloat bursts**: a radio link whose rate drops
    fills the base-station queue, so the RTT *ramps up* over 0.3-2 s to a peak of 0.3-2 s (log-normal,
    median 0.6 s), holds for up to 3 s and drains again; bursts arrive as a Poisson process (mean gap
    20 s). Loss is 0.5 %, 5 % near a burst's peak.
``handover``
    Two cells (or Wi-Fi/cellular) alternating: the RTT **steps** between ~40 ms and ~200 ms (each dwell
    +-15 %, exponentially distributed, mean 8 s, at least 2 s); every switch interrupts the path for
    0.1-0.4 s (probes lost) and overshoots by 50-150 ms, decaying over ~0.5 s, while the new path settles.
``satellite``
    LEO constellation (Starlink-like): the satellite assignment is **reconfigured every 15 s** at a fixed
    phase; each reconfiguration moves the base RTT to a new level in 25-60 ms and causes a 0.2-0.6 s spike
    of 80-250 ms with a burst of loss; jitter 3-6 ms; once a minute on average a longer 1-2 s spike.
``steady``
    A wide-area wired path: 80 ms with 1 ms AR(1) jitter and a rare short spike (the RIPE traces' shape).

All traces are sampled every ``interval_s`` (default 0.2 s, the 5 Hz of the held-out volatile traces);
lost probes are NaN. The RTT never drops below a floor of 5 ms.
"""

from __future__ import annotations

import math

import numpy as np

from common.wire.trace import Trace

KINDS = ("cellular", "handover", "satellite", "steady")
VOLATILE_KINDS = ("cellular", "handover", "satellite")


def _ar1(n: int, phi: float, sd: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary AR(1) noise with marginal standard deviation ``sd``."""
    e = rng.normal(0.0, sd * math.sqrt(1 - phi * phi), n)
    out = np.empty(n)
    acc = rng.normal(0.0, sd)
    for i in range(n):
        acc = phi * acc + e[i]
        out[i] = acc
    return out


def _cellular(t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n = t.size
    base = rng.uniform(40, 70)
    rtt = base + _ar1(n, 0.9, 5.0, rng)
    ploss = np.full(n, 0.005)
    start = rng.exponential(20.0)
    while start < t[-1]:
        peak = float(np.clip(rng.lognormal(math.log(600.0), 0.5), 300.0, 2000.0))
        rise, hold, drain = rng.uniform(0.3, 2.0), rng.uniform(0.0, 3.0), rng.uniform(0.5, 2.0)
        a, b, c, d = start, start + rise, start + rise + hold, start + rise + hold + drain
        up = (t >= a) & (t < b)
        rtt[up] += (peak - base) * (t[up] - a) / rise
        top = (t >= b) & (t < c)
        rtt[top] += (peak - base) * (1 + 0.1 * rng.standard_normal(top.sum()))
        down = (t >= c) & (t < d)
        rtt[down] += (peak - base) * (1 - (t[down] - c) / drain)
        ploss[(t >= b - 0.3) & (t < c + 0.3)] = 0.05
        start = d + rng.exponential(20.0)
    return rtt, ploss


def _handover(t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n = t.size
    rtt = np.empty(n)
    ploss = np.full(n, 0.003)
    levels = (40.0, 200.0)
    cell = int(rng.integers(2))
    s = 0.0
    while s < t[-1] + 1:
        dwell = max(2.0, rng.exponential(8.0))
        lvl = levels[cell] * rng.uniform(0.85, 1.15)
        m = (t >= s) & (t < s + dwell)
        rtt[m] = lvl
        if s > 0:
            gap = rng.uniform(0.1, 0.4)
            ploss[(t >= s) & (t < s + gap)] = 1.0
            over = rng.uniform(50, 150)
            rtt[m] += over * np.exp(-(t[m] - s) / 0.5)
        cell ^= 1
        s += dwell
    rtt += _ar1(n, 0.8, 3.0, rng)
    return rtt, ploss


def _satellite(t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n = t.size
    rtt = np.empty(n)
    ploss = np.full(n, 0.002)
    phase = rng.uniform(0, 15)
    edges = np.arange(phase - 15, t[-1] + 15, 15.0)
    for a in edges:
        m = (t >= a) & (t < a + 15)
        rtt[m] = rng.uniform(25, 60)
        dur, hi = rng.uniform(0.2, 0.6), rng.uniform(80, 250)
        sp = (t >= a) & (t < a + dur)
        rtt[sp] = np.maximum(rtt[sp], hi)
        ploss[sp] = 0.3
    rtt += _ar1(n, 0.5, rng.uniform(3, 6), rng)
    s = rng.exponential(60.0)
    while s < t[-1]:
        dur = rng.uniform(1.0, 2.0)
        m = (t >= s) & (t < s + dur)
        rtt[m] += rng.uniform(100, 300)
        s += dur + rng.exponential(60.0)
    return rtt, ploss


def _steady(t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n = t.size
    rtt = 80.0 + _ar1(n, 0.95, 1.0, rng)
    spikes = rng.random(n) < 0.002
    rtt[spikes] += rng.uniform(20, 100, spikes.sum())
    return rtt, np.full(n, 0.001)


_GEN = {"cellular": _cellular, "handover": _handover, "satellite": _satellite, "steady": _steady}


def synthetic_trace(kind: str, duration_s: float = 300.0, interval_s: float = 0.2, seed: int = 0) -> Trace:
    """A synthetic RTT trace (see the module docstring). The same (kind, duration, interval, seed) always gives
    the same trace.

    Parameters
    ----------
    kind : str
        One of :data:`KINDS`.
    duration_s : float
        Trace length (s).
    interval_s : float
        Probe interval (s).
    seed : int
        Random seed.

    Returns
    -------
    Trace
        RTT in ms (>= 5 ms), lost probes NaN.

    Raises
    ------
    ValueError
        An unknown kind, or an interval <= 0 or longer than the duration.
    """
    if kind not in _GEN:
        raise ValueError(f"synthetic path kind must be one of {', '.join(KINDS)}, not {kind!r}")
    if not (interval_s > 0 and duration_s >= interval_s and math.isfinite(duration_s)):
        raise ValueError("need interval_s > 0 and duration_s >= interval_s")
    n = int(round(duration_s / interval_s))
    t = np.arange(n) * interval_s
    rng = np.random.default_rng([seed & 0xFFFFFFFF, KINDS.index(kind), 0x5EED])
    rtt, ploss = _GEN[kind](t, rng)
    rtt = np.maximum(rtt, 5.0)
    rtt[rng.random(n) < ploss] = np.nan
    return Trace(t, np.round(rtt, 3), f"synthetic:{kind}:seed={seed}")
