"""The receive side of one wave port, shared by the master (v) and the slave (u) daemons.

Pure state machine: feed it the accepted packets (newest-by-sequence filtering and authentication
happen in the link layer before), then call :meth:`WaveReceiver.step` once per control tick with the
time and sigma. It holds the newest packet, applies eq. (5) (common.science.integral.balance_step), and runs
the watchdog: the held packet older than ``timeout_ns`` -> safe state (the incoming wave is treated as
zero, Delta frozen). When packets return it resynchronises the used integral to the received one (Delta
restarts at 0), so the feedback does not dump the integral lost during the outage into the port as
an energy spike.

The watchdog times the packet's *age*, not its arrival: ``accept`` takes the time the packet would have
arrived over the path's fastest recent round trip (``Link.arrival_ns``: the sender's stamp mapped to our
clock by the echoed-stamp offset estimate), so a packet that sat in a queue counts as old from the start.
Self-stall rule: if our own ticks are more than ``timeout_ns`` apart (the process was stopped, the host
stalled), the tick after the gap is safe whatever is held, and the integrals resynchronise; the owner
(``PeerPort``) then tells the link to take only packets sent after the peer heard us again.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.science.integral import balance_step
from common.science.passivity import passivity_step


@dataclass
class RxSample:
    """What the port uses this tick."""

    wave_hat: float  # held (raw) wave
    wave_used: float  # after eq. (5), or 0 in the safe state
    int_rx: float  # integral carried by the held packet
    int_used: float  # integral of what was used
    delta: float
    seq: int  # seq of the held packet (-1: none yet)
    send_ns: int  # its send stamp (peer clock)
    safe: bool
    event: str | None  # "safe" / "resume" / None
    b: float = 10.0  # wave impedance the held packet was encoded with (N s/m)
    balance: float = 0.0  # passivity observer of this direction: energy received - used (J)
    age_ns: int = -1  # age of the held packet at this tick beyond the path delay (-1: none held)
    stall: bool = False  # this tick follows a gap in our own ticks longer than the timeout


class WaveReceiver:
    def __init__(self, dt: float, timeout_ns: int):
        self.dt = dt
        self.timeout_ns = timeout_ns
        self.seq = -1
        self.send_ns = 0
        self.wave = 0.0
        self.integral = 0.0
        self.used = 0.0
        self.b = 10.0
        self.energy = 0.0  # sender's running wave energy carried by the held packet (J)
        self.energy_used = 0.0  # what this port has used (J)
        self.last_rx_ns: int | None = None
        self.safe = True  # until the first packet
        self._resync = True
        self.last_step_ns: int | None = None
        self.stall_ns: int | None = None  # tick time at which our newest own stall was detected
        self.stall_gap_ns = 0  # how long that gap was
        self.stalls = 0

    def check_stall(self, now_ns: int) -> bool:
        """True if our own previous tick is more than the timeout ago (a stall of this process or host);
        the first call after the gap records it (``stall_ns``, ``stall_gap_ns``, ``stalls``)."""
        last = self.last_step_ns
        if last is None or now_ns - last <= self.timeout_ns:
            return False
        if self.stall_ns is None or self.stall_ns <= last:
            self.stall_ns, self.stall_gap_ns = now_ns, now_ns - last
            self.stalls += 1
        return True

    def accept(self, seq: int, send_ns: int, wave: float, integral: float, now_ns: int, b: float = 10.0,
               energy: float = 0.0) -> bool:
        """Offer a decoded packet; returns False (ignored) if not newer than the held one. ``now_ns``: its
        arrival time, or better the time it would have arrived without queueing (``Link.arrival_ns``);
        ``b`` (N s/m) and ``energy`` (J): the packet's wave impedance and running wave energy."""
        if seq <= self.seq:
            return False
        self.seq, self.send_ns, self.wave, self.integral = seq, send_ns, wave, integral
        self.b, self.energy = b, energy
        self.last_rx_ns = now_ns
        return True

    def reset_peer(self) -> None:
        """The peer restarted (new session or sequence space): forget the held packet."""
        self.seq = -1
        self.wave = 0.0
        self.integral = 0.0
        self._resync = True

    def step(self, now_ns: int, sigma: float, pc: bool = False) -> RxSample:
        """This tick's wave: eq. (5) with ``sigma``, then the passivity observer (and controller when
        ``pc``: the used wave is clipped so this direction never uses more energy than was sent)."""
        event = None
        stall = self.check_stall(now_ns)
        self.last_step_ns = now_ns
        age = -1 if self.last_rx_ns is None else now_ns - self.last_rx_ns
        alive = self.last_rx_ns is not None and age <= self.timeout_ns and not stall
        if not alive:
            if not self.safe:
                event = "safe"
            self.safe = True
            self._resync = True
            return RxSample(self.wave, 0.0, self.integral, self.used, 0.0, self.seq, self.send_ns, True, event,
                            b=self.b, balance=self.energy - self.energy_used, age_ns=age, stall=stall)
        if self.safe:
            event = "resume" if self.seq >= 0 else None
            self.safe = False
        if self._resync:
            # start the balance from here: Delta = 0 on the first tick after (re)connection
            self.used = self.integral - self.wave * self.dt
            # and the energy account: what was sent before the outage is not credit to spend now
            self.energy_used = self.energy - 0.5 * self.wave * self.wave * self.dt
            self._resync = False
        used, self.used, delta = balance_step(self.wave, self.integral, self.used, sigma, self.dt)
        out, self.energy_used, balance = passivity_step(used, self.energy, self.energy_used, self.dt, pc)
        if pc:
            self.used += (out - used) * self.dt  # the integral account follows what was really applied
        return RxSample(self.wave, float(out), self.integral, float(self.used), float(delta), self.seq,
                        self.send_ns, False, event, b=self.b, balance=float(balance), age_ns=age)
