"""The slave's control core, sans-I/O: datagrams in, datagrams and log rows out.

Per tick (paper Fig. 1, robot side): newest u -> eq. (5) with the sigma the master put in the packet ->
passivity observer (and controller when ``pc``) -> wave port closed by the PD controller (eq. 1),
decoded with the wave impedance b the packet carries (the master's gain schedule; it ramps log b, so
the slave follows bumplessly) -> slave plant against the environment; v (encoded with the same b)
and its running integral and energy go back. Watchdog: no valid packet for ``timeout_ms`` -> safe
state (incoming wave treated as zero: the port becomes a damper b on the PD set-point, so the arm
comes to rest and the contact force relaxes), resumed with the integrals resynchronised (no energy jump).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common.io.logschema import SlaveState
from common.proto.events import transition
from common.proto.link import Link
from common.proto.peer import PeerPort, PortParams, TickOut
from common.science.plant import SlaveCoeffs, Wall, slave_port, slave_step, wall_force
from common.wire.packet import FLAG_SAFE


@dataclass(frozen=True)
class SlaveParams(PortParams):
    """The slave's ``[control]``: :class:`~common.proto.peer.PortParams` (rate_hz, b, timeout_ms, pc, plant;
    b must equal the master's starting b, the packets then carry the b to decode with) plus the environment.

    Parameters
    ----------
    wall : Wall
        The environment the slave touches.
    """

    wall: Wall = field(default_factory=Wall)


class SlaveCore:
    """The slave's per-tick control law, sans-I/O.

    Parameters
    ----------
    params : SlaveParams
        Loop rate, plant, environment (wall), watchdog.
    link : Link
        The authenticated link to the master (composed into :attr:`port`).
    """

    def __init__(self, params: SlaveParams, link: Link):
        self.port = PeerPort(params.rate_hz, params.timeout_ms, link)
        self.link = link
        self.dt = self.port.dt
        self.p = params
        pl = params.plant
        self.sc = SlaveCoeffs.make(params.b, self.dt, pl.m_slave, pl.kp, pl.kd, pl.b_slave)
        self._b = params.b  # the b self.sc was made for
        self.x = self.xdot = self.x_sd = 0.0

    @property
    def sigma(self) -> float:
        """The sigma (1/s) the master put in the packet held (0 before the first): the slave applies it."""
        pkt = self.link.peer
        return pkt.sigma if pkt is not None and pkt.sigma >= 0 else 0.0

    def receive(self, datagram: bytes, now_ns: int):
        """A datagram from the master (:meth:`common.proto.peer.PeerPort.receive`).

        Parameters
        ----------
        datagram : bytes
            The master's bytes as received.
        now_ns : int
            Arrival time (ns, monotonic clock).

        Returns
        -------
        Packet or None
            The master's packet (its wave is u) when the link accepted it.
        """
        return self.port.receive(datagram, now_ns)

    def bye(self, now_ns: int) -> bytes:
        """The last packet, sent on shutdown: the master goes safe at once instead of after its watchdog.

        Parameters
        ----------
        now_ns : int
            Send time (ns, monotonic clock).

        Returns
        -------
        bytes
            A BYE packet (:meth:`common.proto.peer.PeerPort.bye`).
        """
        return self.port.bye(now_ns)

    def tick(self, k: int, now_ns: int) -> TickOut:
        """One control tick: the incoming wave with the packet's sigma and b, the PD port, the slave plant against
        the wall, the packet to send.

        Parameters
        ----------
        k : int
            Tick number.
        now_ns : int
            Tick time (ns, monotonic clock).

        Returns
        -------
        TickOut
            The datagram, the ``/slave/state`` row and the events (``safe``/``resume``, the port's, the link's).
        """
        events = self.port.take_events()
        sigma = self.sigma
        s = self.port.step(now_ns, sigma, self.p.pc)
        ev = transition(s.event, "slave", s.seq)
        if ev is not None:
            events.append(ev)
        if s.seq >= 0 and s.b != self._b:
            # the master's schedule moved b: decode (and answer) with the packet's b
            pl = self.p.plant
            self.sc = SlaveCoeffs.make(s.b, self.dt, pl.m_slave, pl.kp, pl.kd, pl.b_slave)
            self._b = s.b
        u = s.wave_used  # 0 in the safe state
        F_s, xd_sd, v = slave_port(u, self.x_sd, self.x, self.xdot, self.sc)
        w = self.p.wall
        F_env = float(wall_force(self.x, self.xdot, w))
        self.x, self.xdot, self.x_sd = slave_step(self.x, self.xdot, self.x_sd, F_s, xd_sd, F_env, self.sc)
        F_s, v = float(F_s), float(v)
        seq, datagram = self.port.send(now_ns, v, sigma, s.safe, self._b)
        has = s.seq >= 0
        state = SlaveState(
            t_ns=now_ns, seq=seq, peer_seq=max(s.seq, 0), peer_send_ns=s.send_ns if has else 0, x=self.x,
            xdot=self.xdot, f=F_s, wave_out=v, wave_in=s.wave_hat, wave_used=u, int_out=self.port.int_out,
            int_in=s.int_rx, int_used=s.int_used, delta=s.delta, sigma=sigma, f_env=F_env,
            flags=FLAG_SAFE if s.safe else 0, has_peer=int(has and not s.safe), safe=int(s.safe),
            b=float(self._b), balance=s.balance)
        return TickOut(datagram, state, events)
