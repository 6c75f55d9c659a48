"""Sigma scheduling (paper Sec. IV.1): forecast delay -> sigma from the table's sigma-path, bumpless.

Pure: ``update(now_ns, forecast_oneway_s, link_up, observer_ok)`` returns the sigma in force and,
when the target changed, the reason. Sigma is forced to 0 when the forecast is missing or outside the
table, the link is down, or the passivity observer tripped (then held at 0 for ``holdoff_s``). Changes
are rate-limited to ``rate`` (1/s per s) so the gain never jumps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from master.table import SigmaTable


@dataclass(frozen=True)
class SchedulerParams:
    """rate: max |d sigma/dt| (1/s^2); holdoff_s: sigma kept at 0 after the observer trips (s);
    fixed: a fixed sigma instead of the table (None = use the table)."""

    rate: float = 20.0
    holdoff_s: float = 2.0
    fixed: float | None = None


class SigmaScheduler:
    def __init__(self, table: SigmaTable | None, params: SchedulerParams = SchedulerParams()):
        if table is None and params.fixed is None:
            raise ValueError("a sigma table or a fixed sigma is required")
        self.table = table
        self.p = params
        self.sigma = 0.0
        self.target = 0.0
        self.reason = "start"
        self._last_ns: int | None = None
        self._hold_until = -1

    def update(self, now_ns: int, forecast_oneway_s: float, link_up: bool,
               observer_ok: bool) -> tuple[float, str | None]:
        if not observer_ok:
            self._hold_until = now_ns + int(self.p.holdoff_s * 1e9)
        if not link_up:
            target, why = 0.0, "link down"
        elif now_ns < self._hold_until:
            target, why = 0.0, "passivity observer tripped"
        elif self.p.fixed is not None:
            target, why = self.p.fixed, "fixed sigma"
        elif not math.isfinite(forecast_oneway_s):
            target, why = 0.0, "no delay forecast yet"
        else:
            target, why = self.table.lookup(forecast_oneway_s)
        changed = None
        if target != self.target or why.split(" at ")[0] != self.reason.split(" at ")[0]:
            if target != self.target:
                changed = f"sigma target {self.target:g} -> {target:g}: {why}"
            self.target, self.reason = target, why
        dt = 0.0 if self._last_ns is None else (now_ns - self._last_ns) * 1e-9
        self._last_ns = now_ns
        if target == 0.0 and why in ("link down", "passivity observer tripped"):
            self.sigma = 0.0  # safety first: no ramp down when forced
        else:
            step = self.p.rate * dt
            self.sigma += max(-step, min(step, target - self.sigma))
        return self.sigma, changed


class PassivityObserver:
    """Energy the eq. (5) correction adds at this port: E = 1/2 integral (wave_used^2 - wave_hat^2) dt.
    Trips when it exceeds ``abs_j`` + ``rel`` x the received wave energy 1/2 integral wave_hat^2 dt
    over the last ``window_s`` (a leaky account, so an old transient does not block sigma forever)."""

    def __init__(self, dt: float, abs_j: float = 0.01, rel: float = 0.1, window_s: float = 5.0):
        self.dt, self.abs_j, self.rel = dt, abs_j, rel
        self.leak = math.exp(-dt / window_s)
        self.added = 0.0
        self.received = 0.0

    def update(self, wave_hat: float, wave_used: float) -> bool:
        self.added = self.added * self.leak + 0.5 * (wave_used * wave_used - wave_hat * wave_hat) * self.dt
        self.received = self.received * self.leak + 0.5 * wave_hat * wave_hat * self.dt
        return self.added <= self.abs_j + self.rel * self.received
