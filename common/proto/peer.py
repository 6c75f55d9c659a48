"""What the master and slave cores share: one side of the link with its receiver and watchdog.

Sans-I/O like the cores: :meth:`PeerPort.receive` takes ``(datagram, now_ns)``, authenticates it
through the link (which owns sequence numbers, the newest packet and when it arrived), and handles the
peer's BYE (straight to the safe state, no waiting for the watchdog). :meth:`PeerPort.step` runs this
tick's eq. (5) receiver on the packet the link holds, dated by when it would have arrived without
queueing (``Link.peer_arrival_ns``), so the watchdog times the packet's age. :meth:`PeerPort.send`
encodes this tick's outgoing wave and keeps its running integral and energy.

A new peer incarnation (a proven new epoch, ``Link.peer_changed``) resynchronises the receiver. A stall
of our own loop longer than the timeout (``WaveReceiver.check_stall``) makes the link take only packets
that answer one we sent after the stall. The link's events (:mod:`common.proto.events`) and ``Stall``
come out of :meth:`PeerPort.take_events` with the core's own.

The cores compose a ``PeerPort`` (``core.port``); they do not inherit from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common.proto.events import DeviceLost, Event, PeerBye, Stall
from common.proto.link import Link
from common.science.plant import PlantParams
from common.science.receiver import RxSample, WaveReceiver
from common.wire.packet import FLAG_BYE, FLAG_SAFE, MAX_DOF, Packet


@dataclass(frozen=True)
class PortParams:
    """What both cores' ``[control]`` sections share (master.core.MasterParams and slave.core.SlaveParams add
    their own).

    Parameters
    ----------
    rate_hz : float
        Loop rate (Hz).
    b : float
        Wave impedance the plant coefficients start from (N s/m; the packets then carry the b in force).
    timeout_ms : float
        The watchdog (ms).
    pc : bool
        The passivity controller on the incoming wave (common.science.passivity).
    plant : PlantParams
        Both sides' plant parameters (the built-in simulated devices').
    dof : int
        Number of axes of the wave channel and the device (both daemons the same; packets of another dof
        are refused).
    """

    rate_hz: float = field(default=1000.0, metadata={"min": 1.0, "max": 100_000.0})
    b: float = 10.0
    timeout_ms: float = field(default=100.0, metadata={"min": 1})
    pc: bool = False
    plant: PlantParams = field(default_factory=PlantParams)
    dof: int = field(default=1, metadata={"min": 1, "max": MAX_DOF})

    def __post_init__(self) -> None:
        # b = 0 ran (every wave then 0/0); rate_hz = 0 died in a ZeroDivisionError
        if not self.b > 0:
            raise ValueError(f"b must be > 0 N s/m, got {self.b}")
        if not 1 <= self.dof <= MAX_DOF:
            raise ValueError(f"dof must be in 1..{MAX_DOF}, got {self.dof}")


@dataclass
class TickOut:
    """One tick's output.

    Attributes
    ----------
    datagram : bytes
        The packet to send.
    state : tuple
        The state log row (a ``common.io.logschema`` row type).
    events : list of Event
        The typed events of this tick.
    rows : tuple of (str, tuple)
        Any other ``(topic, row)`` to log (the master's ``/master/delay`` when the forecast was refreshed).
    """

    datagram: bytes
    state: tuple
    events: list[Event]
    rows: tuple[tuple[str, tuple], ...] = ()


class PeerPort:
    """One side of the link plus its receiver.

    Parameters
    ----------
    rate_hz : float
        Control loop rate (Hz).
    timeout_ms : float
        Watchdog timeout (ms); also the link's packet-age gate unless it has one, and its one-peer hold.
    link : Link
        The authenticated link (owns sequence numbers and the newest packet; its ``dof`` is the port's).
    """

    def __init__(self, rate_hz: float, timeout_ms: float, link: Link):
        self.dt = 1.0 / rate_hz
        self.link = link
        self.dof = link.dof
        self.rx = WaveReceiver(self.dt, int(timeout_ms * 1e6), link.dof)
        # nothing older than the watchdog timeout reaches the plant; one peer: live = heard within it
        if link.max_age_ns is None:
            link.max_age_ns = self.rx.timeout_ns
        link.hold_ns = self.rx.timeout_ns
        self.int_out = self.rx.used  # running integral of the wave we send (sqrt(W) s; zero, per axis)
        self.energy_out = self.rx.used  # running wave energy we send, 1/2 integral w^2 dt (J; in every packet)
        self.b_out = 10.0  # the wave impedance of our last packet (N s/m)
        self._events: list[Event] = []
        self._stalls_seen = 0

    @property
    def timeout_ns(self) -> int:
        return self.rx.timeout_ns

    @property
    def safe(self) -> bool:
        """True while the watchdog holds the safe state (and before the first packet)."""
        return self.rx.safe

    def _sync_stall(self, now_ns: int) -> None:
        self.rx.check_stall(now_ns)
        if self.rx.stalls != self._stalls_seen:
            self._stalls_seen = self.rx.stalls
            self.link.resync_after(self.rx.stall_ns)
            self._events.append(Stall(self.rx.stall_gap_ns / 1e6, self.rx.timeout_ns / 1e6))

    def receive(self, datagram: bytes, now_ns: int) -> Packet | None:
        """A datagram from the network.

        Parameters
        ----------
        datagram : bytes
            What arrived.
        now_ns : int
            Arrival time (ns, our monotonic clock).

        Returns
        -------
        Packet or None
            The packet if it was valid, fresh and newer than the one held (and not a BYE), else None.
        """
        self._sync_stall(now_ns)
        pkt = self.link.receive(datagram, now_ns)
        if self.link.peer_changed:  # a new peer incarnation proved itself: its own sequence space
            self.link.peer_changed = False
            self.rx.resync()
        if pkt is None:
            return None
        if pkt.flags & FLAG_BYE:
            self._events.append(PeerBye(pkt.seq))
            self.peer_restarted()
            return None
        return pkt

    def peer_restarted(self) -> None:
        """The peer said BYE: its incarnation is over (its epoch is retired; a restarted peer proves its
        new one through the epoch echo). Liveliness does not call this: it is a hint only."""
        self.link.retire_peer()
        self.rx.resync()

    def step(self, now_ns: int, sigma: float, pc: bool = False) -> RxSample:
        """This tick's incoming wave: eq. (5) on the packet the link holds.

        Parameters
        ----------
        now_ns : int
            Tick time (ns, our monotonic clock).
        sigma : float
            Energy-balance gain (1/s).
        pc : bool
            Passivity controller on.

        Returns
        -------
        RxSample
        """
        return self.rx.step(now_ns, self.link.peer, self.link.peer_arrival_ns, sigma, pc)

    def send(self, now_ns: int, wave: float, sigma: float, safe: bool, b: float) -> tuple[int, bytes]:
        """Account this tick's outgoing wave in the running integral and energy and encode it.

        Parameters
        ----------
        now_ns : int
            Send time (ns, our monotonic clock).
        wave : float or ndarray
            The wave (sqrt(W)), per axis.
        sigma : float
            Energy-balance gain in force (1/s).
        safe : bool
            Set ``FLAG_SAFE``.
        b : float or ndarray
            The wave impedance ``wave`` was encoded with (N s/m), scalar or per axis.

        Returns
        -------
        seq : int
            Its sequence number.
        datagram : bytes
        """
        # not in place: with several axes these are arrays, and the rows already logged hold the old ones
        self.int_out = self.int_out + wave * self.dt
        self.energy_out = self.energy_out + 0.5 * wave * wave * self.dt
        self.b_out = b
        seq = self.link.next_seq
        return seq, self.link.encode(now_ns, wave, self.int_out, sigma, FLAG_SAFE if safe else 0, b=b,
                                     energy=self.energy_out)

    def take_events(self) -> list[Event]:
        """The events since the last call: the port's own (``PeerBye``, ``Stall``), then the link's.

        Returns
        -------
        list of Event
        """
        if self.rx.last_step_ns is not None:  # a stall seen only by the last step: report it, resync
            self._sync_stall(self.rx.last_step_ns)
        events, self._events = self._events + self.link.take_events(), []
        return events

    def bye(self, now_ns: int) -> bytes:
        """The last packet: tells the peer to go safe now rather than after its watchdog.

        Parameters
        ----------
        now_ns : int
            Send time (ns, our monotonic clock).

        Returns
        -------
        bytes
        """
        return self.link.encode(now_ns, 0.0, self.int_out, 0.0, FLAG_BYE | FLAG_SAFE, b=self.b_out,
                                energy=self.energy_out)


class PortCore:
    """What a master or slave core does the same way around its composed :class:`PeerPort` (``self.port``)
    and its device (``self.dev``): hand datagrams and the BYE to the port, watch the device's stream and
    tell the device the safe state when it changes.

    A subclass sets ``port``, ``dev`` and ``ROLE`` (``"master"`` or ``"slave"``) and calls
    :meth:`_init_device_watch` in its ``__init__``.
    """

    ROLE = ""
    port: PeerPort

    def _init_device_watch(self) -> None:
        self.device_ok = True  # the device streams (a sample within the timeout)
        self._safe_out = True  # the safe state the device was last told (it starts safe)

    def receive(self, datagram: bytes, now_ns: int) -> Packet | None:
        """A datagram from the peer (:meth:`PeerPort.receive`).

        Parameters
        ----------
        datagram : bytes
            The peer's bytes as received.
        now_ns : int
            Arrival time (ns, monotonic clock).

        Returns
        -------
        Packet or None
            The peer's packet when the link accepted it.
        """
        return self.port.receive(datagram, now_ns)

    def bye(self, now_ns: int) -> bytes:
        """The last packet, sent on shutdown: the peer goes safe at once instead of after its watchdog.

        Parameters
        ----------
        now_ns : int
            Send time (ns, monotonic clock).

        Returns
        -------
        bytes
            A BYE packet (:meth:`PeerPort.bye`).
        """
        return self.port.bye(now_ns)

    def _watch_device(self, st, now_ns: int, events: list) -> bool:
        """Whether the device's newest sample ``st`` (a ``DeviceState`` or None) is within the watchdog
        timeout; a change is reported as a ``DeviceLost`` event (the plant interface's own watchdog)."""
        ok = st is not None and now_ns - st.t_ns <= self.port.timeout_ns
        if ok != self.device_ok:
            self.device_ok = ok
            events.append(DeviceLost(self.ROLE, not ok, None if st is None else (now_ns - st.t_ns) / 1e6))
        return ok

    def _tell_safe(self, now_ns: int, safe: bool) -> None:
        """Tell the device the safe state when it changes (a simulated operator starts at the first live
        tick; a real device brakes or holds)."""
        if safe != self._safe_out:
            self._safe_out = safe
            self.dev.set_safe(now_ns, safe)
