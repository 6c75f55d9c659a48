"""The receive side of one wave port, shared by the master (v) and the slave (u) daemons.

Pure state machine: feed it the accepted packets (newest-by-sequence filtering and authentication
happen in the link layer before), then call :meth:`WaveReceiver.step` once per control tick with the
time and sigma. It holds the newest packet, applies eq. (5) (common.integral.balance_step), and runs
the watchdog: no valid packet for ``timeout_ns`` -> safe state (the incoming wave is treated as zero,
Delta frozen). When packets return it resynchronises the used integral to the received one (Delta
restarts at 0), so the feedback does not dump the integral lost during the outage into the port as
an energy spike.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.integral import balance_step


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


class WaveReceiver:
    def __init__(self, dt: float, timeout_ns: int):
        self.dt = dt
        self.timeout_ns = timeout_ns
        self.seq = -1
        self.send_ns = 0
        self.wave = 0.0
        self.integral = 0.0
        self.used = 0.0
        self.last_rx_ns: int | None = None
        self.safe = True  # until the first packet
        self._resync = True

    def accept(self, seq: int, send_ns: int, wave: float, integral: float, now_ns: int) -> bool:
        """Offer a decoded packet; returns False (ignored) if not newer than the held one."""
        if seq <= self.seq:
            return False
        self.seq, self.send_ns, self.wave, self.integral = seq, send_ns, wave, integral
        self.last_rx_ns = now_ns
        return True

    def reset_peer(self) -> None:
        """The peer restarted (new session or sequence space): forget the held packet."""
        self.seq = -1
        self.wave = 0.0
        self.integral = 0.0
        self._resync = True

    def step(self, now_ns: int, sigma: float) -> RxSample:
        event = None
        alive = self.last_rx_ns is not None and now_ns - self.last_rx_ns <= self.timeout_ns
        if not alive:
            if not self.safe:
                event = "safe"
            self.safe = True
            self._resync = True
            return RxSample(self.wave, 0.0, self.integral, self.used, 0.0, self.seq, self.send_ns, True, event)
        if self.safe:
            event = "resume" if self.seq >= 0 else None
            self.safe = False
        if self._resync:
            # start the balance from here: Delta = 0 on the first tick after (re)connection
            self.used = self.integral - self.wave * self.dt
            self._resync = False
        used, self.used, delta = balance_step(self.wave, self.integral, self.used, sigma, self.dt)
        return RxSample(self.wave, float(used), self.integral, float(self.used), float(delta), self.seq,
                        self.send_ns, False, event)
