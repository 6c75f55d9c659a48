"""Fixed-rate loop scheduler on the monotonic clock, with deadline accounting.

Each tick k has the deadline ``t0 + k * period``. The ticker sleeps (``time.sleep``, which CPython runs on
CLOCK_MONOTONIC via clock_nanosleep) until a spin margin before the deadline, then busy-waits the rest:
the kernel's sleep wake-up jitter would otherwise be the period error.

The spin margin adapts (``adaptive=True``, the default): the loop records how late each sleep woke
(the oversleep) over the last ``spin_window`` sleeps and, every ``spin_every`` sleeps, sets the margin
to a quantile (``spin_quantile``) of it plus ``spin_pad_ns``, between ``spin_min_ns`` and ``spin_ns``.
The wakes above that quantile start their tick late by their excess over the margin -- tens to
hundreds of microseconds, far from a missed tick -- and each tick saves the busy-wait a fixed margin
sized for the tail would burn (a fixed 250 us margin is a quarter of a core at 1 kHz). Measured
(bench_loop, docs/benchmarks.md) on this VM: the 0.9 quantile keeps the p99 lateness well under
100 us at a few percent of a core. No fast attack on a single late wake: under load the outliers
come every few hundred ticks, and raising the margin for each kept it at its bound (measured).
The calling thread's timer slack is set to 1 ns (``prctl(PR_SET_TIMERSLACK)``, unprivileged): a
SCHED_OTHER thread's sleeps otherwise end up to 50 us late by design, which the spin would have to
cover (SCHED_FIFO threads have no slack anyway).

Overruns: when the work of one tick runs past the *next* tick's whole period, the missed deadlines are
skipped (not run back to back) and counted in ``overruns``; the yielded tick number is the deadline's
index, so a gap in tick numbers is a missed tick and ``tick * period`` stays the true schedule time.
With ``max_catch_up = N > 0`` a loop up to N periods behind runs the missed deadlines back to back
instead (counted in ``late``), and only skips beyond that: a simulated plant that integrates one fixed
step per tick then keeps its time equal to wall time through the millisecond stalls a shared VM has.
"""

from __future__ import annotations

import ctypes
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass

# Lateness histogram: 1 us bins to 2 ms, then 100 us bins to 100 ms, then one overflow bin.
_FINE_US, _COARSE_US, _COARSE_STEP = 2000, 100_000, 100
_NBINS = _FINE_US + (_COARSE_US - _FINE_US) // _COARSE_STEP + 1


def _bin(us: int) -> int:
    if us < _FINE_US:
        return us
    if us < _COARSE_US:
        return _FINE_US + (us - _FINE_US) // _COARSE_STEP
    return _NBINS - 1


def _bin_upper_us(i: int) -> float:
    if i < _FINE_US:
        return i + 1.0
    if i < _NBINS - 1:
        return _FINE_US + (i - _FINE_US + 1) * _COARSE_STEP
    return float("inf")


@dataclass(frozen=True)
class LoopStats:
    """Loop timing so far. Period error = how late each tick started after its deadline (us)."""

    rate_hz: float
    ticks: int  # ticks run
    overruns: int  # deadlines skipped
    p50_us: float
    p99_us: float
    max_us: float
    mean_us: float
    elapsed_s: float
    late: int = 0  # ticks run a period or more after their deadline (catch-up)
    spin_us: float = float("nan")  # the current spin margin
    spun_us: float = float("nan")  # mean busy-wait per tick (the CPU the margin costs)

    def as_dict(self) -> dict:
        return asdict(self)


_PR_SET_TIMERSLACK = 29


def set_timer_slack(ns: int = 1) -> bool:
    """Set the calling thread's timer slack (Linux ``prctl(PR_SET_TIMERSLACK)``); False where unavailable."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class AdaptiveSpin:
    """The spin margin from the recent oversleeps (ns): a quantile of the last ``window`` wakes plus
    ``pad_ns``, clamped to [``min_ns``, ``max_ns``].

    Pure (no clock): ``observe(oversleep_ns)`` after each sleep (O(1): a 1 us histogram of the window),
    ``margin_ns`` before the next one; ``update()`` recomputes the quantile when ``every`` wakes have
    been seen since the last time (O(max_ns / 1 us), called by the Ticker after a tick's work, not in
    the spin window). Starts at ``max_ns`` until the first ``every`` wakes.
    """

    def __init__(self, max_ns: int, min_ns: int = 10_000, quantile: float = 0.9, pad_ns: int = 10_000,
                 window: int = 1000, every: int = 100):
        if not 0.0 < quantile <= 1.0:
            raise ValueError(f"spin quantile must be in (0, 1], got {quantile}")
        if window < 1 or every < 1:
            raise ValueError("spin window and every must be >= 1")
        self.max_ns = int(max_ns)
        self.min_ns = min(int(min_ns), self.max_ns)
        self.quantile, self.pad_ns, self.every = float(quantile), int(pad_ns), int(every)
        self._top = self.max_ns // 1000 + 1  # the last bin holds every oversleep >= max_ns
        self._hist = [0] * (self._top + 1)
        self._ring = [-1] * int(window)  # bin of each of the last `window` wakes (-1: none yet)
        self._i = 0
        self._seen = 0
        self._due = self.every
        self.margin_ns = self.max_ns

    def observe(self, over_ns: int) -> None:
        b = over_ns // 1000
        b = 0 if b < 0 else (self._top if b > self._top else b)
        ring, i = self._ring, self._i
        old = ring[i]
        if old >= 0:
            self._hist[old] -= 1
        ring[i] = b
        self._hist[b] += 1
        self._i = i + 1 if i + 1 < len(ring) else 0
        self._seen += 1
        self._due -= 1

    def update(self) -> None:
        if self._due > 0:
            return
        self._due = self.every
        n = min(self._seen, len(self._ring))
        allowed = int((1.0 - self.quantile) * n + 1e-9)  # wakes that may lie above the quantile
        h = self._hist
        above = 0
        b = self._top
        while b > 0:
            above += h[b]
            if above > allowed:
                break
            b -= 1
        m = (b + 1) * 1000 + self.pad_ns  # the bin's upper edge
        self.margin_ns = self.min_ns if m < self.min_ns else (self.max_ns if m > self.max_ns else m)


class Ticker:
    """``t = Ticker(1000); for tick, now_ns in t.ticks(): ...; t.stats()``.

    ``spin_ns``: the busy-wait margin before each deadline; with ``adaptive`` (default) its upper bound,
    the margin itself following the wake-up lateness (module doc, :class:`AdaptiveSpin`).
    ``clock``/``sleep`` are injectable for tests (defaults: ``time.monotonic_ns``/``time.sleep``).
    """

    def __init__(self, rate_hz: float = 1000.0, spin_ns: int = 250_000,
                 clock: Callable[[], int] = time.monotonic_ns, sleep: Callable[[float], None] = time.sleep,
                 max_catch_up: int = 0, adaptive: bool = True, spin_min_ns: int = 10_000,
                 spin_quantile: float = 0.9, spin_pad_ns: int = 10_000, spin_window: int = 1000,
                 spin_every: int = 100, timer_slack: bool = True):
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / rate_hz)
        self.spin_ns = int(spin_ns)
        self.adaptive = (AdaptiveSpin(self.spin_ns, spin_min_ns, spin_quantile, spin_pad_ns, spin_window,
                                      spin_every) if adaptive and self.spin_ns > 0 else None)
        self.timer_slack = timer_slack
        self._spun_ns = 0
        self._clock, self._sleep = clock, sleep
        self.t0_ns: int | None = None
        self.ticks_run = 0
        self.overruns = 0
        self.late = 0
        self.max_catch_up = int(max_catch_up)
        self._hist = [0] * _NBINS
        self._max_ns = 0
        self._sum_ns = 0
        self._last_ns = 0
        self._stop = False

    def stop(self) -> None:
        """Make ``ticks()`` return after the current tick (safe from a signal handler)."""
        self._stop = True

    def ticks(self, n: int | None = None, start_ns: int | None = None) -> Iterator[tuple[int, int]]:
        """Yield ``(tick, now_ns)`` at each deadline, ``n`` times (None: until ``stop()``)."""
        clock, sleep, period, spin = self._clock, self._sleep, self.period_ns, self.spin_ns
        ad = self.adaptive
        if self.timer_slack and self._clock is time.monotonic_ns:
            set_timer_slack(1)
        t0 = clock() if start_ns is None else start_ns
        self.t0_ns = t0
        k = 0
        done = 0
        while not self._stop and (n is None or done < n):
            deadline = t0 + k * period
            if ad is not None:
                spin = ad.margin_ns
            now = clock()
            rem = deadline - now
            if rem > spin:
                sleep((rem - spin) / 1e9)
                now = clock()
                if ad is not None:
                    ad.observe(now - (deadline - spin))
            if now < deadline:
                woke = now
                while now < deadline:
                    now = clock()
                self._spun_ns += now - woke
            late = now - deadline
            if late >= period:
                self.late += 1
            self._hist[_bin(late // 1000)] += 1
            self._sum_ns += late
            if late > self._max_ns:
                self._max_ns = late
            self.ticks_run += 1
            done += 1
            self._last_ns = now
            yield k, now
            if ad is not None:
                ad.update()  # after the tick's work: the deadline is furthest away now
            # Skip deadlines already a full period behind us instead of bursting through them
            # (beyond max_catch_up of them, when catching up).
            behind = (clock() - t0) // period
            nk = max(k + 1, behind) if behind - k > self.max_catch_up else k + 1
            self.overruns += nk - (k + 1)
            k = nk

    def percentile_us(self, q: float) -> float:
        """Upper edge of the histogram bin holding quantile ``q`` (0..1) of the period error."""
        total = sum(self._hist)
        if total == 0:
            return float("nan")
        want = q * total
        acc = 0
        for i, c in enumerate(self._hist):
            acc += c
            if acc >= want and c:
                return min(_bin_upper_us(i), self._max_ns / 1000)
        return self._max_ns / 1000

    def stats(self) -> LoopStats:
        n = self.ticks_run
        el = 0.0 if self.t0_ns is None else (self._last_ns - self.t0_ns) / 1e9
        spin = self.adaptive.margin_ns if self.adaptive is not None else self.spin_ns
        return LoopStats(self.rate_hz, n, self.overruns, self.percentile_us(0.5), self.percentile_us(0.99),
                         self._max_ns / 1000, (self._sum_ns / n / 1000) if n else float("nan"), el, self.late,
                         spin / 1000, (self._spun_ns / n / 1000) if n else float("nan"))

    def reset_stats(self) -> None:
        """Zero the accounting (e.g. after start-up), keeping the schedule (and the learned spin margin)."""
        self.ticks_run = self.overruns = self.late = self._max_ns = self._sum_ns = self._spun_ns = 0
        self._hist = [0] * _NBINS


def try_realtime(priority: int = 50, cpus: set[int] | None = None) -> dict:
    """Ask for SCHED_FIFO at ``priority`` and pin to ``cpus``; returns what was actually obtained.

    Never raises: without root (or CAP_SYS_NICE) the policy stays SCHED_OTHER and the error is reported.
    Beware: a SCHED_FIFO spinning loop can starve same-CPU threads (Zenoh's, the logger); keep spin_ns small.
    """
    out: dict = {"policy": "SCHED_OTHER", "priority": 0, "cpus": sorted(os.sched_getaffinity(0)),
                 "errors": []}
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            out["cpus"] = sorted(os.sched_getaffinity(0))
        except OSError as e:
            out["errors"].append(f"affinity: {e}")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as e:
            out["errors"].append(f"SCHED_FIFO: {e}")
    pol = os.sched_getscheduler(0)
    out["policy"] = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO"}.get(pol, str(pol))
    out["priority"] = os.sched_getparam(0).sched_priority
    return out
