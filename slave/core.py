"""The slave's control core, sans-I/O: datagrams in, datagrams and log rows out; the robot behind the plant
interface (:class:`common.science.device.Device`: the built-in simulated slave by default, an external
process over Zenoh, an arm model).

Per tick (paper Fig. 1, robot side): newest u -> eq. (5) with the sigma the master put in the packet ->
passivity observer (and controller when ``pc``) -> wave port closed by the PD controller (eq. 1),
decoded with the wave impedance b the packet carries (the master's gain schedule; it ramps log b, so
the slave follows bumplessly) -> slave plant against the environment; v (encoded with the same b)
and its running integral and energy go back. Watchdog: no valid packet for ``timeout_ms`` -> safe
state (incoming wave treated as zero: the port becomes a damper b on the PD set-point, so the arm
comes to rest and the contact force relaxes), resumed with the integrals resynchronised (no energy jump).
The device's own stream is watched the same way: no sample for ``timeout_ms`` -> safe state (no wave is
sent, ``device_lost``), until it streams again (``device_back``).

With ``dof = n > 1`` every wave quantity is an array of n axes (diagonal b, eq. 1 per axis).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.io.logschema import SlaveState
from common.proto.events import transition
from common.proto.link import Link
from common.proto.peer import PeerPort, PortCore, PortParams, TickOut
from common.science.device import Device, SimSlave, zeros
from common.science.plant import SlaveCoeffs, Wall, slave_port
from common.wire.packet import FLAG_SAFE


@dataclass(frozen=True)
class SlaveParams(PortParams):
    """The slave's ``[control]``: :class:`~common.proto.peer.PortParams` (rate_hz, b, timeout_ms, pc, plant;
    b must equal the master's starting b, the packets then carry the b to decode with) plus the environment.

    Parameters
    ----------
    wall : Wall
        The environment the simulated slave touches.
    wall_normal : tuple of float
        With several axes: the normal of one planar wall ``normal . x > wall.position`` (couples the axes);
        empty: the wall acts per axis (a box corner).
    """

    wall: Wall = field(default_factory=Wall)
    wall_normal: tuple[float, ...] = ()


class SlaveCore(PortCore):
    """The slave's per-tick control law, sans-I/O.

    Parameters
    ----------
    params : SlaveParams
        Loop rate, plant, environment (wall), watchdog.
    link : Link
        The authenticated link to the master (composed into :attr:`port`; its dof must be ``params.dof``).
    device : Device, optional
        The robot (default: the simulated slave of ``params``).
    """

    ROLE = "slave"

    def __init__(self, params: SlaveParams, link: Link, device: Device | None = None):
        if link.dof != params.dof:
            raise ValueError(f"the link has {link.dof} axes, control.dof is {params.dof}")
        self.port = PeerPort(params.rate_hz, params.timeout_ms, link)
        self.link = link
        self.dt = self.port.dt
        self.p = params
        self.dof = params.dof
        pl = params.plant
        self.dev = device if device is not None else SimSlave(pl, params.wall, self.dt, params.dof,
                                                               params.wall_normal)
        if self.dev.dof != params.dof:
            raise ValueError(f"the device has {self.dev.dof} axes, control.dof is {params.dof}")
        self.sc = SlaveCoeffs.make(params.b, self.dt, pl.m_slave, pl.kp, pl.kd, pl.b_slave)
        self._b = params.b  # the b self.sc was made for
        self.x = self.xdot = self.x_sd = zeros(params.dof)
        self._init_device_watch()
        self._b_logged = (None, None)

    @property
    def sigma(self) -> float:
        """The sigma (1/s) the master put in the packet held (0 before the first): the slave applies it."""
        pkt = self.link.peer
        return pkt.sigma if pkt is not None and pkt.sigma >= 0 else 0.0

    def _b_row(self):
        """The b logged: a float for one axis, one per axis else (cached per b)."""
        if self._b_logged[0] is not self._b:
            self._b_logged = (self._b, _axes_b(self._b, self.dof))
        return self._b_logged[1]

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
        st = self.dev.read(now_ns)
        ok = self._watch_device(st, now_ns, events)
        s = self.port.step(now_ns, sigma, self.p.pc)
        ev = transition(s.event, "slave", s.seq)
        if ev is not None:
            events.append(ev)
        safe = s.safe or not ok
        self._tell_safe(now_ns, safe)
        if s.seq >= 0 and s.b is not self._b and not _same(s.b, self._b):
            # the master's schedule moved b: decode (and answer) with the packet's b
            pl = self.p.plant
            self.sc = SlaveCoeffs.make(s.b, self.dt, pl.m_slave, pl.kp, pl.kd, pl.b_slave)
            self._b = s.b
        u = s.wave_used if ok else zeros(self.dof)  # 0 in the safe state
        if ok:
            self.x, self.xdot, F_env = st.x, st.xdot, st.f_ext
        else:
            F_env = zeros(self.dof)
        F_s, xd_sd, v = slave_port(u, self.x_sd, self.x, self.xdot, self.sc)
        if ok:
            # the PD force and the set-point it tracks this tick, F_s = kp (x_sd - x) + kd (xd_sd - xdot) (for
            # a device that closes the PD itself); then the set-point moves on
            self.dev.command(now_ns, F_s, setpoint=(self.x_sd, xd_sd))
            self.x_sd = self.x_sd + self.dt * xd_sd
            after = self.dev.read(now_ns)  # the state the command produced (a simulated device steps at once)
            if after is not None:
                self.x, self.xdot = after.x, after.xdot
        else:
            # no device: no wave goes out, and the set-point holds (it follows the robot once it is back)
            v = zeros(self.dof)
            F_s = zeros(self.dof)
        if self.dof == 1:
            F_s, v = float(F_s), float(v)
        seq, datagram = self.port.send(now_ns, v, sigma, safe, self._b)
        has = s.seq >= 0
        state = SlaveState(
            t_ns=now_ns, seq=seq, peer_seq=max(s.seq, 0), peer_send_ns=s.send_ns if has else 0, x=self.x,
            xdot=self.xdot, f=F_s, wave_out=v, wave_in=s.wave_hat, wave_used=u, int_out=self.port.int_out,
            int_in=s.int_rx, int_used=s.int_used, delta=s.delta, sigma=sigma, f_env=F_env,
            flags=FLAG_SAFE if safe else 0, has_peer=int(has and not safe), safe=int(safe),
            b=self._b_row(), balance=s.balance)
        return TickOut(datagram, state, events)


def _same(a, b) -> bool:
    """Equal gains, scalars or per-axis arrays (a packet's b is a new array each tick: compared as floats,
    several times cheaper than numpy's array_equal at n <= 16)."""
    if type(a) is np.ndarray and type(b) is np.ndarray and a.shape == b.shape and a.ndim == 1:
        return a.tolist() == b.tolist()
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(a, b))
    return a == b


def _axes_b(b, dof: int):
    """The b logged: a float for one axis, one per axis else."""
    return float(b) if dof == 1 else np.broadcast_to(np.asarray(b, float), (dof,)).copy()
