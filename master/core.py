"""The master's control core, sans-I/O: datagrams and RTT samples in, datagrams and log rows out.

Per tick (paper Fig. 1, operator side): operator force (its time origin is the moment the link first
comes up: the operator starts once teleoperation is established) -> master plant -> wave port (eq. 1) with the
incoming v corrected by eq. (5); u and its running integral go out in the packet together with the sigma
in force, which the scheduler picks from the table for the forecast delay. The daemon owns the clock,
the Zenoh session, the prober thread and the log; it calls :meth:`MasterCore.receive`,
:meth:`MasterCore.rtt` and :meth:`MasterCore.tick` with monotonic nanoseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.link import Link
from common.packet import FLAG_SAFE
from common.peer import PeerPort, TickOut
from common.plant import MasterCoeffs, OperatorProfile, PlantParams, master_step
from master.scheduler import PassivityObserver, SigmaScheduler


@dataclass(frozen=True)
class MasterParams:
    """rate_hz: loop rate; b: wave impedance (N s/m, must equal the slave's); timeout_ms: watchdog;
    sigma_master: apply eq. (5) to v here too; oneway_factor: one-way delay = factor x RTT forecast;
    forecast_max_age_ms: the forecast counts as missing (sigma 0) when no valid RTT sample has arrived
    for this long -- the predictors skip lost probes, so without it a delay beyond the probe timeout
    froze the forecast at the last value measured and the table kept its sigma (measured: sigma back
    at 3 with the delay at 2 s)."""

    rate_hz: float = field(default=1000.0, metadata={"min": 1.0, "max": 100_000.0})
    b: float = 10.0
    timeout_ms: float = field(default=100.0, metadata={"min": 1})
    sigma_master: bool = True
    oneway_factor: float = 0.5
    forecast_max_age_ms: float = field(default=1000.0, metadata={"min": 1})
    plant: PlantParams = field(default_factory=PlantParams)
    operator: OperatorProfile = field(default_factory=OperatorProfile)

    def __post_init__(self) -> None:
        # b = 0 ran (every wave then 0/0); rate_hz = 0 died in a ZeroDivisionError
        if not self.b > 0:
            raise ValueError(f"b must be > 0 N s/m, got {self.b}")


class MasterCore(PeerPort):
    def __init__(self, params: MasterParams, link: Link, scheduler: SigmaScheduler, predictor=None):
        super().__init__(params.rate_hz, params.timeout_ms, link)
        self.p = params
        self.sched = scheduler
        self.predictor = predictor
        self.mc = MasterCoeffs.make(params.b, self.dt, params.plant.m_master, params.plant.b_master,
                                    params.plant.k_master)
        self.observer = PassivityObserver(self.dt)
        self.x = self.xdot = 0.0
        self.sigma = 0.0
        self.last_rtt_ms = math.nan
        self.forecast_ms = math.nan
        self.observer_ok = True
        self.k0: int | None = None  # tick at which the link first came up: the operator's time origin
        self.last_valid_rtt_ns: int | None = None  # arrival of the newest usable RTT sample
        self.forecast_stale = False

    # -- inputs ------------------------------------------------------------------------------------------
    def rtt(self, rtt_ms: float, now_ns: int | None = None) -> None:
        """A probe result (NaN = lost) for the predictor; ``now_ns`` (when given) dates it, so a forecast
        that no valid sample has refreshed for ``forecast_max_age_ms`` is treated as missing."""
        self.last_rtt_ms = rtt_ms
        if now_ns is not None and math.isfinite(rtt_ms) and rtt_ms >= 0:
            self.last_valid_rtt_ns = now_ns
        if self.predictor is not None:
            self.predictor.update(rtt_ms)
            self.forecast_ms = self.predictor.forecast(1)

    @property
    def forecast_oneway_s(self) -> float:
        return self.forecast_ms * self.p.oneway_factor / 1e3

    # -- the tick ----------------------------------------------------------------------------------------
    def tick(self, k: int, now_ns: int) -> TickOut:
        events = self.take_events()
        link_up = not self.rx.safe
        if self.k0 is None and self.rx.last_rx_ns is not None:
            self.k0 = k
            events.append(("operator_start", {"tick": k}))
        F_h = 0.0 if self.k0 is None else float(self.p.operator.force((k - self.k0) * self.dt))
        forecast = self.forecast_oneway_s
        last = self.last_valid_rtt_ns
        stale = last is not None and now_ns - last > self.p.forecast_max_age_ms * 1e6
        if stale != self.forecast_stale:
            self.forecast_stale = stale
            events.append(("forecast_stale" if stale else "forecast_fresh",
                           {"last_sample_age_ms": (now_ns - last) / 1e6, "forecast_oneway_ms": forecast * 1e3}))
        if stale:
            forecast = math.nan  # sigma 0: the scheduler's rule for a missing forecast
        sigma, changed = self.sched.update(now_ns, forecast, link_up, self.observer_ok)
        if changed:
            events.append(("sigma", {"sigma_target": self.sched.target, "reason": changed,
                                     "forecast_oneway_ms": self.forecast_oneway_s * 1e3}))
        self.sigma = sigma
        s = self.rx.step(now_ns, sigma if self.p.sigma_master else 0.0)
        if s.event:
            events.append((s.event, {"side": "master", "peer_seq": s.seq}))
        # safe state: the incoming wave is treated as zero, so the port is a damper b: no force from the
        # (lost) slave is displayed and the device cannot run away under the operator's push
        self.x, self.xdot, F_m, u = master_step(self.x, self.xdot, F_h, s.wave_used, self.mc)
        if not s.safe:
            ok = self.observer.update(s.wave_hat, s.wave_used)
            if not ok and self.observer_ok:
                events.append(("observer", {"added_j": self.observer.added, "received_j": self.observer.received}))
            self.observer_ok = ok
        F_m, u = float(F_m), float(u)
        self.int_out += u * self.dt
        seq = self.link.next_seq
        datagram = self.link.encode(now_ns, u, self.int_out, sigma, FLAG_SAFE if s.safe else 0)
        has = s.seq >= 0
        state = (now_ns, seq, max(s.seq, 0), s.send_ns if has else 0, self.x, self.xdot, F_m, u, s.wave_hat,
                 s.wave_used, self.int_out, s.int_rx, s.int_used, s.delta, sigma, F_h,
                 FLAG_SAFE if s.safe else 0, int(has and not s.safe))
        return TickOut(datagram, state, events)
