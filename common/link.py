"""The sans-I/O link: packet sequencing, echo bookkeeping, in-band RTT and counters for one side.

It owns no socket and reads no clock: every call takes ``now_ns`` (the caller's monotonic clock), so
tests drive it with literal timestamps and the daemons with ``time.monotonic_ns()``.

- ``encode`` assigns the next seq and echoes the newest accepted peer packet (its seq and send stamp,
  and how long it dwelt here), so the peer can measure the RTT in-band.
- ``receive`` returns a packet only if it is valid and newer than everything accepted so far: the wave
  channel holds the newest sample (older in-window packets arriving late are counted as ``stale``).
- In-band RTT (sample per accepted packet that carries an echo of one of ours):
  ``rtt = now - echo_send_ns - echo_dwell_ns`` -- the two stamps are on our clock, the dwell on the peer's
  clock but a difference, so no clock synchronisation is needed.
"""

from __future__ import annotations

from collections import deque

from common.packet import FLAG_ECHO, FLAG_S2M, Codec, Counters, Packet, ReplayWindow, classify

ROLES = ("master", "slave")


class Link:
    """One side of the master<->slave packet link. ``role`` is ``"master"`` or ``"slave"``.

    ``key=None`` needs ``insecure=True``. ``window`` is the replay window in packets. ``rtt_keep`` bounds
    ``rtt_samples`` (a deque of ``(now_ns, rtt_ns)``).
    """

    def __init__(self, session_id: int, key: bytes | None, role: str, *, insecure: bool = False,
                 window: int = 1024, rtt_keep: int = 4096, first_seq: int = 0):
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, not {role!r}")
        self.role = role
        self._tx_flag = FLAG_S2M if role == "slave" else 0
        # The codec checks that what we receive came from the other role (no reflected packets).
        self._codec = Codec(session_id, key, insecure=insecure, window=window, s2m=(role == "master"))
        self.session_id = self._codec.session
        self.counters: Counters = self._codec.counters
        self.next_seq = first_seq
        self.last_tx_ns: int | None = None
        self.last_rx_ns: int | None = None  # arrival time of the newest accepted packet (watchdog input)
        self.peer: Packet | None = None  # newest accepted packet
        self.rtt_samples: deque[tuple[int, int]] = deque(maxlen=rtt_keep)
        self.last_rtt_ns: int | None = None
        self._newest_seq = -1

    # -- sending ---------------------------------------------------------------------------------------
    def encode(self, now_ns: int, wave: float, integral: float, sigma: float, flags: int = 0,
               seq: int | None = None, *, b: float = 10.0, energy: float = 0.0) -> bytes:
        """The next datagram to send. ``seq`` defaults to the next number (the slave may pass its tick).
        ``b``: the wave impedance ``wave`` was encoded with (N s/m); ``energy``: running wave energy sent (J).

        ``flags`` are the caller's (``FLAG_SAFE``, ``FLAG_BYE``); the link adds ``FLAG_ECHO``/``FLAG_S2M``.
        """
        if seq is None:
            seq = self.next_seq
        elif seq < self.next_seq:
            raise ValueError(f"seq {seq} < next seq {self.next_seq}: seqs must increase")
        self.next_seq = seq + 1
        flags |= self._tx_flag
        peer = self.peer
        if peer is not None:
            flags |= FLAG_ECHO
            echo = (peer.seq, peer.send_ns, max(0, now_ns - self.last_rx_ns))
        else:
            echo = (0, 0, 0)
        pkt = Packet(self.session_id, seq, now_ns, wave, integral, sigma, flags, *echo, b, energy)
        self.last_tx_ns = now_ns
        return self._codec.encode(pkt)

    # -- receiving -------------------------------------------------------------------------------------
    def receive(self, datagram: object, now_ns: int) -> Packet | None:
        """The packet if it is valid and the newest so far, else None (reason counted). Never raises."""
        res = classify(datagram, self._codec.key, self.session_id, self._codec.window, self._codec.s2m)
        if isinstance(res, str):
            self.counters.inc(res)
            return None
        if res.seq < self._newest_seq:
            self.counters.inc("stale")
            return None
        self.counters.inc("ok")
        self._newest_seq = res.seq
        self.peer = res
        self.last_rx_ns = now_ns
        if res.flags & FLAG_ECHO and res.echo_seq < self.next_seq and res.echo_send_ns <= now_ns:
            rtt = now_ns - res.echo_send_ns - res.echo_dwell_ns
            if rtt >= 0:
                self.last_rtt_ns = rtt
                self.rtt_samples.append((now_ns, rtt))
        return res

    def reset_peer(self) -> None:
        """Forget the peer's sequence state (call when the peer restarted: liveliness DELETE then PUT,
        or after it said BYE), so its fresh seqs from 0 are not refused as too old."""
        self._codec.window = ReplayWindow(self._codec.window.size)
        self._newest_seq = -1
        self.peer = None

    def silence_ns(self, now_ns: int) -> int | None:
        """How long since the last accepted packet (None: never received one)."""
        return None if self.last_rx_ns is None else now_ns - self.last_rx_ns
