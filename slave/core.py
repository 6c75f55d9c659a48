"""The slave's control core, sans-I/O: datagrams in, datagrams and log rows out.

Per tick (paper Fig. 1, robot side): newest u -> eq. (5) with the sigma the master put in the packet ->
wave port closed by the PD controller (eq. 1) -> slave plant against the environment; v and its running
integral go back. Watchdog: no valid packet for ``timeout_ms`` -> safe state (incoming wave treated as
zero: the port becomes a damper b on the PD set-point, so the arm comes to rest and the contact force
relaxes), resumed with the integrals resynchronised (no energy jump).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common.link import Link
from common.packet import FLAG_BYE, FLAG_SAFE
from common.plant import PlantParams, SlaveCoeffs, Wall, slave_port, slave_step, wall_force
from common.receiver import WaveReceiver


@dataclass(frozen=True)
class SlaveParams:
    """rate_hz: loop rate; b: wave impedance (N s/m, must equal the master's); timeout_ms: watchdog."""

    rate_hz: float = field(default=1000.0, metadata={"min": 1.0, "max": 100_000.0})
    b: float = 10.0
    timeout_ms: float = field(default=100.0, metadata={"min": 1})
    plant: PlantParams = field(default_factory=PlantParams)
    wall: Wall = field(default_factory=Wall)

    def __post_init__(self) -> None:
        if not self.b > 0:
            raise ValueError(f"b must be > 0 N s/m, got {self.b}")


@dataclass
class SlaveTick:
    datagram: bytes
    state: tuple  # /slave/state row
    events: list[tuple[str, dict]]


class SlaveCore:
    def __init__(self, params: SlaveParams, link: Link):
        self.p = params
        self.dt = 1.0 / params.rate_hz
        self.link = link
        self.rx = WaveReceiver(self.dt, int(params.timeout_ms * 1e6))
        pl = params.plant
        self.sc = SlaveCoeffs.make(params.b, self.dt, pl.m_slave, pl.kp, pl.kd, pl.b_slave)
        self.x = self.xdot = self.x_sd = 0.0
        self.int_out = 0.0
        self.sigma = 0.0
        self._events: list[tuple[str, dict]] = []

    def receive(self, datagram: bytes, now_ns: int) -> None:
        pkt = self.link.receive(datagram, now_ns)
        if pkt is None:
            return
        if pkt.flags & FLAG_BYE:
            self._events.append(("peer_bye", {"seq": pkt.seq}))
            self.rx.last_rx_ns = None
            self.link.reset_peer()
            self.rx.reset_peer()
            return
        if self.rx.accept(pkt.seq, pkt.send_ns, pkt.wave, pkt.integral, now_ns):
            self.sigma = pkt.sigma if pkt.sigma >= 0 else 0.0

    def peer_restarted(self) -> None:
        self.link.reset_peer()
        self.rx.reset_peer()

    def tick(self, k: int, now_ns: int) -> SlaveTick:
        events, self._events = self._events, []
        s = self.rx.step(now_ns, self.sigma)
        if s.event:
            events.append((s.event, {"side": "slave", "peer_seq": s.seq}))
        u = s.wave_used  # 0 in the safe state
        F_s, xd_sd, v = slave_port(u, self.x_sd, self.x, self.xdot, self.sc)
        w = self.p.wall
        F_env = float(wall_force(self.x, self.xdot, w))
        self.x, self.xdot, self.x_sd = slave_step(self.x, self.xdot, self.x_sd, F_s, xd_sd, F_env, self.sc)
        F_s, v = float(F_s), float(v)
        self.int_out += v * self.dt
        seq = self.link.next_seq
        datagram = self.link.encode(now_ns, v, self.int_out, self.sigma, FLAG_SAFE if s.safe else 0)
        has = s.seq >= 0
        state = (now_ns, seq, max(s.seq, 0), s.send_ns if has else 0, self.x, self.xdot, F_s, v, s.wave_hat,
                 u, self.int_out, s.int_rx, s.int_used, s.delta, self.sigma, F_env,
                 FLAG_SAFE if s.safe else 0, int(has and not s.safe), int(s.safe))
        return SlaveTick(datagram, state, events)

    def bye(self, now_ns: int) -> bytes:
        return self.link.encode(now_ns, 0.0, self.int_out, 0.0, FLAG_BYE | FLAG_SAFE)
