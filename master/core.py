"""The master's control core, sans-I/O: datagrams and RTT samples in, datagrams and log rows out.

Per tick (paper Fig. 1, operator side): operator force (its time origin is the moment the link first
comes up: the operator starts once teleoperation is established; a "track" operator is a hand impedance
pulling the master to an intended position) -> master plant -> wave port (eq. 1) with the incoming v
corrected by eq. (5) and watched by the passivity observer (clipped by the controller when ``pc``); u,
its running integral and energy go out in the packet together with the gains in force (b, sigma), which
the one gain policy (master.policy.GainPolicy: forecast -> table -> ramp -> staleness) picks. The daemon owns the clock,
the Zenoh session, the prober and the log; it calls :meth:`MasterCore.receive`, :meth:`MasterCore.rtt`
(prober samples) and :meth:`MasterCore.tick` with monotonic nanoseconds. The core composes the peer
port (``core.port``: link, receiver, watchdog), reads the gains from the one policy object, and feeds
the in-band RTT to its predictor itself (``inband_every``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.io.logschema import DelayRow, MasterState
from common.proto.events import transition
from common.proto.link import Link
from common.proto.peer import PeerPort, PortCore, PortParams, TickOut
from common.science.device import Device, SimMaster, zeros
from common.science.passivity import GenerationGuard
from common.science.plant import MasterCoeffs, OperatorProfile
from common.science.wave import master_port
from common.wire.packet import FLAG_SAFE
from master.events import Forecast, GainsChanged, ObserverTrip, OperatorStart
from master.policy import GainPolicy


@dataclass(frozen=True)
class MasterParams(PortParams):
    """The master's ``[control]``: :class:`~common.proto.peer.PortParams` (rate_hz, b, timeout_ms, pc, plant)
    plus its own. The forecast's staleness rule belongs to the policy (``policy.max_age_s``).

    Parameters
    ----------
    sigma_master : bool
        Apply eq. (5) to v here too.
    oneway_factor : float
        One-way delay = this x the RTT forecast.
    observer_trip_j : float
        A deficit of the passivity observer above this counts as a trip (J): the policy forces sigma to 0.
    operator : OperatorProfile
        The simulated operator.
    direction : tuple of float
        With several axes: the direction the simulated operator pushes or reaches along (empty: the first
        axis).
    b_scale : tuple of float
        With several axes: each axis' wave impedance as a multiple of the scheduled b (eq. 1 allows a
        diagonal b; empty: all 1).
    """

    sigma_master: bool = True
    oneway_factor: float = 0.5
    observer_trip_j: float = 0.05
    operator: OperatorProfile = field(default_factory=OperatorProfile)
    direction: tuple[float, ...] = ()
    b_scale: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.b_scale and (len(self.b_scale) != self.dof or not all(x > 0 and math.isfinite(x)
                                                                        for x in self.b_scale)):
            raise ValueError(f"b_scale must be {self.dof} finite values > 0, got {self.b_scale}")
        if self.direction and len(self.direction) != self.dof:
            raise ValueError(f"direction must have {self.dof} values, got {len(self.direction)}")


class MasterCore(PortCore):
    """The master's per-tick control law, sans-I/O.

    Parameters
    ----------
    params : MasterParams
        Loop rate, plant, operator, watchdog.
    link : Link
        The authenticated link to the slave (composed into :attr:`port`).
    policy : GainPolicy
        The one owner of b and sigma (and their targets).
    predictor : object, optional
        An RTT predictor (``update(rtt_ms)``, ``forecast(h) -> ms``) from ``probe.predictors``.
    inband_every : int, optional
        Feed the RTT the packets measure themselves (``Link.last_rtt_ns``) to the predictor every this many
        ticks (None: RTT samples come only through :meth:`rtt`, e.g. from a prober).
    device : Device, optional
        The operator's device (default: the simulated master and operator of ``params``).
    """

    ROLE = "master"

    def __init__(self, params: MasterParams, link: Link, policy: GainPolicy, predictor=None,
                 inband_every: int | None = None, device: Device | None = None):
        if link.dof != params.dof:
            raise ValueError(f"the link has {link.dof} axes, control.dof is {params.dof}")
        self.dof = params.dof
        self.dev = device if device is not None else SimMaster(params.plant, params.operator, 1.0 / params.rate_hz,
                                                               params.dof, params.direction)
        if self.dev.dof != params.dof:
            raise ValueError(f"the device has {self.dev.dof} axes, control.dof is {params.dof}")
        self._b_scale = np.asarray(params.b_scale, float) if params.b_scale else 1.0
        self.port = PeerPort(params.rate_hz, params.timeout_ms, link)
        self.link = link
        self.dt = self.port.dt
        self.p = params
        self.policy = policy
        self.predictor = predictor
        self.inband_every = inband_every
        self._coeffs_b = policy.b  # the b self.mc was made for
        self.mc = self._coeffs(policy.b)
        self.guard = GenerationGuard()
        self._guard_base = 0.0
        self.x = self.xdot = zeros(params.dof)
        self._init_device_watch()
        self.last_rtt_ms = math.nan
        self.forecast_ms = math.nan
        self.observer_ok = True
        self.k0: int | None = None  # tick at which the link first came up: the operator's time origin
        self.last_valid_rtt_ns: int | None = None  # arrival of the newest usable RTT sample
        self.forecast_stale = False
        self._last_inband_ns: int | None = None
        self._fresh_rtt = False  # an RTT sample arrived since the last tick: log a /master/delay row

    def _coeffs(self, b: float) -> MasterCoeffs:
        pl = self.p.plant
        return MasterCoeffs.make(self.axes_b(b), self.dt, pl.m_master, pl.b_master, pl.k_master)

    def axes_b(self, b: float):
        """The wave impedance of each axis for the scheduled ``b`` (N s/m): ``b`` for one axis, ``b * b_scale``
        else."""
        return b if self.dof == 1 else np.broadcast_to(b * self._b_scale, (self.dof,)).copy()

    # -- inputs ------------------------------------------------------------------------------------------
    def rtt(self, rtt_ms: float, now_ns: int | None = None) -> None:
        """A probe result for the predictor.

        A forecast that no valid sample has refreshed for the policy's ``max_age_s`` is treated as missing.

        Parameters
        ----------
        rtt_ms : float
            The round trip (ms; NaN = lost).
        now_ns : int, optional
            When it arrived (ns, monotonic clock): dates it for the staleness rule.
        """
        self.last_rtt_ms = rtt_ms
        self._fresh_rtt = True
        if now_ns is not None and math.isfinite(rtt_ms) and rtt_ms >= 0:
            self.last_valid_rtt_ns = now_ns
        if self.predictor is not None:
            self.predictor.update(rtt_ms)
            self.forecast_ms = self.predictor.forecast(1)

    @property
    def forecast_oneway_s(self) -> float:
        return self.forecast_ms * self.p.oneway_factor / 1e3

    def _inband(self, k: int, now_ns: int) -> None:
        """The in-band RTT (the echo fields of the slave's packets) as the predictor's sample source."""
        if self.inband_every is None or k % self.inband_every:
            return
        r = self.link.last_rtt_ns
        if r is not None and r != self._last_inband_ns:
            self._last_inband_ns = r
            self.rtt(r / 1e6, now_ns)

    def _delay_row(self, now_ns: int) -> DelayRow:
        ib = self.link.last_rtt_ns
        pol = self.policy
        return DelayRow(t_ns=now_ns, rtt_ms=self.last_rtt_ms, inband_rtt_ms=ib / 1e6 if ib is not None else math.nan,
                        forecast_oneway_ms=self.forecast_oneway_s * 1e3, sigma_target=pol.sigma_target,
                        sigma=pol.sigma, b_target=pol.b_target, b=pol.b, stale=int(pol.stale))

    # -- the tick ----------------------------------------------------------------------------------------
    def tick(self, k: int, now_ns: int) -> TickOut:
        """One control tick: the gains, the incoming wave, the operator and master plant, the packet to send.

        Parameters
        ----------
        k : int
            Tick number.
        now_ns : int
            Tick time (ns, monotonic clock).

        Returns
        -------
        TickOut
            The datagram, the ``/master/state`` row, the events (``OperatorStart``, ``Forecast``,
            ``GainsChanged``, ``ObserverTrip``, the port's and the link's) and a ``/master/delay`` row when a new
            RTT sample arrived.
        """
        self._inband(k, now_ns)
        events = self.port.take_events()
        link_up = not self.port.safe
        if self.k0 is None and self.link.last_rx_ns is not None:
            self.k0 = k
            events.append(OperatorStart(k))
        forecast = self.forecast_oneway_s
        g = self.policy.update(now_ns, forecast, self.last_valid_rtt_ns, link_up, self.observer_ok)
        stale = self.policy.stale and self.last_valid_rtt_ns is not None
        if stale != self.forecast_stale:
            self.forecast_stale = stale
            last = self.last_valid_rtt_ns
            age = (now_ns - last) / 1e6 if last is not None else None
            events.append(Forecast(stale, age, forecast * 1e3))
        if g.changed:
            events.append(GainsChanged(g.b_target, g.sigma_target, g.changed, forecast * 1e3))
        if g.b != self._coeffs_b:
            self._coeffs_b = g.b
            self.mc = self._coeffs(g.b)
        sigma = g.sigma
        s = self.port.step(now_ns, sigma if self.p.sigma_master else 0.0, self.p.pc)
        ev = transition(s.event, "master", s.seq)
        if ev is not None:
            events.append(ev)
            if s.event == "resume":
                self._guard_base = self.guard.generated
        safe = s.safe or not self.device_ok
        self._tell_safe(now_ns, safe)
        # the port as a force and a damping on the device (eq. 1: F_m = b xdot - sqrt(2b) v; the operator feels
        # -F_m): in the safe state the incoming wave is treated as zero, so the port is a damper b: no force
        # from the (lost) slave is displayed and the device cannot run away under the operator's push
        v = s.wave_used
        mc = self.mc
        self.dev.command(now_ns, mc.s * v, mc.b)
        st = self.dev.read(now_ns)
        ok = self._watch_device(st, now_ns, events)
        safe = s.safe or not ok
        if ok:
            self.x, self.xdot, F_h = st.x, st.xdot, st.f_ext
            F_m, u = master_port(self.xdot, v, mc.b, mc.s)  # u from the velocity the command produced
        else:
            F_h = F_m = u = zeros(self.dof)  # no device: nothing is sent but a safe packet
        if not s.safe:
            gen = self.guard.update(s.balance if self.dof == 1 else min(s.balance.tolist()))
            ok_obs = gen - self._guard_base <= self.p.observer_trip_j
            if not ok_obs and self.observer_ok:
                events.append(ObserverTrip(gen - self._guard_base, float(np.sum(s.balance))))
            if not ok_obs:
                self._guard_base = gen  # re-arm: the policy holds sigma at 0 for its holdoff
            self.observer_ok = ok_obs
        if self.dof == 1:
            F_m, u, F_h = float(F_m), float(u), float(F_h)
        b_axes = self.mc.b if self.dof > 1 else g.b  # the coefficients were made for g.b (above)
        seq, datagram = self.port.send(now_ns, u, sigma, safe, b_axes)
        has = s.seq >= 0
        state = MasterState(
            t_ns=now_ns, seq=seq, peer_seq=max(s.seq, 0), peer_send_ns=s.send_ns if has else 0, x=self.x,
            xdot=self.xdot, f=F_m, wave_out=u, wave_in=s.wave_hat, wave_used=s.wave_used, int_out=self.port.int_out,
            int_in=s.int_rx, int_used=s.int_used, delta=s.delta, sigma=sigma, f_h=F_h,
            flags=FLAG_SAFE if safe else 0, has_peer=int(has and not safe), b=b_axes, balance=s.balance)
        rows = ()
        if self._fresh_rtt:
            self._fresh_rtt = False
            rows = (("/master/delay", self._delay_row(now_ns)),)
        return TickOut(datagram, state, events, rows)
