"""Fixed-rate loop scheduler on the monotonic clock, with deadline accounting.

Each tick k has the deadline ``t0 + k * period``. The ticker sleeps (``time.sleep``, which CPython runs on
CLOCK_MONOTONIC via clock_nanosleep) until ``spin_ns`` before the deadline, then busy-waits the rest:
the kernel's sleep wake-up jitter (~50-100 us here) would otherwise be the period error.

Overruns: when the work of one tick runs past the *next* tick's whole period, the missed deadlines are
skipped (not run back to back) and counted in ``overruns``; the yielded tick number is the deadline's
index, so a gap in tick numbers is a missed tick and ``tick * period`` stays the true schedule time.
With ``max_catch_up = N > 0`` a loop up to N periods behind runs the missed deadlines back to back
instead (counted in ``late``), and only skips beyond that: a simulated plant that integrates one fixed
step per tick then keeps its time equal to wall time through the millisecond stalls a shared VM has.
"""

from __future__ import annotations

import os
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

    def as_dict(self) -> dict:
        return asdict(self)


class Ticker:
    """``t = Ticker(1000); for tick, now_ns in t.ticks(): ...; t.stats()``.

    ``clock``/``sleep`` are injectable for tests (defaults: ``time.monotonic_ns``/``time.sleep``).
    """

    def __init__(self, rate_hz: float = 1000.0, spin_ns: int = 250_000,
                 clock: Callable[[], int] = time.monotonic_ns, sleep: Callable[[float], None] = time.sleep,
                 max_catch_up: int = 0):
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / rate_hz)
        self.spin_ns = int(spin_ns)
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
        t0 = clock() if start_ns is None else start_ns
        self.t0_ns = t0
        k = 0
        done = 0
        while not self._stop and (n is None or done < n):
            deadline = t0 + k * period
            now = clock()
            rem = deadline - now
            if rem > spin:
                sleep((rem - spin) / 1e9)
                now = clock()
            while now < deadline:
                now = clock()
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
        return LoopStats(self.rate_hz, n, self.overruns, self.percentile_us(0.5), self.percentile_us(0.99),
                         self._max_ns / 1000, (self._sum_ns / n / 1000) if n else float("nan"), el, self.late)

    def reset_stats(self) -> None:
        """Zero the accounting (e.g. after start-up), keeping the schedule."""
        self.ticks_run = self.overruns = self.late = self._max_ns = self._sum_ns = 0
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
