"""The prober interface shared by the ICMP and UDP-echo probers, and its bookkeeping core.

A prober is used two ways:

* live, from a daemon thread: ``prober.send()`` when a probe is due, ``prober.poll()`` whenever
  convenient (both non-blocking; ``prober.fileno()`` for ``select``). ``poll`` returns the samples
  completed since the last call: answered probes with their RTT and probes that timed out
  (``rtt_ms`` NaN). Each probe is reported exactly once; late and duplicate replies are counted
  in ``stats`` but never reported again.
* blocking, from the CLI/benchmarks: ``prober.run(count, rate_hz)`` -> list of samples by seq.

Timestamps are monotonic nanoseconds. A reply carries the kernel's receive timestamp
(``SO_TIMESTAMPNS``, as iputils ``ping`` does), so neither a late ``poll`` nor a busy CPU waking the
reader late inflates the RTT. The kernel stamps in CLOCK_REALTIME; :func:`kernel_stamp` maps it onto
the monotonic clock with the two clocks' current difference (read back to back, sub-microsecond),
and falls back to a user-space monotonic stamp when there is none or it is implausible.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

NAN = math.nan
SO_TIMESTAMPNS = 35  # asm-generic/socket.h (64-bit time_t); not exported by Python's socket module
_TIMESPEC = struct.Struct("@qq")
_ANC = socket.CMSG_SPACE(_TIMESPEC.size)


def enable_kernel_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to attach receive timestamps (``SO_TIMESTAMPNS``) to every datagram.

    Parameters
    ----------
    sock : socket.socket
        The socket.

    Returns
    -------
    bool
        False if unsupported.
    """
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        return True
    except OSError:
        return False


def kernel_stamp(ancdata: list, clock: Callable[[], int] = time.monotonic_ns) -> int:
    """The datagram's kernel receive time on the monotonic clock, else the clock now.

    Parameters
    ----------
    ancdata : list
        ``recvmsg``'s ancillary data.
    clock : callable
        Monotonic clock (ns); with any other clock than ``time.monotonic_ns`` (a test's) the kernel stamp
        is ignored and ``clock()`` returned.

    Returns
    -------
    int
        Receive time (ns, monotonic clock); the kernel stamp only when it is plausible (within the last
        2 s).
    """
    now = clock()
    for level, typ, data in ancdata:
        if level == socket.SOL_SOCKET and typ == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            mono = sec * 1_000_000_000 + nsec - (time.time_ns() - time.monotonic_ns())
            if clock is time.monotonic_ns and now - 2_000_000_000 < mono <= now + 1000:
                return min(mono, now)
    return now


def recv_stamped(sock: socket.socket, bufsize: int = 65535,
                 clock: Callable[[], int] = time.monotonic_ns) -> tuple[bytes, object, int]:
    """``recvfrom`` plus the datagram's receive stamp (the kernel timestamp when enabled).

    Parameters
    ----------
    sock : socket.socket
        A non-blocking socket.
    bufsize : int
        Largest datagram (bytes).
    clock : callable
        Monotonic clock (ns).

    Returns
    -------
    data : bytes
    addr : object
        Source address.
    stamp : int
        Receive time (ns, monotonic clock).
    """
    data, anc, _flags, addr = sock.recvmsg(bufsize, _ANC)
    return data, addr, kernel_stamp(anc, clock)


@dataclass(frozen=True, slots=True)
class Sample:
    """One probe.

    Attributes
    ----------
    seq : int
        Its sequence number.
    sent_ns : int
        Client send time (ns, monotonic clock).
    rtt_ms : float
        Round trip (ms; NaN when it timed out).
    offset_ms : float
        UDP echo's NTP-style estimate of server clock - client clock (ms; NaN for ICMP).
    """

    seq: int
    sent_ns: int
    rtt_ms: float
    offset_ms: float = NAN

    @property
    def lost(self) -> bool:
        return math.isnan(self.rtt_ms)


@dataclass
class ProbeStats:
    """A prober's counters.

    Attributes
    ----------
    sent, received, lost : int
        Probes sent, answered, timed out.
    late : int
        Replies after their probe was declared lost.
    duplicate : int
        Second replies to a probe.
    stray : int
        Replies that are not ours or name an unknown seq.
    malformed : int
        Datagrams that do not parse.
    send_errors : int
        Sends the kernel refused.
    errors : dict of str to int
        Socket errors by exception name.
    """

    sent: int = 0
    received: int = 0
    lost: int = 0
    late: int = 0
    duplicate: int = 0
    stray: int = 0
    malformed: int = 0
    send_errors: int = 0
    errors: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        """The counters as plain data, for JSON.

        Returns
        -------
        dict
        """
        d = {k: getattr(self, k) for k in ("sent", "received", "lost", "late", "duplicate", "stray",
                                           "malformed", "send_errors")}
        d["errors"] = dict(self.errors)
        return d


class Tracker:
    """Outstanding-probe bookkeeping: match replies by seq, expire timeouts, classify late/duplicate.

    Pure: every method takes the time. Completed seqs are remembered (the newest ``memory`` of them) so a
    second reply is a duplicate, a reply to an expired probe is late, and anything else is stray.

    Parameters
    ----------
    timeout_ns : int
        How long a probe waits before it counts as lost (ns, > 0).
    memory : int
        Completed seqs remembered. 4096 is 3.4 min of the master's 20 Hz probes (a reply later than that
        is stray, not late); 65536 used to cost a daemon 6 MB of growth over its first hour (93 B per
        remembered probe, found by tracemalloc in the issue 8 soak).
    """

    def __init__(self, timeout_ns: int, memory: int = 4096):
        if timeout_ns <= 0:
            raise ValueError("timeout must be positive")
        self.timeout_ns = int(timeout_ns)
        self.memory = memory
        self.stats = ProbeStats()
        self._out: OrderedDict[int, int] = OrderedDict()  # seq -> sent_ns, in send order
        self._done: OrderedDict[int, bool] = OrderedDict()  # seq -> answered (True) / lost (False)

    def sent(self, seq: int, sent_ns: int) -> None:
        """Record a probe as sent.

        Parameters
        ----------
        seq : int
            Its sequence number.
        sent_ns : int
            Send time (ns, monotonic clock).
        """
        self._out[seq] = sent_ns
        self.stats.sent += 1

    def _remember(self, seq: int, answered: bool) -> None:
        self._done[seq] = answered
        while len(self._done) > self.memory:
            self._done.popitem(last=False)

    def sent_ns(self, seq: int) -> int | None:
        """When an outstanding probe was sent.

        Parameters
        ----------
        seq : int
            Its sequence number.

        Returns
        -------
        int or None
            Send time (ns); None when not outstanding.
        """
        return self._out.get(seq)

    def reply(self, seq: int, recv_ns: int, dwell_ns: int = 0, offset_ms: float = NAN) -> Sample | None:
        """A valid reply arrived.

        Parameters
        ----------
        seq : int
            The probe's sequence number.
        recv_ns : int
            Receive time (ns, monotonic clock).
        dwell_ns : int
            Time spent at the far end (ns), removed from the RTT.
        offset_ms : float
            The far end's clock offset estimate (ms), passed through.

        Returns
        -------
        Sample or None
            The sample (RTT in ms, never negative); None for a duplicate, late or stray reply (counted).
        """
        sent = self._out.pop(seq, None)
        if sent is None:
            state = self._done.get(seq)
            if state is True:
                self.stats.duplicate += 1
            elif state is False:
                self.stats.late += 1
            else:
                self.stats.stray += 1
            return None
        self.stats.received += 1
        self._remember(seq, True)
        rtt = max(recv_ns - sent - dwell_ns, 0)
        return Sample(seq, sent, rtt / 1e6, offset_ms)

    def expire(self, now_ns: int) -> list[Sample]:
        """The probes outstanding for the timeout or longer at ``now_ns`` (ns, monotonic clock), as lost samples
        (``rtt_ms`` NaN), oldest first."""
        out = []
        while self._out:
            seq, sent = next(iter(self._out.items()))
            if now_ns - sent < self.timeout_ns:
                break
            self._out.popitem(last=False)
            self._remember(seq, False)
            self.stats.lost += 1
            out.append(Sample(seq, sent, NAN))
        return out

    def flush(self) -> list[Sample]:
        """Declare everything outstanding lost (used when a run ends).

        Returns
        -------
        list of Sample
        """
        return self.expire(2**62)

    @property
    def outstanding(self) -> int:
        return len(self._out)

    def next_deadline(self) -> int | None:
        """When the oldest outstanding probe times out.

        Returns
        -------
        int or None
            Time (ns, monotonic clock); None when nothing is outstanding.
        """
        if not self._out:
            return None
        return next(iter(self._out.values())) + self.timeout_ns


class ProbeCore(Protocol):
    """Sans-I/O protocol core: bytes in, bytes out, time as an argument (ns, monotonic clock)."""

    tracker: Tracker

    def request(self, seq: int, now_ns: int) -> bytes:
        """The request datagram of probe ``seq`` sent at ``now_ns`` (ns, monotonic clock), recorded as sent in
        ``tracker``."""
        ...

    def on_datagram(self, data: bytes, recv_ns: int) -> Sample | None:
        """The sample of the datagram ``data`` received at ``recv_ns`` (ns, monotonic clock); None for anything
        but a valid reply to an outstanding probe (``tracker`` counts why)."""
        ...


class ProberError(RuntimeError):
    """A prober cannot be set up (permissions, bad target); the message says what is needed."""


class SocketProber:
    """The thin socket adapter around a :class:`ProbeCore`; ICMP and UDP probers subclass it.

    Parameters
    ----------
    core : ProbeCore
        The protocol.
    sock : socket.socket
        Its socket (made non-blocking, kernel stamps enabled).
    dest : tuple or None
        Where to send (None: the socket is connected).
    clock : callable
        Monotonic clock (ns).
    """

    def __init__(self, core: ProbeCore, sock: socket.socket, dest: tuple | None,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.core = core
        self.sock = sock
        self.dest = dest  # None: the socket is connected
        self.clock = clock
        self._seq = 0
        sock.setblocking(False)
        self.kernel_stamps = enable_kernel_stamps(sock)

    @property
    def stats(self) -> ProbeStats:
        return self.core.tracker.stats

    def fileno(self) -> int:
        """The socket's file descriptor, for ``select``.

        Returns
        -------
        int
        """
        return self.sock.fileno()

    def send(self, now_ns: int | None = None) -> int:
        """Send the next probe now. A send the kernel refuses is counted and the probe times out: a loss the user
        sees.

        Parameters
        ----------
        now_ns : int, optional
            Overrides the send stamp (ns).

        Returns
        -------
        int
            Its sequence number.
        """
        seq = self._seq
        self._seq += 1
        t = self.clock() if now_ns is None else now_ns
        data = self.core.request(seq, t)
        try:
            if self.dest is None:
                self.sock.send(data)
            else:
                self.sock.sendto(data, self.dest)
        except OSError as e:
            # The probe stays outstanding and will time out: a send failure is a loss the user sees.
            self.stats.send_errors += 1
            name = type(e).__name__
            self.stats.errors[name] = self.stats.errors.get(name, 0) + 1
        return seq

    def poll(self, now_ns: int | None = None) -> list[Sample]:
        """Drain received replies and expire timeouts; never blocks.

        Parameters
        ----------
        now_ns : int, optional
            The time timeouts are judged at (ns; default now).

        Returns
        -------
        list of Sample
            The samples completed since the last call, each probe reported once.
        """
        out: list[Sample] = []
        for _ in range(10000):  # bounded: a flood cannot pin the caller here forever
            try:
                data, _addr, stamp = recv_stamped(self.sock, 65535, self.clock)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:  # e.g. ICMP port unreachable surfaced on a connected UDP socket
                name = type(e).__name__
                self.stats.errors[name] = self.stats.errors.get(name, 0) + 1
                continue
            s = self.core.on_datagram(data, stamp)
            if s is not None:
                out.append(s)
        out.extend(self.core.tracker.expire(self.clock() if now_ns is None else now_ns))
        return out

    def run(self, count: int, rate_hz: float, on_sample: Callable[[Sample], None] | None = None
            ) -> list[Sample]:
        """Send probes on an absolute schedule (no drift), wait for the last replies up to the timeout.

        Parameters
        ----------
        count : int
            Probes (> 0).
        rate_hz : float
            Probes per second (0 < rate <= 100000 Hz).
        on_sample : callable, optional
            Called with each sample as it completes.

        Returns
        -------
        list of Sample
            Every probe, ordered by seq.

        Raises
        ------
        ValueError
            A count or rate out of range.
        """
        if count <= 0 or not (0 < rate_hz <= 100_000):
            raise ValueError("count must be > 0 and 0 < rate <= 100000 Hz")
        period = int(1e9 / rate_hz)
        samples: list[Sample] = []

        def take(ss: list[Sample]) -> None:
            samples.extend(ss)
            if on_sample:
                for s in ss:
                    on_sample(s)

        t0 = self.clock()
        for i in range(count):
            due = t0 + i * period
            while True:
                now = self.clock()
                if now >= due:
                    break
                r, _, _ = select.select([self.sock], [], [], (due - now) / 1e9)
                if r:
                    take(self.poll())
            self.send()
            take(self.poll())
        end = self.clock() + self.core.tracker.timeout_ns
        while self.core.tracker.outstanding:
            now = self.clock()
            if now >= end:
                break
            r, _, _ = select.select([self.sock], [], [], min((end - now) / 1e9, 0.05))
            take(self.poll())
        take(self.core.tracker.flush())
        samples.sort(key=lambda s: s.seq)
        return samples

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
