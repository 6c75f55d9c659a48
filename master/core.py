"""The master's control core, sans-I/O: datagrams and RTT samples in, datagrams and log rows out.

Per tick (paper Fig. 1, operator side): operator force (its time origin is the moment the link first
comes up: the operator starts once teleoperation is established; a "track" operator is a hand impedance
pulling the master to an intended position) -> master plant -> wave port (eq. 1) with the incoming v
corrected by eq. (5) and watched by the passivity observer (clipped by the controller when ``pc``); u,
its running integral and energy go out in the packet together with the gains in force (b, sigma), which
the one gain policy (master.policy.GainPolicy: forecast -> table -> ramp -> staleness) picks. The daemon owns the clock,
the Zenoh session, the prober thread and the log; it calls :meth:`MasterCore.receive`,
:meth:`MasterCore.rtt` and :meth:`MasterCore.tick` with monotonic nanoseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.proto.link import Link
from common.proto.peer import PeerPort, TickOut
from common.science.passivity import GenerationGuard
from common.science.plant import MasterCoeffs, OperatorProfile, PlantParams, hand_force, master_step
from common.wire.packet import FLAG_SAFE
from master.policy import GainPolicy


@dataclass(frozen=True)
class MasterParams:
    """rate_hz: loop rate; b: the plant coefficients' initial wave impedance (N s/m; the policy's b is in
    force from the first tick, and every packet tells the slave which b it carries); timeout_ms:
    watchdog; sigma_master: apply eq. (5) to v here too; oneway_factor: one-way delay = factor x RTT
    forecast; pc: passivity controller on the incoming wave (common.science.passivity); observer_trip_j: a
    deficit of the passivity observer above this (J) counts as a trip (sigma forced to 0 by the
    policy). The forecast's staleness rule belongs to the policy (policy.max_age_s)."""

    rate_hz: float = field(default=1000.0, metadata={"min": 1.0, "max": 100_000.0})
    b: float = 10.0
    timeout_ms: float = field(default=100.0, metadata={"min": 1})
    sigma_master: bool = True
    oneway_factor: float = 0.5
    pc: bool = False
    observer_trip_j: float = 0.05
    plant: PlantParams = field(default_factory=PlantParams)
    operator: OperatorProfile = field(default_factory=OperatorProfile)

    def __post_init__(self) -> None:
        # b = 0 ran (every wave then 0/0); rate_hz = 0 died in a ZeroDivisionError
        if not self.b > 0:
            raise ValueError(f"b must be > 0 N s/m, got {self.b}")


class MasterCore(PeerPort):
    def __init__(self, params: MasterParams, link: Link, policy: GainPolicy, predictor=None):
        super().__init__(params.rate_hz, params.timeout_ms, link)
        self.p = params
        self.policy = policy
        self.predictor = predictor
        self.b = policy.b
        self.mc = self._coeffs(self.b)
        self.guard = GenerationGuard()
        self._guard_base = 0.0
        self.x = self.xdot = 0.0
        self.sigma = 0.0
        self.b_target = self.b
        self.last_rtt_ms = math.nan
        self.forecast_ms = math.nan
        self.observer_ok = True
        self.k0: int | None = None  # tick at which the link first came up: the operator's time origin
        self.last_valid_rtt_ns: int | None = None  # arrival of the newest usable RTT sample
        self.forecast_stale = False

    def _coeffs(self, b: float) -> MasterCoeffs:
        pl = self.p.plant
        return MasterCoeffs.make(b, self.dt, pl.m_master, pl.b_master, pl.k_master)

    # -- inputs ------------------------------------------------------------------------------------------
    def rtt(self, rtt_ms: float, now_ns: int | None = None) -> None:
        """A probe result (NaN = lost) for the predictor; ``now_ns`` (when given) dates it, so a forecast
        that no valid sample has refreshed for the policy's ``max_age_s`` is treated as missing."""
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
        forecast = self.forecast_oneway_s
        g = self.policy.update(now_ns, forecast, self.last_valid_rtt_ns, link_up, self.observer_ok)
        stale = self.policy.stale and self.last_valid_rtt_ns is not None
        if stale != self.forecast_stale:
            self.forecast_stale = stale
            last = self.last_valid_rtt_ns
            events.append(("forecast_stale" if stale else "forecast_fresh",
                           {"last_sample_age_ms": (now_ns - last) / 1e6 if last is not None else None,
                            "forecast_oneway_ms": forecast * 1e3}))
        if g.changed:
            events.append(("gains", {"b_target": g.b_target, "sigma_target": g.sigma_target, "reason": g.changed,
                                     "forecast_oneway_ms": forecast * 1e3}))
        self.sigma, self.b_target = g.sigma, g.b_target
        if g.b != self.b:
            self.b = g.b
            self.mc = self._coeffs(g.b)
        sigma = g.sigma
        s = self.rx.step(now_ns, sigma if self.p.sigma_master else 0.0, self.p.pc)
        if s.event:
            events.append((s.event, {"side": "master", "peer_seq": s.seq}))
            if s.event == "resume":
                self._guard_base = self.guard.generated
        if self.k0 is None:
            F_h = 0.0
        else:
            op = self.p.operator
            t = (k - self.k0) * self.dt
            if op.is_track:
                r, rd = op.reference(float(t))
                F_h = float(hand_force(r, rd, self.x, self.xdot, op.kh, op.bh))
            else:
                F_h = float(op.force(t))
        # safe state: the incoming wave is treated as zero, so the port is a damper b: no force from the
        # (lost) slave is displayed and the device cannot run away under the operator's push
        self.x, self.xdot, F_m, u = master_step(self.x, self.xdot, F_h, s.wave_used, self.mc)
        if not s.safe:
            gen = self.guard.update(s.balance)
            ok = gen - self._guard_base <= self.p.observer_trip_j
            if not ok and self.observer_ok:
                events.append(("observer", {"generated_j": gen - self._guard_base, "balance_j": s.balance}))
            if not ok:
                self._guard_base = gen  # re-arm: the policy holds sigma at 0 for its holdoff
            self.observer_ok = ok
        F_m, u = float(F_m), float(u)
        self.int_out += u * self.dt
        self.energy_out += 0.5 * u * u * self.dt
        self.b_out = self.b
        seq = self.link.next_seq
        datagram = self.link.encode(now_ns, u, self.int_out, sigma, FLAG_SAFE if s.safe else 0, b=self.b,
                                    energy=self.energy_out)
        has = s.seq >= 0
        state = (now_ns, seq, max(s.seq, 0), s.send_ns if has else 0, self.x, self.xdot, F_m, u, s.wave_hat,
                 s.wave_used, self.int_out, s.int_rx, s.int_used, s.delta, sigma, F_h,
                 FLAG_SAFE if s.safe else 0, int(has and not s.safe), self.b, s.balance)
        return TickOut(datagram, state, events)
