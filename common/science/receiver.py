"""The receive side of one wave port, shared by the master (v) and the slave (u) daemons.

Pure state machine that keeps only its own wave state: the integral and energy it has *used*, whether it
is safe, and its own tick times. The packet it works on is not stored here: the link
(:class:`common.proto.link.Link`) owns the newest accepted packet and when it arrived, and the owner
(:class:`common.proto.peer.PeerPort`) hands both to :meth:`WaveReceiver.step` once per control tick with
the time and sigma. ``step`` applies eq. (5) (common.science.integral.balance_step) and runs the watchdog:
the held packet older than ``timeout_ns`` -> safe state (the incoming wave is treated as zero, Delta
frozen). When packets return it resynchronises the used integral to the received one (Delta restarts at
0), so the feedback does not dump the integral lost during the outage into the port as an energy spike.

The watchdog times the packet's *age*, not its arrival: the arrival passed in is the time the packet
would have arrived over the path's fastest recent round trip (``Link.arrival_ns``: the sender's stamp
mapped to our clock by the echoed-stamp offset estimate), so a packet that sat in a queue counts as old
from the start. Self-stall rule: if our own ticks are more than ``timeout_ns`` apart (the process was
stopped, the host stalled), the tick after the gap is safe whatever is held, and the integrals
resynchronise; the owner then tells the link to take only packets sent after the peer heard us again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from common.science.integral import balance_step
from common.science.passivity import passivity_step


@dataclass
class RxSample:
    """What the port uses this tick.

    Attributes
    ----------
    wave_hat : float
        The held (raw) wave (sqrt(W)).
    wave_used : float
        After eq. (5) and the passivity controller, or 0 in the safe state (sqrt(W)).
    int_rx : float
        The integral carried by the held packet (sqrt(W) s).
    int_used : float
        The integral of what was used (sqrt(W) s).
    delta : float
        Delta of eq. (5) (sqrt(W) s).
    seq : int
        Sequence number of the held packet (-1: none yet).
    send_ns : int
        Its send stamp (ns, the peer's clock).
    safe : bool
        The watchdog's safe state.
    event : str or None
        This tick's transition, "safe" or "resume".
    b : float
        Wave impedance the held packet was encoded with (N s/m).
    balance : float
        Passivity observer of this direction: energy received - used (J).
    age_ns : int
        Age of the held packet at this tick beyond the path delay (ns; -1: none held).
    stall : bool
        This tick follows a gap in our own ticks longer than the timeout.
    """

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


def receive_step(wave, integral, used, energy_in, energy_used, sigma, dt, pc=False):
    """One tick of a receiving wave port, scalar (the live receiver) or elementwise on arrays (the batch
    simulator, both directions): eq. (5) with ``sigma`` (common.science.integral.balance_step), then the
    passivity observer, and the controller where ``pc`` (a bool or a per-configuration mask) clips the
    used wave so the direction never uses more energy than was sent; the used-integral account follows
    what was really applied.

    Parameters
    ----------
    wave, integral : float or ndarray
        The held packet's wave (sqrt(W)) and running integral (sqrt(W) s).
    used : float or ndarray
        The integral of the wave used so far (sqrt(W) s).
    energy_in, energy_used : float or ndarray
        The sender's running wave energy in the held packet and the energy used so far (J).
    sigma : float or ndarray
        Energy-balance gain (1/s).
    dt : float
        Control period (s).
    pc : bool or ndarray of bool
        Passivity controller on/off.

    Returns
    -------
    tuple
        ``(wave_used, used, delta, energy_used, balance)``: the wave applied (sqrt(W)), the updated
        integrals (sqrt(W) s), the mismatch Delta of eq. (5) (sqrt(W) s), the energy used and the
        observer's balance, energy received - used (J).
    """
    out, used, delta = balance_step(wave, integral, used, sigma, dt)
    out, used, energy_used, balance = apply_passivity(out, used, energy_in, energy_used, dt, pc)
    return out, used, delta, energy_used, balance


def apply_passivity(wave, used, energy_in, energy_used, dt, pc=False):
    """The passivity observer on the wave about to be applied, and the controller where ``pc``: the wave is
    clipped and the used-integral account follows what was really applied.

    Parameters
    ----------
    wave : float or ndarray
        The wave about to be applied, after eq. (5) (sqrt(W)).
    used : float or ndarray
        The used integral including this tick's wave (sqrt(W) s).
    energy_in : float or ndarray
        The sender's running wave energy in the held packet (J).
    energy_used : float or ndarray
        The energy used up to the previous tick (J).
    dt : float
        Tick period (s).
    pc : bool or ndarray of bool
        Passivity controller on/off.

    Returns
    -------
    tuple
        ``(wave_applied, used, energy_used, balance)`` (sqrt(W), sqrt(W) s, J, J).
    """
    if pc is False:
        out, energy_used, balance = passivity_step(wave, energy_in, energy_used, dt)
        return out, used, energy_used, balance
    out, energy_used, balance = passivity_step(wave, energy_in, energy_used, dt, pc)
    return out, used + (out - wave) * dt, energy_used, balance


class Held(Protocol):
    """What the receiver reads from the held packet (a :class:`common.wire.packet.Packet`)."""

    seq: int
    send_ns: int
    wave: float  # sqrt(W)
    integral: float  # sqrt(W) s
    b: float  # N s/m
    energy: float  # J


class WaveReceiver:
    """One direction's eq. (5) port with its watchdog.

    Parameters
    ----------
    dt : float
        Control period (s).
    timeout_ns : int
        Watchdog timeout (ns): a held packet older than this, or a gap in our own ticks longer than
        this, puts the port in the safe state.
    dof : int
        Number of axes: the wave state is floats for one, arrays ``(dof,)`` for more (eq. (5) and the
        observer run per axis).
    """

    def __init__(self, dt: float, timeout_ns: int, dof: int = 1):
        self.dt = dt
        self.timeout_ns = timeout_ns
        self.dof = dof
        self._zero = 0.0 if dof == 1 else np.zeros(dof)
        self.used = self._zero  # integral of the wave used (sqrt(W) s)
        self.energy_in = self._zero  # sender's running wave energy in the newest packet used (J)
        self.energy_used = self._zero  # what this port has used (J)
        self.safe = True  # until the first packet
        self._resync = True
        self.last_step_ns: int | None = None
        self.stall_ns: int | None = None  # tick time at which our newest own stall was detected
        self.stall_gap_ns = 0  # how long that gap was
        self.stalls = 0

    def check_stall(self, now_ns: int) -> bool:
        """Whether our own previous tick is more than the timeout ago (a stall of this process or host). The
        first call after the gap records it (``stall_ns``, ``stall_gap_ns``, ``stalls``).

        Parameters
        ----------
        now_ns : int
            This tick's time (ns, our monotonic clock).

        Returns
        -------
        bool
            True after such a gap.
        """
        last = self.last_step_ns
        if last is None or now_ns - last <= self.timeout_ns:
            return False
        if self.stall_ns is None or self.stall_ns <= last:
            self.stall_ns, self.stall_gap_ns = now_ns, now_ns - last
            self.stalls += 1
        return True

    def resync(self) -> None:
        """A new peer incarnation (its own sequence space and integrals): the next live tick starts the
        balance afresh, Delta = 0."""
        self._resync = True

    def step(self, now_ns: int, held: Held | None, arrival_ns: int | None, sigma: float,
             pc: bool = False) -> RxSample:
        """This tick's wave.

        Parameters
        ----------
        now_ns : int
            Tick time (ns, our monotonic clock).
        held : Held or None
            The newest accepted packet (None: none, or the peer said BYE).
        arrival_ns : int or None
            When ``held`` would have arrived without queueing (ns, our clock; ``Link.arrival_ns``).
        sigma : float
            Energy-balance gain of eq. (5) (1/s).
        pc : bool
            Passivity controller: clip the used wave so this direction never uses more energy than
            was sent.

        Returns
        -------
        RxSample
            The wave used (sqrt(W); 0 in the safe state), the integrals, Delta, the observer's balance
            (J) and the ``safe``/``resume`` transition of this tick, if any.
        """
        event = None
        stall = self.check_stall(now_ns)
        self.last_step_ns = now_ns
        if held is None:
            seq, send_ns, wave, integral, b = -1, 0, self._zero, self._zero, 10.0
        else:
            seq, send_ns, wave, integral, b = held.seq, held.send_ns, held.wave, held.integral, held.b
            self.energy_in = held.energy
        age = -1 if held is None or arrival_ns is None else now_ns - arrival_ns
        alive = age >= 0 and age <= self.timeout_ns and not stall
        if not alive:
            if not self.safe:
                event = "safe"
            self.safe = True
            self._resync = True
            return RxSample(wave, self._zero, integral, self.used, self._zero, seq, send_ns, True, event,
                            b=b, balance=self.energy_in - self.energy_used, age_ns=age, stall=stall)
        if self.safe:
            event = "resume"
            self.safe = False
        if self._resync:
            # start the balance from here: Delta = 0 on the first tick after (re)connection
            self.used = integral - wave * self.dt
            # and the energy account: what was sent before the outage is not credit to spend now
            self.energy_used = self.energy_in - 0.5 * wave * wave * self.dt
            self._resync = False
        out, self.used, delta, self.energy_used, balance = receive_step(
            wave, integral, self.used, self.energy_in, self.energy_used, sigma, self.dt, bool(pc))
        if self.dof == 1:  # no numpy scalars in the 1-DOF rows
            out, self.used, delta, balance = float(out), float(self.used), float(delta), float(balance)
        return RxSample(wave, out, integral, self.used, delta, seq, send_ns, False, event, b=b, balance=balance,
                        age_ns=age)
