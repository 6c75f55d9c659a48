"""What the master and slave cores share: one side of the link with its receiver and watchdog.

Sans-I/O like the cores: :meth:`PeerPort.receive` takes ``(datagram, now_ns)``, authenticates it
through the link, handles the peer's BYE (straight to the safe state, no waiting for the watchdog)
and offers the packet to the :class:`~common.science.receiver.WaveReceiver`, dated by when it would have
arrived without queueing (``Link.arrival_ns``), so the watchdog times the packet's age.

A new peer incarnation (a proven new epoch, ``Link.peer_changed``) resets the receiver. A stall of our
own loop longer than the timeout (``WaveReceiver.check_stall``) makes the link take only packets that
answer one we sent after the stall. The link's events (``peer_epoch``, ``second_peer``, ``auth_fail``,
...) and ``stall`` come out of :meth:`PeerPort.take_events` with the core's own.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.proto.link import Link
from common.science.receiver import WaveReceiver
from common.wire.packet import FLAG_BYE, FLAG_SAFE, Packet


@dataclass
class TickOut:
    """One tick's output: the datagram to send, the state log row, the events to log."""

    datagram: bytes
    state: tuple
    events: list[tuple[str, dict]]


class PeerPort:
    def __init__(self, rate_hz: float, timeout_ms: float, link: Link):
        self.dt = 1.0 / rate_hz
        self.link = link
        self.rx = WaveReceiver(self.dt, int(timeout_ms * 1e6))
        # nothing older than the watchdog timeout reaches the plant; one peer: live = heard within it
        if link.max_age_ns is None:
            link.max_age_ns = self.rx.timeout_ns
        link.hold_ns = self.rx.timeout_ns
        self.int_out = 0.0  # running integral of the wave we send
        self.energy_out = 0.0  # running wave energy we send, 1/2 integral w^2 dt (J; in every packet)
        self.b_out = 10.0  # the wave impedance of our last packet (N s/m; set by the core)
        self._events: list[tuple[str, dict]] = []
        self._stalls_seen = 0

    def _sync_stall(self, now_ns: int) -> None:
        self.rx.check_stall(now_ns)
        if self.rx.stalls != self._stalls_seen:
            self._stalls_seen = self.rx.stalls
            self.link.resync_after(self.rx.stall_ns)
            self._events.append(("stall", {"gap_ms": self.rx.stall_gap_ns / 1e6,
                                           "timeout_ms": self.rx.timeout_ns / 1e6}))

    def receive(self, datagram: bytes, now_ns: int) -> Packet | None:
        """The packet if it was valid, fresh and newer than the one held (and not a BYE), else None."""
        self._sync_stall(now_ns)
        pkt = self.link.receive(datagram, now_ns)
        if self.link.peer_changed:  # a new peer incarnation proved itself: its own sequence space
            self.link.peer_changed = False
            self.rx.reset_peer()
        if pkt is None:
            return None
        if pkt.flags & FLAG_BYE:
            self._events.append(("peer_bye", {"seq": pkt.seq}))
            self.rx.last_rx_ns = None
            self.peer_restarted()
            return None
        arrival = self.link.arrival_ns(pkt, now_ns)
        return pkt if self.rx.accept(pkt.seq, pkt.send_ns, pkt.wave, pkt.integral, arrival, pkt.b,
                                     pkt.energy) else None

    def peer_restarted(self) -> None:
        """The peer said BYE: its incarnation is over (its epoch is retired; a restarted peer proves its
        new one through the epoch echo). Liveliness does not call this: it is a hint only."""
        self.link.retire_peer()
        self.rx.reset_peer()

    def take_events(self) -> list[tuple[str, dict]]:
        if self.rx.last_step_ns is not None:  # a stall seen only by the last step: report it, resync
            self._sync_stall(self.rx.last_step_ns)
        events, self._events = self._events + self.link.take_events(), []
        return events

    def bye(self, now_ns: int) -> bytes:
        """The last packet: tells the peer to go safe now rather than after its watchdog."""
        return self.link.encode(now_ns, 0.0, self.int_out, 0.0, FLAG_BYE | FLAG_SAFE, b=self.b_out,
                                energy=self.energy_out)
