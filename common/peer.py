"""What the master and slave cores share: one side of the link with its receiver and watchdog.

Sans-I/O like the cores: :meth:`PeerPort.receive` takes ``(datagram, now_ns)``, authenticates it
through the link, handles the peer's BYE (straight to the safe state, no waiting for the watchdog)
and offers the packet to the :class:`~common.receiver.WaveReceiver`.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.link import Link
from common.packet import FLAG_BYE, FLAG_SAFE, Packet
from common.receiver import WaveReceiver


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
        self.int_out = 0.0  # running integral of the wave we send
        self.energy_out = 0.0  # running wave energy we send, 1/2 integral w^2 dt (J; in every packet)
        self.b_out = 10.0  # the wave impedance of our last packet (N s/m; set by the core)
        self._events: list[tuple[str, dict]] = []

    def receive(self, datagram: bytes, now_ns: int) -> Packet | None:
        """The packet if it was valid and newer than the one held (and not a BYE), else None."""
        pkt = self.link.receive(datagram, now_ns)
        if pkt is None:
            return None
        if pkt.flags & FLAG_BYE:
            self._events.append(("peer_bye", {"seq": pkt.seq}))
            self.rx.last_rx_ns = None
            self.peer_restarted()
            return None
        return pkt if self.rx.accept(pkt.seq, pkt.send_ns, pkt.wave, pkt.integral, now_ns, pkt.b,
                                     pkt.energy) else None

    def peer_restarted(self) -> None:
        """The peer vanished and came back (liveliness) or said BYE: accept its fresh sequence space."""
        self.link.reset_peer()
        self.rx.reset_peer()

    def take_events(self) -> list[tuple[str, dict]]:
        events, self._events = self._events, []
        return events

    def bye(self, now_ns: int) -> bytes:
        """The last packet: tells the peer to go safe now rather than after its watchdog."""
        return self.link.encode(now_ns, 0.0, self.int_out, 0.0, FLAG_BYE | FLAG_SAFE, b=self.b_out,
                                energy=self.energy_out)
