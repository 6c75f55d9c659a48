"""Our UDP echo protocol: request/reply codec, server core, server adapter, client prober.

Wire layout (big-endian; all stamps are nanoseconds of the sender's monotonic clock)::

    off len  field
      0   4  magic  b"WTEP"
      4   1  version = 1
      5   1  kind: 1 = request, 2 = reply
      6   1  flags: bit 0 = an HMAC tag follows the body
      7   1  reserved, 0
      8   8  seq      (client's probe sequence number)
     16   8  t0       client send stamp (echoed unchanged)
     24   8  t1       server receive stamp   (request: 0)
     32   8  t2       server send stamp      (request: 0)
     40  16  tag      HMAC-SHA256(key, bytes 0..39) truncated to 16 bytes (only if flags bit 0)

A request is as long as its reply (40 or 56 bytes) so the server never amplifies: a spoofed
request makes it send at most what it received. The client computes

    RTT    = (t3 - t0) - (t2 - t1)                  (server dwell removed)
    offset = ((t1 - t0) + (t2 - t3)) / 2            (NTP; server clock minus client clock)

where t3 is the client's receive stamp. Both ends use their own monotonic clock, so the offset is
the difference of the two hosts' monotonic clocks (~0 between namespaces of one machine).

The server core :class:`EchoResponder` drops -- and counts by reason -- anything that is not a
well-formed request, a bad or missing tag when keyed, and sources over their token-bucket rate.
It never raises on input.
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import select
import socket
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

from probe.prober import ProberError, Sample, SocketProber, Tracker, enable_kernel_stamps, recv_stamped

MAGIC = b"WTEP"
VERSION = 1
KIND_REQUEST = 1
KIND_REPLY = 2
FLAG_TAG = 1
TAG_LEN = 16
BODY = struct.Struct("!4sBBBBQQQQ")
BODY_LEN = BODY.size  # 40
DEFAULT_PORT = 7450  # where the slave's embedded responder listens (echo.bind); next to Zenoh's 7447


def _tag(key: bytes, body: bytes) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()[:TAG_LEN]


def encode(kind: int, seq: int, t0: int, t1: int = 0, t2: int = 0, key: bytes | None = None) -> bytes:
    """One datagram of the protocol (module docstring).

    Parameters
    ----------
    kind : int
        ``KIND_REQUEST`` or ``KIND_REPLY``.
    seq : int
        The client's probe sequence number.
    t0 : int
        Client send stamp (ns, the client's monotonic clock).
    t1, t2 : int
        Server receive and send stamps (ns, the server's monotonic clock; 0 in a request).
    key : bytes, optional
        HMAC key: the tag is appended.

    Returns
    -------
    bytes
        40 bytes, or 56 with the tag.
    """
    body = BODY.pack(MAGIC, VERSION, kind, FLAG_TAG if key else 0, 0, seq, t0, t1, t2)
    return body + _tag(key, body) if key else body


@dataclass(frozen=True, slots=True)
class EchoPacket:
    """One decoded datagram.

    Attributes
    ----------
    kind : int
        ``KIND_REQUEST`` or ``KIND_REPLY``.
    seq : int
        The probe's sequence number.
    t0 : int
        Client send stamp (ns).
    t1, t2 : int
        Server receive and send stamps (ns).
    """
    kind: int
    seq: int
    t0: int
    t1: int
    t2: int


def decode(data: bytes, key: bytes | None) -> EchoPacket | str:
    """Decode a datagram (never raises).

    Parameters
    ----------
    data : bytes
        What arrived.
    key : bytes or None
        HMAC key; with one, untagged and wrongly tagged datagrams are refused.

    Returns
    -------
    EchoPacket or str
        The packet, or the drop reason (``short``, ``bad_magic``, ``bad_version``, ``bad_kind``,
        ``bad_length``, ``untagged``, ``bad_tag``).
    """
    if len(data) < BODY_LEN:
        return "short"
    try:
        magic, ver, kind, flags, _r, seq, t0, t1, t2 = BODY.unpack_from(data)
    except struct.error:
        return "short"
    if magic != MAGIC:
        return "bad_magic"
    if ver != VERSION:
        return "bad_version"
    if kind not in (KIND_REQUEST, KIND_REPLY):
        return "bad_kind"
    want = BODY_LEN + (TAG_LEN if flags & FLAG_TAG else 0)
    if len(data) != want:
        return "bad_length"
    if key:
        if not flags & FLAG_TAG:
            return "untagged"
        if not hmac.compare_digest(data[BODY_LEN:], _tag(key, data[:BODY_LEN])):
            return "bad_tag"
    return EchoPacket(kind, seq, t0, t1, t2)


@dataclass
class EchoStats:
    """The responder's counters.

    Attributes
    ----------
    answered : int
        Requests answered.
    dropped : dict of str to int
        Datagrams dropped, by reason.
    """
    answered: int = 0
    dropped: dict[str, int] = field(default_factory=dict)

    def drop(self, reason: str) -> None:
        """Count a dropped datagram.

        Parameters
        ----------
        reason : str
            Why.
        """
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def as_dict(self) -> dict:
        """The counters as plain data, for JSON.

        Returns
        -------
        dict
        """
        return {"answered": self.answered, "dropped": dict(self.dropped)}


class TokenBuckets:
    """Per-source token buckets, at most ``max_sources`` tracked (least recently seen evicted), so spoofed
    sources cannot exhaust memory.

    Parameters
    ----------
    rate : float
        Tokens per second per source (1/s).
    burst : float
        Bucket depth (tokens).
    max_sources : int
        Sources tracked at most.
    """

    def __init__(self, rate: float, burst: float, max_sources: int = 4096):
        self.rate, self.burst, self.max_sources = float(rate), float(burst), max_sources
        self._b: OrderedDict[object, tuple[float, int]] = OrderedDict()  # src -> (tokens, last_ns)

    def allow(self, src: object, now_ns: int) -> bool:
        """Take a token from a source's bucket if it has one.

        Parameters
        ----------
        src : object
            The source (its address).
        now_ns : int
            Current time (ns, monotonic clock).

        Returns
        -------
        bool
            True when the request may be answered.
        """
        tokens, last = self._b.pop(src, (self.burst, now_ns))
        tokens = min(self.burst, tokens + max(now_ns - last, 0) * 1e-9 * self.rate)
        ok = tokens >= 1.0
        self._b[src] = (tokens - 1.0 if ok else tokens, now_ns)
        if len(self._b) > self.max_sources:
            self._b.popitem(last=False)
        return ok


class EchoResponder:
    """Sans-I/O echo server; burst is one second's worth of the rate (at least 10).

    Parameters
    ----------
    key : bytes, optional
        HMAC key: untagged and wrongly tagged requests are dropped (None: no tag is checked; replies are
        untagged).
    rate_limit : float or None
        Requests per second per source IP (None: unlimited).
    """

    def __init__(self, key: bytes | None = None, rate_limit: float | None = 2000.0):
        self.key = key or None
        self.stats = EchoStats()
        self.buckets = TokenBuckets(rate_limit, max(rate_limit, 10.0)) if rate_limit else None

    def handle(self, datagram: bytes, addr: object, now_ns: int,
               send_clock: Callable[[], int] | None = None) -> bytes | None:
        """The reply to a datagram, or None (the drop is counted in ``stats``).

        Parameters
        ----------
        datagram : bytes
            What arrived.
        addr : object
            Its source address (the rate limit's key).
        now_ns : int
            Its receive stamp t1 (ns, the server's monotonic clock).
        send_clock : callable, optional
            Gives t2 just before the reply is sealed (default t1).

        Returns
        -------
        bytes or None
            The reply to send back to ``addr``.
        """
        try:
            p = decode(bytes(datagram), self.key)
            if isinstance(p, str):
                self.stats.drop(p)
                return None
            if p.kind != KIND_REQUEST:
                self.stats.drop("not_request")
                return None
            src = addr[0] if isinstance(addr, tuple) and addr else addr
            if self.buckets is not None and not self.buckets.allow(src, now_ns):
                self.stats.drop("rate_limited")
                return None
            t2 = send_clock() if send_clock else now_ns
            self.stats.answered += 1
            return encode(KIND_REPLY, p.seq, p.t0, now_ns, max(t2, now_ns), self.key)
        except Exception:  # never let one datagram take the server down
            self.stats.drop("internal_error")
            return None


def parse_hostport(s: str, default_port: int = DEFAULT_PORT) -> tuple[str, int]:
    """'host', 'host:port', '[v6]:port', ':port' -> (host, port).

    Parameters
    ----------
    s : str
        The address.
    default_port : int
        The port when none is given.

    Returns
    -------
    host : str
        ``0.0.0.0`` when empty.
    port : int

    Raises
    ------
    ValueError
        A port that is not a number or out of 0..65535.
    """
    s = s.strip()
    if s.startswith("["):
        host, _, rest = s[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else ""
    elif s.count(":") == 1:
        host, port = s.split(":")
    else:
        host, port = s, ""
    try:
        p = int(port) if port else default_port
    except ValueError:
        raise ValueError(f"bad port in {s!r}") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"port out of range in {s!r}")
    return host or "0.0.0.0", p


def bind_udp(bind: str | tuple[str, int], wait_s: float = 0.0) -> socket.socket:
    """A UDP socket bound to ``bind`` (``host:port``) with a 1 MiB receive buffer; ProberError if it cannot.
    ``wait_s``: while the address is in use, retry every 50 ms for this long (a restarted daemon whose killed
    predecessor's echo process is still on its way out)."""
    host, port = parse_hostport(bind) if isinstance(bind, str) else bind
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    deadline = time.monotonic() + wait_s
    while True:
        sock = socket.socket(fam, socket.SOCK_DGRAM)
        try:
            sock.bind((host, port))
            break
        except OSError as e:
            sock.close()
            if e.errno != errno.EADDRINUSE or time.monotonic() >= deadline:
                raise ProberError(f"cannot bind UDP {host}:{port}: {e.strerror}") from None
        time.sleep(0.05)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    return sock


class EchoServer:
    """UDP echo server adapter: binds at construction (``address`` is the bound (host, port), so port 0
    works), ``serve(stop_event)`` blocks until the event is set (checked every 50 ms). Safe to run in a
    thread of a bigger process; the socket is created in the constructing thread's network namespace.

    Parameters
    ----------
    bind : str or (str, int)
        ``host:port`` or a (host, port) pair.
    key : bytes, optional
        HMAC key.
    rate_limit : float or None
        Requests per second per source (None: unlimited).
    clock : callable
        Monotonic clock (ns) for the send stamp t2.

    Raises
    ------
    ProberError
        The address cannot be bound.
    """

    def __init__(self, bind: str | tuple[str, int] = ("0.0.0.0", DEFAULT_PORT), key: bytes | None = None,
                 rate_limit: float | None = 2000.0, clock: Callable[[], int] = time.monotonic_ns,
                 sock: socket.socket | None = None):
        """``sock``: serve on this bound socket instead (``EchoProcess`` hands one to its child)."""
        self.sock = bind_udp(bind) if sock is None else sock
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()[:2]
        # t1 = kernel receive stamp: the server's wake-up latency then counts as dwell and is removed.
        enable_kernel_stamps(self.sock)
        self.responder = EchoResponder(key, rate_limit)
        self.clock = clock

    @property
    def stats(self) -> EchoStats:
        return self.responder.stats

    def serve(self, stop_event: threading.Event) -> EchoStats:
        """Answer requests until the event is set.

        Parameters
        ----------
        stop_event : threading.Event
            Set to stop (checked every 50 ms).

        Returns
        -------
        EchoStats
        """
        clock, resp, sock = self.clock, self.responder, self.sock
        while not stop_event.is_set():
            r, _, _ = select.select([sock], [], [], 0.05)
            if not r:
                continue
            for _ in range(1000):
                try:
                    data, addr, t1 = recv_stamped(sock, 2048, clock)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    resp.stats.drop("recv_error")
                    continue
                reply = resp.handle(data, addr, t1, clock)
                if reply is not None:
                    try:
                        sock.sendto(reply, addr)
                    except OSError:
                        resp.stats.drop("send_error")
        return resp.stats

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()

    def start_thread(self, stop_event: threading.Event) -> threading.Thread:
        """Serve in a daemon thread.

        Parameters
        ----------
        stop_event : threading.Event
            Set to stop it.

        Returns
        -------
        threading.Thread
            The running thread.
        """
        t = threading.Thread(target=self.serve, args=(stop_event,), name="udp-echo", daemon=True)
        t.start()
        return t


class EchoProcess:
    """The echo responder in a child process of its own (issue 8, isolation), for a daemon whose control
    loop must not share its interpreter with it: the child has its own GIL, so reading a flood (every
    datagram the firewall lets through costs the responder an HMAC) cannot hold up the loop's thread.
    Measured in network namespaces with 50 k/s at the echo port and the per-source firewall limits: tick
    p99 7.0 ms (92 us quiet) with the responder as a thread of the slave (docs/reliability.md; the same
    flood against this process is still to be measured).

    The parent binds the socket (so a bind error is its one-line error at start) and hands it over; the key
    goes through a pipe, never on a command line. The child runs SCHED_OTHER at ``nice`` 10 (it is started
    before the loop asks for SCHED_FIFO), dies with its parent (PR_SET_PDEATHSIG with SIGKILL, and a check of
    its parent pid), and prints its counters as JSON on stdout when stopped (SIGTERM): ``close()`` returns them."""

    def __init__(self, bind: str | tuple[str, int] | socket.socket, key: bytes | None = None,
                 rate_limit: float | None = 2000.0, nice: int = 10):
        """``bind``: an address, or a bound socket (handed to the child and closed here)."""
        import os
        import subprocess
        import sys

        sock = bind if isinstance(bind, socket.socket) else bind_udp(bind)
        self.address = sock.getsockname()[:2]
        self.key = key or None
        self._stats = EchoStats()
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", "from probe.udpecho import _child_main; _child_main()",
                 str(sock.fileno()), repr(float(rate_limit or 0.0)), str(int(nice)), str(os.getpid())],
                pass_fds=(sock.fileno(),), stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True)
            self.proc.stdin.write((self.key.hex() if self.key else "") + "\n")
            self.proc.stdin.close()
            self.proc.stdin = None  # communicate() in close() must not touch it again
        finally:
            sock.close()  # the child holds its own copy

    @property
    def stats(self) -> EchoStats:
        """The child's counters (known once it has stopped: ``close()``)."""
        return self._stats

    def close(self, timeout: float = 5.0) -> EchoStats:
        import json
        import subprocess

        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        for line in reversed((out or "").splitlines()):
            try:
                d = json.loads(line)
            except ValueError:
                continue
            self._stats = EchoStats(int(d.get("answered", 0)), dict(d.get("dropped", {})))
            break
        return self._stats


def _child_main() -> None:
    """The ``EchoProcess`` child: argv = socket fd, rate limit (0 = none), nice, the parent's pid; the key
    (hex, or an empty line) on stdin. Serves until SIGTERM/SIGINT or its parent is gone."""
    import ctypes
    import json
    import os
    import signal
    import sys

    fd, rate, nice, parent = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    # Linux: killed when the parent dies, even by SIGKILL. SIGKILL, not SIGTERM: the kernel ends us without
    # our running any code (nobody is left to read the counters), and so frees the port a restarted daemon
    # binds. A SIGTERM handler in this niced process took > 2 s, once > 7 s, on a loaded CI machine.
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        return
    try:
        os.nice(nice)
    except OSError:
        pass
    line = sys.stdin.readline().strip()
    key = bytes.fromhex(line) if line else None

    def watch() -> None:  # a fallback where PR_SET_PDEATHSIG is missing
        while not stop.wait(0.5):
            if os.getppid() != parent:
                stop.set()

    threading.Thread(target=watch, daemon=True).start()
    srv = EchoServer(key=key, rate_limit=rate or None, sock=socket.socket(fileno=fd))
    try:
        stats = srv.serve(stop)
    finally:
        srv.close()
    try:
        print(json.dumps(stats.as_dict()), flush=True)
    except (BrokenPipeError, ValueError):  # the parent is gone (SIGKILL): nobody reads the counters
        pass


def serve(bind: str | tuple[str, int], key: bytes | None, stop_event: threading.Event,
          rate_limit: float | None = 2000.0, on_ready: Callable[[EchoServer], None] | None = None
          ) -> EchoStats:
    """Bind, optionally report the bound server, serve until the event is set, close.

    Parameters
    ----------
    bind : str or (str, int)
        Where to listen.
    key : bytes or None
        HMAC key.
    stop_event : threading.Event
        Set to stop.
    rate_limit : float or None
        Requests per second per source.
    on_ready : callable, optional
        Called with the bound :class:`EchoServer` before serving.

    Returns
    -------
    EchoStats
    """
    srv = EchoServer(bind, key, rate_limit)
    try:
        if on_ready:
            on_ready(srv)
        return srv.serve(stop_event)
    finally:
        srv.close()


class EchoClientCore:
    """Sans-I/O client: requests with (seq, t0); replies -> samples with dwell removed and offset.

    Parameters
    ----------
    timeout_ns : int
        Wait before a probe counts as lost (ns).
    key : bytes, optional
        HMAC key.
    """

    def __init__(self, timeout_ns: int, key: bytes | None = None):
        self.key = key or None
        self.tracker = Tracker(timeout_ns)
        self.drops = EchoStats()

    def request(self, seq: int, now_ns: int) -> bytes:
        """:meth:`ProbeCore.request`: the request of probe ``seq`` carrying its send stamp t0 = ``now_ns`` (ns,
        monotonic clock), recorded as sent."""
        self.tracker.sent(seq, now_ns)
        return encode(KIND_REQUEST, seq, now_ns, key=self.key)

    def on_datagram(self, data: bytes, recv_ns: int) -> Sample | None:
        """:meth:`ProbeCore.on_datagram` for a reply received at stamp t3 = ``recv_ns`` (ns, monotonic clock):
        the RTT with the server's dwell removed, and the NTP offset; None for anything but a valid, matching
        reply (counted)."""
        p = decode(data, self.key)
        if isinstance(p, str) or p.kind != KIND_REPLY:
            self.tracker.stats.malformed += 1
            self.drops.drop(p if isinstance(p, str) else "not_reply")
            return None
        sent = self.tracker.sent_ns(p.seq)
        if sent is not None and p.t0 != sent:
            self.tracker.stats.stray += 1  # right seq, wrong stamp: a replay or a foreign client
            return None
        if sent is None:
            return self.tracker.reply(p.seq, recv_ns)  # classifies late / duplicate / stray
        dwell = p.t2 - p.t1
        if dwell < 0 or dwell > recv_ns - sent:
            self.tracker.stats.malformed += 1
            self.drops.drop("bad_stamps")
            return None
        offset_ns = ((p.t1 - p.t0) + (p.t2 - recv_ns)) / 2
        return self.tracker.reply(p.seq, recv_ns, dwell, offset_ns / 1e6)


class UdpEchoProber(SocketProber):
    """Probe a UDP echo server (:class:`~probe.prober.SocketProber`).

    Parameters
    ----------
    target : str
        Host or host:port.
    port : int, optional
        Overrides the target's port (default 7450).
    timeout_s : float
        Wait before a probe counts as lost (s).
    key : bytes, optional
        HMAC key (the server's).

    Raises
    ------
    ProberError
        The host does not resolve.
    """

    def __init__(self, target: str, port: int | None = None, timeout_s: float = 1.0,
                 key: bytes | None = None):
        host, p = parse_hostport(target, port if port is not None else DEFAULT_PORT)
        if port is not None:
            p = port
        try:
            fam, _, _, _, sa = socket.getaddrinfo(host, p, 0, socket.SOCK_DGRAM)[0]
        except socket.gaierror as e:
            raise ProberError(f"cannot resolve {host!r}: {e.strerror}") from None
        sock = socket.socket(fam, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.connect(sa)
        super().__init__(EchoClientCore(int(timeout_s * 1e9), key), sock, None)
        self.target = sa
