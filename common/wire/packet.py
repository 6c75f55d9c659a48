"""The one wire packet between master and slave: 128 bytes for one axis (+32 per further axis), little-endian,
versioned, HMAC-tagged.

Layout (version 3; every field naturally aligned; ``struct`` format ``<4sBBHQQQdddQQQddQQ``, then the further
axes, then the tag). The fields marked *axis 0* hold the first axis; a packet of ``dof = n > 1`` axes carries
the other ``n - 1`` axes after byte 112 as four f64 arrays (waves, integrals, b, energies), so a 1-DOF packet
is the 128 bytes it always was, apart from the version and the dof field:

| off | size | type    | field         | meaning                                                           |
|-----|------|---------|---------------|-------------------------------------------------------------------|
| 0   | 4    | bytes   | magic         | ``b"WTLP"``                                                       |
| 4   | 1    | u8      | version       | ``2``                                                             |
| 5   | 1    | u8      | flags         | bit 0 SAFE (sender in safe state), 1 BYE (sender shutting down),  |
|     |      |         |               | 2 ECHO (echo fields valid), 3 S2M (sent by the slave; a packet    |
|     |      |         |               | reflected back to its sender is refused), bits 4-7 must be 0      |
| 6   | 2    | u16     | dof           | number of axes n (1..MAX_DOF); both ends must have the same       |
| 8   | 8    | u64     | session       | session id; both daemons are configured with the same one         |
| 16  | 8    | u64     | seq           | sender's sequence number (the slave sends one per tick: its tick) |
| 24  | 8    | u64     | send_ns       | send time, sender's monotonic clock (ns)                          |
| 32  | 8    | f64     | wave          | wave u (master->slave) or v (slave->master), eq. (1) (sqrt(W))    |
| 40  | 8    | f64     | integral      | running integral of the wave up to send_ns (sqrt(W) s), eq. (5)   |
| 48  | 8    | f64     | sigma         | integral-feedback gain σ in force at the sender (1/s)             |
| 56  | 8    | u64     | echo_seq      | seq of the newest packet the sender had accepted from its peer    |
| 64  | 8    | u64     | echo_send_ns  | that packet's send_ns (peer's clock, echoed unchanged)            |
| 72  | 8    | u64     | echo_dwell_ns | time between its arrival and this send (sender's clock)           |
| 80  | 8    | f64     | b             | wave impedance the wave was encoded with (N s/m)                  |
| 88  | 8    | f64     | energy        | sender's running wave energy, 1/2 integral wave^2 dt (J)          |
| 96  | 8    | u64     | epoch         | the sender's incarnation (random, non-zero; common.proto.link)    |
| 104 | 8    | u64     | echo_epoch    | the peer incarnation the sender has accepted (or its candidate)   |
| 112 | 32(n-1) | f64[] | axes 1..n-1   | waves, integrals, b, energies of the further axes (n-1 each)      |
| end-16 | 16 | bytes   | tag           | HMAC-SHA256(key, all bytes before it)[:16]; zeros when insecure   |

A packet whose dof differs from the receiver's is refused (``dof``) after it authenticated, and reported: a
3-DOF master cannot drive a 1-DOF slave by accident.

The peer measures the RTT in-band as ``now - echo_send_ns - echo_dwell_ns`` (both stamps on its own clock,
the dwell on ours; no clock sync needed).

Decoding never raises: each rejected datagram is counted under one reason (``REASONS``) and ``None`` is
returned. Replay protection is a sliding window over seq (duplicates and seqs older than the window are
rejected), as in IPsec's anti-replay window (RFC 4303 §3.4.3)."""

from __future__ import annotations

import hmac
import math
import os
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np

MAGIC = b"WTLP"
VERSION = 3
MAX_DOF = 16  # axes a packet may carry (a 7-joint arm and a gripper fit)
_BODY = struct.Struct("<4sBBHQQQdddQQQddQQ")
TAG_LEN = 16
SIZE = _BODY.size + TAG_LEN
assert _BODY.size == 112 and SIZE == 128

FLAG_SAFE = 0x01
FLAG_BYE = 0x02
FLAG_ECHO = 0x04
FLAG_S2M = 0x08
_KNOWN_FLAGS = FLAG_SAFE | FLAG_BYE | FLAG_ECHO | FLAG_S2M

U64_MAX = (1 << 64) - 1
MIN_KEY_LEN = 16
# a random 16-byte key has < 8 distinct byte values with probability ~1e-9; all zeros or "abab..." has 1-2
MIN_KEY_DISTINCT = 8

REASONS = ("length", "magic", "version", "reserved", "bad_tag", "session", "direction", "non_finite",
           "bad_gain", "duplicate", "too_old", "stale", "dof",
           # refused by common.proto.link (authentic packets that are not fresh; see common/proto/link.py)
           "epoch", "old_epoch", "unproven", "second_peer", "late")
_ZERO_TAG = bytes(TAG_LEN)


# The two roles of a session; the packet's direction bit (FLAG_S2M) says which one sent it.
ROLES = ("master", "slave")


class Packet(NamedTuple):
    """One decoded packet (the module docstring's layout).

    A NamedTuple rather than a frozen dataclass: building one is ~4x cheaper, and it is built per packet.

    Attributes
    ----------
    session : int
        Session id (u64).
    seq : int
        Sender's sequence number (u64).
    send_ns : int
        Send time, the sender's monotonic clock (ns).
    wave : float or ndarray
        The wave, u or v of eq. (1) (sqrt(W)); with ``dof > 1`` one per axis, shape ``(dof,)``.
    integral : float or ndarray
        Its running integral up to ``send_ns`` (sqrt(W) s), per axis like ``wave``.
    sigma : float
        The sender's energy-balance gain in force (1/s).
    flags : int
        ``FLAG_SAFE``, ``FLAG_BYE``, ``FLAG_ECHO``, ``FLAG_S2M``.
    echo_seq, echo_send_ns : int
        The newest peer packet the sender had accepted: its seq and send stamp (ns, the peer's clock).
    echo_dwell_ns : int
        How long that packet had been held when this one was sent (ns).
    b : float or ndarray
        Wave impedance the wave was encoded with (N s/m), per axis like ``wave`` (eq. 1 allows a diagonal b).
    energy : float or ndarray
        The sender's running wave energy (J), per axis like ``wave``.
    epoch, echo_epoch : int
        The sender's incarnation and the peer incarnation it has accepted (u64).
    dof : int
        Number of axes (1..MAX_DOF).
    """

    session: int
    seq: int
    send_ns: int
    wave: float
    integral: float
    sigma: float
    flags: int = 0
    echo_seq: int = 0
    echo_send_ns: int = 0
    echo_dwell_ns: int = 0
    b: float = 10.0
    energy: float = 0.0
    epoch: int = 0
    echo_epoch: int = 0
    dof: int = 1

    @property
    def safe(self) -> bool:
        return bool(self.flags & FLAG_SAFE)

    @property
    def bye(self) -> bool:
        return bool(self.flags & FLAG_BYE)

    @property
    def has_echo(self) -> bool:
        return bool(self.flags & FLAG_ECHO)


class Counters(dict):
    """dict reason -> count of refused datagrams, plus ``ok`` (accepted) and ``tx`` (sent); all keys exist."""

    def __init__(self) -> None:
        super().__init__(dict.fromkeys(("ok", "tx", *REASONS), 0))

    def inc(self, reason: str, n: int = 1) -> None:
        """Count one more (or ``n`` more) under a key.

        Parameters
        ----------
        reason : str
            ``ok``, ``tx`` or one of :data:`REASONS`.
        n : int
            How many.
        """
        self[reason] = self.get(reason, 0) + n

    def as_dict(self) -> dict[str, int]:
        """A plain copy.

        Returns
        -------
        dict of str to int
        """
        return dict(self)

    def drops(self) -> int:
        """All refusals (every key but ``ok`` and ``tx``).

        Returns
        -------
        int
        """
        return sum(v for k, v in self.items() if k not in ("ok", "tx"))


class ReplayWindow:
    """Sliding anti-replay window over u64 sequence numbers (bitmap of the last ``size`` seqs).

    Parameters
    ----------
    size : int
        Window length (packets, >= 1).
    """

    __slots__ = ("size", "highest", "_bits")

    def __init__(self, size: int = 1024) -> None:
        if size < 1:
            raise ValueError("replay window size must be >= 1")
        self.size = size
        self.highest = -1  # no packet yet
        self._bits = 0  # bit i set <=> seq (highest - i) was seen

    def check(self, seq: int) -> str | None:
        """Why a seq is refused; does not update the window.

        Parameters
        ----------
        seq : int
            The packet's sequence number.

        Returns
        -------
        str or None
            ``duplicate``, ``too_old``, or None (acceptable).
        """
        if seq > self.highest:
            return None
        off = self.highest - seq
        if off >= self.size:
            return "too_old"
        return "duplicate" if (self._bits >> off) & 1 else None

    def mark(self, seq: int) -> None:
        """Record a seq as seen (call only after ``check`` returned None and the tag verified).

        Parameters
        ----------
        seq : int
            The packet's sequence number.
        """
        if seq > self.highest:
            shift = seq - self.highest
            self._bits = ((self._bits << shift) | 1) & ((1 << self.size) - 1) if shift < self.size else 1
            self.highest = seq
        else:
            self._bits |= 1 << (self.highest - seq)


def _tag(key: bytes | None, body: bytes) -> bytes:
    if key is None:
        return _ZERO_TAG
    return hmac.digest(key, body, "sha256")[:TAG_LEN]  # one-shot C path: cheaper than hmac.new()


def _u64(name: str, v: int) -> int:
    if not 0 <= v <= U64_MAX:
        raise ValueError(f"{name}={v} does not fit in u64")
    return v


def size(dof: int = 1) -> int:
    """The datagram length of a packet of ``dof`` axes (bytes): 128 + 32 per axis beyond the first.

    Parameters
    ----------
    dof : int
        Number of axes (1..MAX_DOF).

    Returns
    -------
    int
    """
    return SIZE + 32 * (dof - 1)


def _axes(name: str, v, n: int) -> np.ndarray:
    if type(v) is np.ndarray and v.shape == (n,):  # the cores' case: no copy, no broadcast
        return v
    a = np.asarray(v, dtype=float)
    if a.shape not in ((), (n,)):
        raise ValueError(f"packet {name} has shape {a.shape}, the packet has {n} axes")
    return np.broadcast_to(a, (n,))


_AXES_STRUCT: dict[int, struct.Struct] = {}


def _axes_struct(n: int) -> struct.Struct:
    """The body of an n-axis packet: the 112 fixed bytes, then 4 (n-1) f64 (cached per n)."""
    st = _AXES_STRUCT.get(n)
    if st is None:
        st = _AXES_STRUCT[n] = struct.Struct(_BODY.format + f"{4 * (n - 1)}d")
    return st


def encode(pkt: Packet, key: bytes | None) -> bytes:
    """Serialise a packet and append its tag.

    Parameters
    ----------
    pkt : Packet
        What to send; with ``dof > 1`` its wave, integral, b and energy are arrays of ``dof`` values (a
        scalar b is taken for every axis).
    key : bytes or None
        HMAC key; None: a zero tag (insecure loopback only).

    Returns
    -------
    bytes
        The datagram (:func:`size` bytes).

    Raises
    ------
    ValueError
        Unknown flag bits, a dof out of 1..MAX_DOF, an array of the wrong length, or a field out of its type's
        range.
    """
    if pkt.flags & ~_KNOWN_FLAGS & 0xFF or not 0 <= pkt.flags <= 0xFF:
        raise ValueError(f"unknown flag bits in {pkt.flags:#x}")
    n = pkt.dof
    if not 1 <= n <= MAX_DOF:
        raise ValueError(f"dof {n} is not in 1..{MAX_DOF}")
    try:  # struct range-checks every u64 (negative or >= 2**64 raises)
        if n == 1:
            body = _BODY.pack(MAGIC, VERSION, pkt.flags, n, pkt.session, pkt.seq, pkt.send_ns, pkt.wave,
                              pkt.integral, pkt.sigma, pkt.echo_seq, pkt.echo_send_ns, pkt.echo_dwell_ns,
                              pkt.b, pkt.energy, pkt.epoch, pkt.echo_epoch)
        else:
            # plain floats (numpy's per-call cost dominates at n <= 16: tolist() beats one concatenate)
            w, i, b, e = (_axes("wave", pkt.wave, n).tolist(), _axes("integral", pkt.integral, n).tolist(),
                          _axes("b", pkt.b, n).tolist(), _axes("energy", pkt.energy, n).tolist())
            body = _axes_struct(n).pack(MAGIC, VERSION, pkt.flags, n, pkt.session, pkt.seq, pkt.send_ns, w[0],
                                        i[0], pkt.sigma, pkt.echo_seq, pkt.echo_send_ns, pkt.echo_dwell_ns,
                                        b[0], e[0], pkt.epoch, pkt.echo_epoch, *w[1:], *i[1:], *b[1:], *e[1:])
    except struct.error as e:
        raise ValueError(f"packet field out of range: {e} ({pkt})") from None
    return body + _tag(key, body)


def _parse(data: object, key: bytes | None, session: int | None, s2m: bool | None,
           dof: int | None = None) -> Packet | str:
    """Packet, or the reason it was refused. Stateless (no replay check)."""
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) < SIZE:
        return "length"
    if dof is not None and len(data) != size(dof):
        # Not our length. Junk of any length stays "length", as it was before packets had axes; only a
        # well-formed, authentic packet of another n is a peer with other axes ("dof").
        return "dof" if isinstance(_parse(data, key, session, s2m), Packet) else "length"
    data = bytes(data)
    if data[:4] != MAGIC:
        return "magic"
    _, ver, flags, n, sess, seq, send_ns, wave, integ, sigma, eseq, esend, edwell, b, energy, \
        epoch, eepoch = _BODY.unpack_from(data)
    if ver != VERSION:
        return "version"
    if flags & ~_KNOWN_FLAGS or not 1 <= n <= MAX_DOF:
        return "reserved"
    end = len(data) - TAG_LEN
    if end != _BODY.size + 32 * (n - 1):
        return "length"
    # Authenticate before trusting any field for anything but framing.
    if not hmac.compare_digest(_tag(key, data[:end]), data[end:]):
        return "bad_tag"
    if session is not None and sess != session:
        return "session"
    if s2m is not None and bool(flags & FLAG_S2M) != s2m:
        return "direction"
    if dof is not None and n != dof:
        return "dof"  # authentic, but a peer with another number of axes: refused and reported
    if not (math.isfinite(wave) and math.isfinite(integ) and math.isfinite(sigma) and math.isfinite(energy)
            and math.isfinite(b)):
        return "non_finite"
    if not (b > 0 and sigma >= 0):
        return "bad_gain"  # a b <= 0 would make every decoded force 0/0; a negative sigma is not a gain
    if n > 1:
        # plain floats for the checks, then one array: numpy's per-call cost dominates at n <= 16 (the
        # numpy version of this block took 3x the whole n = 1 parse)
        m = n - 1
        r = _axes_struct(n).unpack_from(data)[-4 * m:]  # the further axes: the 4 m f64 after the fixed body
        if not all(map(math.isfinite, r)):
            return "non_finite"
        if not min(r[2 * m:3 * m]) > 0:
            return "bad_gain"
        wave, integ, b, energy = np.array((wave, *r[:m], integ, *r[m:2 * m], b, *r[2 * m:3 * m], energy,
                                           *r[3 * m:])).reshape(4, n)  # views of one array: rows of (4, n)
    return Packet(sess, seq, send_ns, wave, integ, sigma, flags, eseq, esend, edwell, b, energy, epoch, eepoch, n)


def classify(data: object, key: bytes | None, session: int | None = None,
             window: ReplayWindow | None = None, s2m: bool | None = None, dof: int | None = None) -> Packet | str:
    """The decoded packet, or the name of the reason it is refused. Never raises.

    Parameters
    ----------
    data : object
        The datagram (bytes-like; anything else is refused as ``length``).
    key : bytes or None
        HMAC key; None accepts only untagged (all-zero tag) packets, so a keyed and an unkeyed side never
        talk to each other by accident.
    session : int, optional
        The session id expected (None: any).
    window : ReplayWindow, optional
        With it, duplicates and too-old seqs are refused and accepted seqs are marked.
    s2m : bool, optional
        The direction bit the receiver expects (None: do not check).
    dof : int, optional
        The number of axes the receiver has (None: any); another is refused as ``dof``.

    Returns
    -------
    Packet or str
        The packet, or one of :data:`REASONS`.
    """
    try:
        res = _parse(data, key, session, s2m, dof)
        if not isinstance(res, str) and window is not None:
            why = window.check(res.seq)
            if why is not None:
                return why
            window.mark(res.seq)
        return res
    except Exception:  # noqa: BLE001 -- belt and braces: nothing may escape into the control loop
        return "length"


class Codec:
    """Encoder/decoder bound to one session, key and direction, with its replay window and counters.

    Parameters
    ----------
    session : int
        Session id (u64).
    key : bytes or None
        HMAC key (>= ``MIN_KEY_LEN`` bytes); None is refused unless ``insecure`` (loopback tests and demos
        only).
    insecure : bool
        Allow ``key=None``.
    window : int
        Replay window (packets).
    s2m : bool, optional
        The direction bit this side *receives* (None: do not check).
    """

    def __init__(self, session: int, key: bytes | None, *, insecure: bool = False, window: int = 1024,
                 s2m: bool | None = None):
        if key is None and not insecure:
            raise ValueError("a packet key is required (pass insecure=True to run unauthenticated)")
        if key is not None and len(key) < MIN_KEY_LEN:
            raise ValueError(f"packet key must be at least {MIN_KEY_LEN} bytes")
        self.session = _u64("session", session)
        self.key = key
        self.s2m = s2m
        self.window = ReplayWindow(window)
        self.counters = Counters()

    def encode(self, pkt: Packet) -> bytes:
        """Encode a packet with this codec's key and count it as sent.

        Parameters
        ----------
        pkt : Packet
            What to send.

        Returns
        -------
        bytes
            The datagram.
        """
        out = encode(pkt, self.key)
        self.counters.inc("tx")
        return out


def load_key(path: str | os.PathLike | None = None, env: str = "TELEOP_KEY") -> bytes:
    """The HMAC key from a key file or else the environment.

    Parameters
    ----------
    path : str or os.PathLike, optional
        File holding the key as hex (e.g. ``openssl rand -hex 32``), mode 600.
    env : str
        Environment variable holding the key as hex when no file is given.

    Returns
    -------
    bytes
        The key.

    Raises
    ------
    common.errors.UserError
        Naming the source when the key is missing, not hex, too short, weak (fewer than
        ``MIN_KEY_DISTINCT`` distinct byte values: all zeros, one repeated byte), or when the key file can
        be read by others or written by anyone but its owner (``chmod 600``).
    """
    from common.errors import UserError

    if path is not None:
        p = Path(path)
        try:
            st = p.stat()
            text = p.read_text(encoding="ascii").strip()
        except (OSError, UnicodeDecodeError) as e:
            raise UserError(f"cannot read key file {p}: {e}") from None
        src = f"key file {p}"
    else:
        text = os.environ.get(env, "").strip()
        if not text:
            raise UserError(f"no packet key: give a key file or set ${env} (hex: `openssl rand -hex 32`)")
        src = f"${env}"
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise UserError(f"{src} must hold the key as hex") from None
    if len(key) < MIN_KEY_LEN:
        raise UserError(f"{src}: key too short ({len(key)} bytes, need >= {MIN_KEY_LEN})")
    if len(set(key)) < MIN_KEY_DISTINCT:
        raise UserError(f"{src}: weak key ({len(set(key))} distinct byte values, e.g. all zeros): make one with "
                        "`openssl rand -hex 32`")
    if path is not None:
        import stat as _stat

        if _stat.S_ISREG(st.st_mode) and st.st_mode & (_stat.S_IROTH | _stat.S_IWOTH | _stat.S_IWGRP):
            who = "readable by others" if st.st_mode & _stat.S_IROTH else "writable by others than its owner"
            raise UserError(f"{src} is {who} (mode {_stat.S_IMODE(st.st_mode):04o}): chmod 600 {p}")
    return key
