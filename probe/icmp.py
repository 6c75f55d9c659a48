"""ICMP echo prober (IPv4): sans-I/O core :class:`IcmpCore` and the socket adapter :class:`IcmpProber`.

Socket: a raw ``SOCK_RAW/IPPROTO_ICMP`` socket when the process has CAP_NET_RAW (root), else the
unprivileged ICMP datagram socket (``SOCK_DGRAM/IPPROTO_ICMP``), which Linux allows when the
process's group id is inside ``net.ipv4.ping_group_range`` (per network namespace). The socket is
created in the network namespace of the creating thread.

Wire: a standard echo request (type 8, code 0, identifier, 16-bit sequence) whose payload starts
with an 8-byte per-prober nonce and the full 64-bit sequence number, padded to ``payload_size``
(56 by default, like iputils ``ping``, so both measure the same packet size). A reply is ours
only if identifier, nonce and low 16 bits of the sequence all match; the RTT is taken from the
locally stored send time, never from the packet, so a forged reply cannot fake a delay.
"""

from __future__ import annotations

import errno
import secrets
import socket
import struct

from probe.prober import ProberError, Sample, SocketProber, Tracker

ICMP_ECHO_REPLY = 0
ICMP_ECHO_REQUEST = 8
_HDR = struct.Struct("!BBHHH")  # type, code, checksum, identifier, sequence
_BODY = struct.Struct("!8sQ")  # nonce, full sequence
ICMP_FILTER = 1  # linux/icmp.h: SOL_RAW option, bitmask of ICMP types to *block*
SOL_RAW = 255  # linux/socket.h (not exported by Python)


def checksum(data: bytes) -> int:
    """RFC 1071 Internet checksum.

    Parameters
    ----------
    data : bytes
        The ICMP message (padded to an even length).

    Returns
    -------
    int
        The 16-bit checksum (0 over a message that carries a correct one).
    """
    if len(data) % 2:
        data += b"\0"
    s = sum(struct.unpack(f"!{len(data) // 2}H", data))
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return ~s & 0xFFFF


class IcmpCore:
    """Build echo requests and match echo replies (sans-I/O).

    Parameters
    ----------
    ident : int
        ICMP identifier (16 bits). With datagram sockets the kernel rewrites it to the socket's port, so
        pass that.
    timeout_ns : int
        Wait before a probe counts as lost (ns).
    payload_size : int
        Bytes after the ICMP header (>= 16: the nonce and the full sequence number).
    ip_header : bool
        Replies start with an IPv4 header (raw sockets) or with the ICMP header (datagram sockets).
    nonce : bytes, optional
        The prober's 8-byte nonce (default random).
    """

    def __init__(self, ident: int, timeout_ns: int, payload_size: int = 56, ip_header: bool = True,
                 nonce: bytes | None = None):
        if not 0 <= ident <= 0xFFFF:
            raise ValueError("ident must fit 16 bits")
        if payload_size < _BODY.size:
            raise ValueError(f"payload_size must be >= {_BODY.size}")
        self.ident = ident
        self.payload_size = payload_size
        self.ip_header = ip_header
        self.nonce = nonce if nonce is not None else secrets.token_bytes(8)
        self.tracker = Tracker(timeout_ns)

    def request(self, seq: int, now_ns: int) -> bytes:
        """:meth:`ProbeCore.request`: the ICMP echo request of probe ``seq`` (the full number in the body, its
        low 16 bits in the header) sent at ``now_ns`` (ns, monotonic clock), recorded as sent."""
        body = _BODY.pack(self.nonce, seq).ljust(self.payload_size, b"\xa5")
        hdr = _HDR.pack(ICMP_ECHO_REQUEST, 0, 0, self.ident, seq & 0xFFFF)
        csum = checksum(hdr + body)
        self.tracker.sent(seq, now_ns)
        return _HDR.pack(ICMP_ECHO_REQUEST, 0, csum, self.ident, seq & 0xFFFF) + body

    def parse(self, data: bytes) -> int | None:
        """Whether a datagram is one of our echo replies (foreign and malformed ones are counted).

        Parameters
        ----------
        data : bytes
            The datagram as received.

        Returns
        -------
        int or None
            Its full sequence number, or None.
        """
        st = self.tracker.stats
        if self.ip_header:
            if len(data) < 20 or data[0] >> 4 != 4:
                st.malformed += 1
                return None
            ihl = (data[0] & 0x0F) * 4
            if ihl < 20 or len(data) < ihl:
                st.malformed += 1
                return None
            data = data[ihl:]
        if len(data) < _HDR.size + _BODY.size:
            st.malformed += 1
            return None
        typ, code, _csum, ident, seq16 = _HDR.unpack_from(data)
        if typ != ICMP_ECHO_REPLY or code != 0 or ident != self.ident:
            st.stray += 1  # someone else's ping in the same namespace
            return None
        if checksum(data) != 0:
            st.malformed += 1
            return None
        nonce, seq = _BODY.unpack_from(data, _HDR.size)
        if nonce != self.nonce or seq & 0xFFFF != seq16:
            st.stray += 1
            return None
        return seq

    def on_datagram(self, data: bytes, recv_ns: int) -> Sample | None:
        """:meth:`ProbeCore.on_datagram` for an echo reply, ``recv_ns`` (ns, monotonic clock) the kernel's
        receive stamp when there is one; None when it is not ours, or a late or duplicate reply."""
        seq = self.parse(data)
        if seq is None:
            return None
        return self.tracker.reply(seq, recv_ns)


def open_icmp_socket(mode: str = "auto") -> tuple[socket.socket, bool]:
    """Open an ICMP socket.

    Parameters
    ----------
    mode : str
        'raw', 'dgram' or 'auto' (raw, then dgram).

    Returns
    -------
    sock : socket.socket
    has_ip_header : bool
        Replies carry the IPv4 header (raw sockets).

    Raises
    ------
    ProberError
        Explaining the permission needed.
    """
    if mode not in ("auto", "raw", "dgram"):
        raise ValueError(f"unknown ICMP socket mode {mode!r}")
    problems = []
    if mode in ("auto", "raw"):
        try:
            s = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_ICMP)
            # Only echo replies reach us: the kernel filters the rest of the namespace's ICMP.
            s.setsockopt(SOL_RAW, ICMP_FILTER, struct.pack("I", ~(1 << ICMP_ECHO_REPLY) & 0xFFFFFFFF))
            return s, True
        except PermissionError:
            problems.append("a raw ICMP socket needs root or CAP_NET_RAW")
    if mode in ("auto", "dgram"):
        try:
            return socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_ICMP), False
        except OSError as e:
            if e.errno not in (errno.EACCES, errno.EPERM, errno.EPROTONOSUPPORT):
                raise
            try:
                with open("/proc/sys/net/ipv4/ping_group_range") as f:
                    rng = " ".join(f.read().split())
            except OSError:
                rng = "unknown"
            problems.append(
                f"the unprivileged ICMP datagram socket needs your group id inside "
                f"net.ipv4.ping_group_range (now '{rng}'), "
                "e.g. sysctl -w net.ipv4.ping_group_range='0 2147483647'")
    raise ProberError("cannot open an ICMP socket: " + "; or ".join(problems))


class IcmpProber(SocketProber):
    """ICMP echo prober (:class:`~probe.prober.SocketProber`).

    Parameters
    ----------
    target : str
        IPv4 address or name.
    timeout_s : float
        Wait before a probe counts as lost (s).
    payload_size : int
        Bytes after the ICMP header (56 as ping).
    mode : str
        Socket: 'raw', 'dgram' or 'auto'.

    Raises
    ------
    ProberError
        The name does not resolve, or no ICMP socket may be opened.
    """

    def __init__(self, target: str, timeout_s: float = 1.0, payload_size: int = 56, mode: str = "auto"):
        try:
            addr = socket.getaddrinfo(target, None, socket.AF_INET)[0][4][0]
        except socket.gaierror as e:
            raise ProberError(f"cannot resolve {target!r}: {e.strerror}") from None
        sock, has_ip = open_icmp_socket(mode)
        self.kind = "raw" if has_ip else "dgram"
        if has_ip:
            ident = secrets.randbelow(0x10000)
        else:
            sock.connect((addr, 0))
            ident = sock.getsockname()[1]  # the kernel owns the identifier of ping sockets
        core = IcmpCore(ident, int(timeout_s * 1e9), payload_size, ip_header=has_ip)
        super().__init__(core, sock, (addr, 0) if has_ip else None)
        self.target = addr
        if has_ip:
            # Large receive buffer: at 1 kHz a short stall must not drop replies in the kernel.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
