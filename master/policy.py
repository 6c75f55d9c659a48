"""The one gain policy (issue 15): forecast -> table -> retarget/ramp -> staleness rule -> (b, sigma).

Used by the master core every tick and by the offline experiment for its schedules, so both run the
same pipeline. Pure: ``update(now_ns, forecast_oneway_s, forecast_ns, link_up, observer_ok)`` returns
the :class:`Gains` in force; time is always passed in.

- mode ``schedule``: (b, sigma) from :meth:`master.table.GainTable.lookup`; ``sigma_path``: the seed's
  schedule, sigma from the table's sigma path with b fixed at ``b``; ``fixed``: ``b`` and ``sigma``.
- **Staleness**: a forecast older than ``max_age_s`` (no valid RTT sample refreshed it) counts as
  missing: the table's fallback (the setting with the least worst-case cost over all delays), not the
  last value -- the predictors skip lost probes, so a delay beyond the probe timeout would otherwise
  freeze the schedule at the last delay measured.
- **Bumpless switching**: b moves along a straight line in log b and reaches a new target in
  ``ramp_s`` + ``ramp_rtts`` x the forecast RTT per doubling (the wave channel needs about a round trip
  to settle after each change; measured: an abrupt 14 -> 4 switch gives 40-90 % force excursions). A new
  target is taken at once when it differs from the current one by more than ``retarget`` (relative), a
  smaller difference only once it has persisted for ``retarget_hold_s``, so forecast noise does not
  chatter the gains and the schedule still settles on the table's value. sigma moves at ``sigma_rate`` (1/s per s).
- **Safety**: link down or the passivity observer tripped -> sigma 0 at once (held ``holdoff_s`` after
  a trip); b is held (changing it while the link is down would be unannounced to the peer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from master.table import GainTable

MODES = ("schedule", "sigma_path", "fixed")


@dataclass(frozen=True)
class PolicyParams:
    """The policy's ``[policy]`` section (module docstring).

    Parameters
    ----------
    mode : str
        ``schedule``, ``sigma_path`` or ``fixed``.
    task : str
        Which of the table's paths to follow: ``all`` (the suite's) or the one tuned for ``wall``, ``free`` or
        ``cycle``, when the site knows its work.
    b : float
        The fixed wave impedance of ``fixed`` and ``sigma_path`` (N s/m).
    sigma : float
        The fixed sigma of ``fixed`` (1/s).
    ramp_s : float
        Ramp time per doubling of b (s) ...
    ramp_rtts : float
        ... plus this many forecast RTTs.
    retarget : float
        Relative hysteresis on b: a smaller change of target waits ``retarget_hold_s``.
    retarget_hold_s : float
        How long a small difference must persist to be taken (s).
    sigma_rate : float
        How fast sigma moves (1/s per s).
    max_age_s : float
        Forecast staleness: older than this, the table's fallback is used (s).
    holdoff_s : float
        sigma stays 0 this long after an observer trip (s).
    """

    mode: str = "schedule"
    task: str = "all"
    b: float = 10.0
    sigma: float = 0.0
    ramp_s: float = 0.5
    ramp_rtts: float = 2.5
    retarget: float = 0.1
    retarget_hold_s: float = 1.0
    sigma_rate: float = 20.0
    max_age_s: float = 1.0
    holdoff_s: float = 2.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"policy mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        if not (self.b > 0 and math.isfinite(self.b)) or not (self.sigma >= 0 and math.isfinite(self.sigma)):
            raise ValueError("policy b must be > 0 N s/m and sigma >= 0 1/s")
        for k in ("ramp_s", "ramp_rtts", "retarget", "retarget_hold_s", "sigma_rate", "max_age_s", "holdoff_s"):
            v = getattr(self, k)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"policy {k} must be finite and >= 0")
        if self.max_age_s <= 0:
            raise ValueError("policy max_age_s must be > 0 s")
        from common.science.tasks import TASK_NAMES

        if self.task != "all" and self.task not in TASK_NAMES:
            raise ValueError(f"policy task must be all or one of {', '.join(TASK_NAMES)}, not {self.task!r}")


@dataclass(frozen=True)
class Gains:
    """The gains in force, their targets, and the reason when a target changed.

    Attributes
    ----------
    b : float
        Wave impedance in force (N s/m).
    sigma : float
        Energy-balance gain in force (1/s).
    b_target, sigma_target : float
        Where they ramp to (N s/m, 1/s).
    changed : str or None
        Why the target changed this update (None: it did not).
    """

    b: float
    sigma: float
    b_target: float
    sigma_target: float
    changed: str | None = None


class GainPolicy:
    """The one owner of b and sigma (module docstring): forecast -> table -> retarget/ramp -> staleness rule.

    Parameters
    ----------
    table : GainTable or None
        The gain table (its path for ``params.task`` is used); None only in ``fixed`` mode.
    params : PolicyParams
        Mode and ramps.

    Raises
    ------
    ValueError
        A mode that needs a table without one.
    """
    def __init__(self, table: GainTable | None, params: PolicyParams = PolicyParams()):
        if table is None and params.mode != "fixed":
            raise ValueError(f"policy mode {params.mode!r} needs a gain table")
        self.table = table.for_task(params.task) if table is not None else None
        self.p = params
        # schedule mode starts where a missing forecast puts it: the table's fallback
        self.b = self.b_target = self.table.fallback[0] if params.mode == "schedule" else params.b
        self.sigma = self.sigma_target = params.sigma if params.mode == "fixed" else 0.0
        self.reason = "start"
        self._last_ns: int | None = None
        self._hold_until = -1
        self._ramp_rate = 0.0  # |d log b / dt| of the ramp in progress (1/s)
        self._small_since: int | None = None  # since when a small (< retarget) b difference persists
        self.stale = False
        self._looked_up: tuple = (math.nan, None)  # (forecast, table.lookup of it): the forecast moves per RTT
        # sample (tens of Hz), the policy runs per tick: one lookup per new forecast, not one per tick

    def is_fresh(self, now_ns: int, forecast_ns: int | None) -> bool:
        """Whether a forecast is recent enough to use.

        Parameters
        ----------
        now_ns : int
            Current time (ns, monotonic clock).
        forecast_ns : int or None
            When the newest valid RTT sample arrived (ns; None: never).

        Returns
        -------
        bool
            True when younger than ``max_age_s``.
        """
        return forecast_ns is not None and now_ns - forecast_ns <= self.p.max_age_s * 1e9

    def _target(self, now_ns, forecast_oneway_s, forecast_ns, link_up, observer_ok) -> tuple[float, float, str]:
        p = self.p
        if not observer_ok:
            self._hold_until = now_ns + int(p.holdoff_s * 1e9)
        fresh = self.is_fresh(now_ns, forecast_ns) and math.isfinite(forecast_oneway_s)
        self.stale = not fresh
        if p.mode == "fixed":
            b, s, why = p.b, p.sigma, "fixed gains"
        elif p.mode == "sigma_path":
            b, s = p.b, self.table.sigma_lookup(forecast_oneway_s if fresh else math.nan)
            why = "sigma path" if fresh else "sigma path: no fresh forecast"
        elif fresh:
            if self._looked_up[0] != forecast_oneway_s:
                self._looked_up = (forecast_oneway_s, self.table.lookup(forecast_oneway_s))
            b, s, why = self._looked_up[1]
        else:
            b, s = self.table.fallback
            why = "no fresh forecast: fallback"
        if not link_up:
            return self.b, 0.0, "link down"
        if now_ns < self._hold_until:
            return b, 0.0, "passivity observer tripped"
        return b, s, why

    def update(self, now_ns: int, forecast_oneway_s: float, forecast_ns: int | None, link_up: bool = True,
               observer_ok: bool = True) -> Gains:
        """Advance the policy to a time and return the gains in force.

        Parameters
        ----------
        now_ns : int
            Current time (ns, monotonic clock).
        forecast_oneway_s : float
            The forecast one-way delay (s; NaN: none).
        forecast_ns : int or None
            When the newest valid RTT sample arrived (ns; None: never).
        link_up : bool
            The watchdog is not in the safe state (else sigma is 0 and b held).
        observer_ok : bool
            The passivity observer did not trip (else sigma is 0 for ``holdoff_s``).

        Returns
        -------
        Gains
        """
        b_t, s_t, why = self._target(now_ns, forecast_oneway_s, forecast_ns, link_up, observer_ok)
        changed = None
        diff = abs(math.log(b_t / self.b_target))
        if diff < 1e-9 or diff > math.log1p(self.p.retarget):
            self._small_since = None
        elif self._small_since is None:
            self._small_since = now_ns
        settled = self._small_since is not None and now_ns - self._small_since >= self.p.retarget_hold_s * 1e9 \
            and diff >= 1e-9
        if diff > math.log1p(self.p.retarget) or settled:
            self._small_since = None
            changed = f"b target {self.b_target:.3g} -> {b_t:.3g} N s/m: {why}"
            self.b_target = b_t
            rtt = 2 * forecast_oneway_s if math.isfinite(forecast_oneway_s) else 0.0
            per_doubling = self.p.ramp_s + self.p.ramp_rtts * rtt
            self._ramp_rate = math.log(2.0) / per_doubling if per_doubling > 0 else math.inf
        if s_t != self.sigma_target:
            changed = (changed + "; " if changed else "") + f"sigma target {self.sigma_target:g} -> {s_t:g} 1/s: {why}"
            self.sigma_target = s_t
        self.reason = why
        dt = 0.0 if self._last_ns is None else max(0, now_ns - self._last_ns) * 1e-9
        self._last_ns = now_ns
        # b: straight line in log b towards the target
        lb, lt = math.log(self.b), math.log(self.b_target)
        step = self._ramp_rate * dt if math.isfinite(self._ramp_rate) else math.inf  # no ramp: jump
        self.b = self.b_target if abs(lt - lb) <= step else math.exp(lb + math.copysign(step, lt - lb))
        if s_t == 0.0 and why in ("link down", "passivity observer tripped"):
            self.sigma = 0.0  # safety first: no ramp down when forced
        else:
            st = self.p.sigma_rate * dt
            self.sigma = self.sigma_target if abs(self.sigma_target - self.sigma) <= st else \
                self.sigma + math.copysign(st, self.sigma_target - self.sigma)
        return Gains(self.b, self.sigma, self.b_target, self.sigma_target, changed)
