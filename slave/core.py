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

from common.proto.link import Link
from common.proto.peer import PeerPort, TickOut
from common.science.plant import PlantParams, SlaveCoeffs, Wall, slave_port, slave_step, wall_force
from common.wire.packet import FLAG_SAFE


@dataclass(frozen=True)
class SlaveParams:
    """rate_hz: loop rate; b: wave impedance (N s/m, must equal the master's); timeout_ms: watchdog."""

    rate_hz: float = field(default=1000.0, metadata={"min": 1.0, "max": 100_000.0})
    b: float = 10.0
    timeout_ms: float = field(default=100.0, metadata={"min": 1})
    pc: bool = False
    plant: PlantParams = field(default_factory=PlantParams)
    wall: Wall = field(default_factory=Wall)

    def __post_init__(self) -> None:
        if not self.b > 0:
            raise ValueError(f"b must be > 0 N s/m, got {self.b}")


class SlaveCore(PeerPort):
    def __init__(self, params: SlaveParams, link: Link):
        super().__init__(params.rate_hz, params.timeout_ms, link)
        self.p = params
        pl = params.plant
        self.sc = SlaveCoeffs.make(params.b, self.dt, pl.m_slave, pl.kp, pl.kd, pl.b_slave)
        self._b = params.b  # the b self.sc was made for
        self.x = self.xdot = self.x_sd = 0.0
        self.sigma = 0.0

    def receive(self, datagram: bytes, now_ns: int):
        pkt = super().receive(datagram, now_ns)
        if pkt is not None:
            self.sigma = pkt.sigma if pkt.sigma >= 0 else 0.0  # the slave applies the master's sigma
        return pkt

    def tick(self, k: int, now_ns: int) -> TickOut:
        events = self.take_events()
        s = self.rx.step(now_ns, self.sigma, self.p.pc)
        if s.event:
            events.append((s.event, {"side": "slave", "peer_seq": s.seq}))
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
        self.int_out += v * self.dt
        self.energy_out += 0.5 * v * v * self.dt
        self.b_out = self._b
        seq = self.link.next_seq
        datagram = self.link.encode(now_ns, v, self.int_out, self.sigma, FLAG_SAFE if s.safe else 0,
                                    b=self._b, energy=self.energy_out)
        has = s.seq >= 0
        state = (now_ns, seq, max(s.seq, 0), s.send_ns if has else 0, self.x, self.xdot, F_s, v, s.wave_hat,
                 u, self.int_out, s.int_rx, s.int_used, s.delta, self.sigma, F_env,
                 FLAG_SAFE if s.safe else 0, int(has and not s.safe), int(s.safe), float(self._b), s.balance)
        return TickOut(datagram, state, events)
