"""The sans-I/O link: fresh sessions, packet sequencing, echo bookkeeping, in-band RTT, packet age and counters.

It owns no socket and reads no clock: every call takes ``now_ns`` (the caller's monotonic clock), so
tests drive it with literal timestamps and the daemons with ``time.monotonic_ns()``.

- ``encode`` assigns the next seq and echoes the newest accepted peer packet (its seq and send stamp,
  and how long it dwelt here), so the peer can measure the RTT in-band.
- ``receive`` returns a packet only if it is valid, **fresh** and newer than everything accepted so far:
  the wave channel holds the newest sample (older in-window packets arriving late are counted as ``stale``).
- In-band RTT (sample per accepted packet that carries an echo of one of ours):
  ``rtt = now - echo_send_ns - echo_dwell_ns`` -- the two stamps are on our clock, the dwell on the peer's
  clock but a difference, so no clock synchronisation is needed.

**Fresh sessions (epochs).** Each Link draws a random non-zero 64-bit ``epoch`` when it is made (once per
daemon start, ``os.urandom``). Every packet carries it, and ``echo_epoch``: the peer epoch this side has
accepted (or, before it has accepted one, the newest authentic peer epoch it has seen: its *candidate*).
Both are under the HMAC tag. With a key, a packet is *fresh* when its ``echo_epoch`` equals our epoch:
only a peer holding the key that has heard this incarnation of us can have made it, so nothing recorded
before we started can pass, whatever its sequence number. The peer's epoch is accepted (and its replay
window started) only on such a proof; the epoch it replaces is *retired* for good (a replayed stream of
a retired epoch is refused as ``old_epoch`` and never resets a window). The handshake costs about one
round trip: the newer side echoes its candidate, the older side sees its own epoch echoed and accepts.

One peer at a time: a proven *different* epoch while the current peer is still live (a packet accepted
less than ``hold_ns`` ago) is a second master or slave on the session; it is refused (``second_peer``),
reported, and retired: it is never accepted later (it must restart), so a recording of its packets
cannot take the session over when ours falls silent. A side whose packets are answered with another
incarnation's epoch reports it too (``foreign_session``). Liveliness plays no part here: peer presence
and death come from authenticated traffic only (the watchdog, a proven new epoch, a BYE).

Without a key (``insecure``) nothing can be proven (anyone can forge any field), so a new epoch is
accepted at once; retired epochs and the one-peer rule still apply.

**Packet age.** ``clock`` (a :class:`~common.proto.clocksync.ClockSync`) estimates the peer's clock from the
echoed stamps. ``arrival_ns(pkt, now)`` is when the packet would have arrived over the path's fastest
recent round trip: ``to_local(send_ns) + rtt_min / 2``, which is exact whatever the asymmetry of that
round trip. ``age = now - arrival`` is what a queue (ours, the network's, a stalled loop) added on top of
the path's delay; with ``max_age_ns`` set, a packet older than that is refused (``late``). After a stall
of our own loop (``resync_after(t)``), samples whose round trip spans the stall are kept out of the clock
estimate (the estimate from before the stall stays valid: the clocks ran on), and a packet is taken only
if it would have arrived at or after ``t`` over the fastest path, i.e. it was sent after we were back,
however little it queued (a packet queued 86 ms through the stall used to pass the age gate). With no
estimate to date it by, it must echo a packet we sent at or after ``t`` instead (the peer has heard us
since). That echo rule once applied always: when both sides had stalled while the link was down, each
waited for the other to echo a post-stall packet and neither ever resumed (netns SIGSTOP test, 1 run in 9).

Events (``take_events``): ``peer_epoch`` (a new peer incarnation accepted), ``second_peer``,
``foreign_session``, ``auth_fail`` (datagrams that fail framing or the tag: a wrong key or a foreign
publisher) and ``replay`` (old epoch, duplicate, too old), rate-limited to one per kind per
``event_every_ns`` with the counts since the last one.
"""

from __future__ import annotations

import os
from collections import OrderedDict, deque

from common.proto.clocksync import ClockSync
from common.proto.events import Event, PeerEpoch, Refused
from common.wire.packet import FLAG_ECHO, FLAG_S2M, MAX_DOF, ROLES, Codec, Counters, Packet, ReplayWindow, classify

SECOND = 1_000_000_000
FOREIGN_AFTER_NS = 2 * SECOND  # longer than any handshake (one RTT): then the peer is bound to another

# refusal reason -> event group it is reported under (others are only counted)
_EVENT_OF = {r: "auth_fail" for r in ("length", "magic", "version", "reserved", "bad_tag")}
_EVENT_OF.update({r: "replay" for r in ("old_epoch", "duplicate", "too_old")})
_EVENT_OF["second_peer"] = "second_peer"
_EVENT_OF["dof"] = "dof_mismatch"  # an authentic peer with another number of axes: a configuration error


def new_epoch() -> int:
    """A random non-zero u64 (``os.urandom``): this incarnation's epoch.

    Returns
    -------
    int
    """
    while True:
        e = int.from_bytes(os.urandom(8), "little")
        if e:
            return e


def epoch_hex(e: int | None) -> str | None:
    """An epoch as logged and shown.

    Parameters
    ----------
    e : int or None
        The epoch.

    Returns
    -------
    str or None
        16 hex digits (None for None).
    """
    return None if e is None else f"{e:016x}"


class Link:
    """One side of the master<->slave packet link (module docstring).

    Parameters
    ----------
    session_id : int
        Session id (u64; ``common.io.runconfig.session_id``).
    key : bytes or None
        HMAC key; None needs ``insecure=True``.
    role : str
        ``master`` or ``slave``.
    insecure : bool
        Allow ``key=None`` (loopback tests and demos).
    window : int
        Replay window (packets).
    rtt_keep : int
        Bound of ``rtt_samples``, a deque of ``(now_ns, rtt_ns)``.
    first_seq : int
        Our first sequence number.
    epoch : int, optional
        This incarnation's epoch (default: drawn at random; tests pass one).
    hold_ns : int
        A peer heard within this long is live: the one-peer rule (ns).
    max_age_ns : int, optional
        Refuse packets older than this beyond the path delay (ns; None: no age gate; ``PeerPort`` sets its
        watchdog timeout).
    prove : bool, optional
        Require the epoch echo (default: whenever there is a key).
    clock_window : int
        Samples of the clock estimate (:class:`~common.proto.clocksync.ClockSync`).
    retired_keep : int
        How many retired and refused epochs are remembered.
    event_every_ns : int
        Rate limit of the refusal events, per group (ns).
    dof : int
        Number of axes of the waves (1..MAX_DOF); a peer with another number is refused (``dof``) and
        reported (``dof_mismatch``).
    """

    def __init__(self, session_id: int, key: bytes | None, role: str, *, insecure: bool = False,
                 window: int = 1024, rtt_keep: int = 4096, first_seq: int = 0, epoch: int | None = None,
                 hold_ns: int = 100_000_000, max_age_ns: int | None = None, prove: bool | None = None,
                 clock_window: int = 64, retired_keep: int = 4096, event_every_ns: int = SECOND, dof: int = 1):
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, not {role!r}")
        if epoch is not None and not 0 < epoch < 1 << 64:
            raise ValueError("epoch must be a non-zero u64")
        if not 1 <= dof <= MAX_DOF:
            raise ValueError(f"dof must be in 1..{MAX_DOF}, not {dof}")
        self.role = role
        self.dof = dof
        self._tx_flag = FLAG_S2M if role == "slave" else 0
        # The codec checks that what we receive came from the other role (no reflected packets).
        self._codec = Codec(session_id, key, insecure=insecure, window=window, s2m=(role == "master"))
        self.session_id = self._codec.session
        self.counters: Counters = self._codec.counters
        self.next_seq = first_seq
        self.last_tx_ns: int | None = None
        # The one owner of the newest packet: the receiver and the cores read it from here.
        self.last_rx_ns: int | None = None  # arrival time of the newest accepted packet
        self.peer: Packet | None = None  # newest accepted packet (None: none yet, or the peer said BYE)
        self.peer_arrival_ns: int | None = None  # when it would have arrived without queueing (arrival_ns)
        self.rtt_samples: deque[tuple[int, int]] = deque(maxlen=rtt_keep)
        self.last_rtt_ns: int | None = None
        # fresh sessions
        self.epoch = new_epoch() if epoch is None else epoch
        self.prove = (key is not None) if prove is None else prove
        self.peer_epoch: int | None = None  # accepted peer incarnation
        self.candidate_epoch = 0  # newest authentic peer epoch seen while none is accepted (echoed)
        self._candidate_since: int | None = None
        self._retired: OrderedDict[int, None] = OrderedDict()  # our earlier peers' epochs
        self._second: OrderedDict[int, None] = OrderedDict()  # epochs refused as a second peer
        self._retired_keep = retired_keep
        self.hold_ns = hold_ns
        self.peer_changed = False  # set when a new peer epoch was accepted; the owner clears it
        self.epoch_changes = 0
        # packet age
        self.clock = ClockSync(clock_window)
        self.max_age_ns = max_age_ns
        self.echo_floor_ns = 0  # after a stall of ours: accept only echoes of packets sent at/after this
        self.last_age_ns: int | None = None  # age of the newest accepted packet (None: no clock estimate)
        # events
        self.event_every_ns = event_every_ns
        self._events: list[Event] = []
        self._pending: dict[str, dict[str, int]] = {}
        self._last_emit: dict[str, int] = {}
        self._now: int | None = None

    # -- sending ---------------------------------------------------------------------------------------
    def encode(self, now_ns: int, wave: float, integral: float, sigma: float, flags: int = 0,
               seq: int | None = None, *, b: float = 10.0, energy: float = 0.0) -> bytes:
        """The next datagram to send.

        Parameters
        ----------
        now_ns : int
            Send time (ns, our monotonic clock).
        wave : float or ndarray
            The wave (sqrt(W)); one per axis when ``dof > 1``.
        integral : float or ndarray
            Its running integral (sqrt(W) s), per axis.
        sigma : float
            Energy-balance gain in force (1/s).
        flags : int
            The caller's flags (``FLAG_SAFE``, ``FLAG_BYE``); the link adds ``FLAG_ECHO``/``FLAG_S2M``.
        seq : int, optional
            Sequence number (default the next; the slave may pass its tick); never below the next.
        b : float or ndarray
            The wave impedance ``wave`` was encoded with (N s/m), scalar or per axis.
        energy : float or ndarray
            Running wave energy sent (J), per axis.

        Returns
        -------
        bytes
            The datagram, echoing the newest accepted peer packet.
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
        echo_epoch = self.peer_epoch if self.peer_epoch is not None else self.candidate_epoch
        pkt = Packet(self.session_id, seq, now_ns, wave, integral, sigma, flags, *echo, b, energy,
                     self.epoch, echo_epoch, self.dof)
        self.last_tx_ns = now_ns
        self._now = now_ns
        return self._codec.encode(pkt)

    # -- receiving -------------------------------------------------------------------------------------
    def _refuse(self, reason: str, now_ns: int) -> None:
        self.counters.inc(reason)
        group = _EVENT_OF.get(reason)
        if group is not None:
            self._note(group, reason, now_ns, **({"ours": self.dof} if reason == "dof" else {}))

    def receive(self, datagram: object, now_ns: int) -> Packet | None:
        """The packet if it is valid, fresh and the newest so far, else None (reason counted). Never raises.

        Parameters
        ----------
        datagram : object
            What arrived.
        now_ns : int
            Arrival time (ns, our monotonic clock).

        Returns
        -------
        Packet or None
        """
        self._now = now_ns
        res = classify(datagram, self._codec.key, self.session_id, None, self._codec.s2m, self.dof)
        if isinstance(res, str):
            self._refuse(res, now_ns)
            return None
        e = res.epoch
        if e == 0:
            self._refuse("epoch", now_ns)  # no epoch: not made by this protocol (or forged without one)
            return None
        if e in self._retired:
            self._refuse("old_epoch", now_ns)
            return None
        if e in self._second:
            self._refuse("second_peer", now_ns)  # refused once as a second peer: for good
            return None
        if e != self.peer_epoch:
            proven = res.echo_epoch == self.epoch or not self.prove
            if not proven:
                self._unproven(res, now_ns)
                return None
            if self.peer_epoch is not None and self.last_rx_ns is not None \
                    and now_ns - self.last_rx_ns <= self.hold_ns:
                # another incarnation while ours is live: refused, and for good (retired): else a recording
                # of its packets, which echo our epoch, could take the session over whenever ours falls silent
                self._retire(e, self._second)
                self._refuse("second_peer", now_ns)
                return None
            self._switch(e, now_ns)
        elif self.prove and res.echo_epoch != self.epoch:
            self._refuse("unproven", now_ns)  # our peer's epoch, but not an answer to this incarnation
            return None
        window = self._codec.window
        why = window.check(res.seq)
        if why is not None:
            self._refuse(why, now_ns)
            return None
        window.mark(res.seq)
        if self.peer is not None and res.seq < self.peer.seq:
            self.counters.inc("stale")
            return None
        has_echo = bool(res.flags & FLAG_ECHO) and res.echo_seq < self.next_seq and res.echo_send_ns <= now_ns
        if has_echo and res.echo_send_ns >= self.echo_floor_ns:
            self.clock.update(res.echo_send_ns, res.send_ns, res.echo_dwell_ns, now_ns)
        arrival = self.arrival_ns(res, now_ns)
        if self.echo_floor_ns:  # our loop stalled: resync to what the peer sent after we were back
            if self.clock.valid:
                fresh = arrival >= self.echo_floor_ns  # would have arrived after we resumed: sent after
            else:  # nothing to date it by: only an answer to one of our post-stall packets will do
                fresh = has_echo and res.echo_send_ns >= self.echo_floor_ns
            if not fresh:
                self.counters.inc("late")
                return None
        age = now_ns - arrival if self.clock.valid else None
        if age is not None and self.max_age_ns is not None and age > self.max_age_ns:
            self.counters.inc("late")
            return None
        self.counters.inc("ok")
        self.last_age_ns = age
        self.peer = res
        self.peer_arrival_ns = arrival
        self.last_rx_ns = now_ns
        if has_echo:
            rtt = now_ns - res.echo_send_ns - res.echo_dwell_ns
            if rtt >= 0:
                self.last_rtt_ns = rtt
                self.rtt_samples.append((now_ns, rtt))
        return res

    def _unproven(self, res: Packet, now_ns: int) -> None:
        self.counters.inc("unproven")
        if self.peer_epoch is None or (self.last_rx_ns is not None and now_ns - self.last_rx_ns > self.hold_ns):
            if res.epoch != self.candidate_epoch:
                self.candidate_epoch = res.epoch
                self._candidate_since = now_ns
        # the peer answers another incarnation of our role, for longer than a handshake takes
        if res.echo_epoch not in (0, self.epoch) and res.epoch == self.candidate_epoch \
                and self._candidate_since is not None and now_ns - self._candidate_since >= FOREIGN_AFTER_NS:
            self._note("foreign_session", "unproven", now_ns, peer_epoch=epoch_hex(res.epoch),
                       echoes=epoch_hex(res.echo_epoch))

    def _switch(self, e: int, now_ns: int) -> None:
        old = self.peer_epoch
        if old is not None:
            self._retire(old)
        self.peer_epoch = e
        self.candidate_epoch = 0
        self._candidate_since = None
        self._codec.window = ReplayWindow(self._codec.window.size)
        self.peer = self.peer_arrival_ns = None
        self.clock.reset()  # a new incarnation may run on another clock (a rebooted host's starts near 0)
        self.peer_changed = True
        self.epoch_changes += 1
        self._events.append(PeerEpoch(epoch_hex(e), epoch_hex(old), epoch_hex(self.epoch)))

    def _retire(self, e: int, into: OrderedDict | None = None) -> None:
        into = self._retired if into is None else into
        into[e] = None
        while len(into) > self._retired_keep:
            into.popitem(last=False)

    def retire_peer(self) -> None:
        """The peer's incarnation is over (it said BYE): refuse its epoch from now on; a restarted peer
        proves its new one."""
        if self.peer_epoch is not None:
            self._retire(self.peer_epoch)
        self.peer_epoch = None
        self.peer = self.peer_arrival_ns = None
        self.last_rx_ns = None

    def resync_after(self, t_ns: int) -> None:
        """Our own loop stalled and resumed: accept only packets sent after we were back (module docstring).

        Parameters
        ----------
        t_ns : int
            When the loop resumed (ns, our monotonic clock).
        """
        self.echo_floor_ns = max(self.echo_floor_ns, t_ns)

    def arrival_ns(self, pkt: Packet, now_ns: int) -> int:
        """When a packet would have arrived over the path's fastest recent round trip.

        Parameters
        ----------
        pkt : Packet
            The packet.
        now_ns : int
            Its arrival time (ns, our monotonic clock).

        Returns
        -------
        int
            ``min(now, to_local(send_ns) + rtt_min/2)`` (ns, our clock); ``now_ns`` without a clock estimate.
            ``now_ns - arrival_ns`` is the packet's age beyond the path delay.
        """
        if not self.clock.valid:
            return now_ns
        return min(now_ns, self.clock.to_local(pkt.send_ns) + self.clock.rtt_ns // 2)

    # -- events ------------------------------------------------------------------------------------------
    def _note(self, group: str, reason: str, now_ns: int, **fields) -> None:
        counts = self._pending.setdefault(group, {})
        counts[reason] = counts.get(reason, 0) + 1
        if fields:
            counts.update({f"_{k}": v for k, v in fields.items()})
        last = self._last_emit.get(group)
        if last is None or now_ns - last >= self.event_every_ns:
            self._emit(group, now_ns)

    def _emit(self, group: str, now_ns: int) -> None:
        counts = self._pending.pop(group, None)
        if not counts:
            return
        last = self._last_emit.get(group)
        extra = {k[1:]: v for k, v in counts.items() if k.startswith("_")}
        counts = {k: v for k, v in counts.items() if not k.startswith("_")}
        self._events.append(Refused(group, counts, sum(counts.values()),
                                    None if last is None else (now_ns - last) / 1e6, extra))
        self._last_emit[group] = now_ns

    def take_events(self, now_ns: int | None = None) -> list[Event]:
        """The events since the last call; rate-limited groups whose interval has passed are flushed.

        Parameters
        ----------
        now_ns : int, optional
            Current time (ns; default the time of the last call to ``encode``/``receive``).

        Returns
        -------
        list of Event
        """
        now = self._now if now_ns is None else now_ns
        if now is not None:
            for group in list(self._pending):
                if now - self._last_emit.get(group, now - self.event_every_ns) >= self.event_every_ns:
                    self._emit(group, now)
        events, self._events = self._events, []
        return events
