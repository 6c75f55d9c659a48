"""The device link's two messages, CDR-encoded ROS 2 messages (so the Zenoh-ROS 2 bridge, or any language
with a CDR library, can speak them): a device publishes ``DeviceState``, the daemon ``DeviceCommand``.

::

    waveteleop/msg/DeviceState                  waveteleop/msg/DeviceCommand
    uint64 t_ns      # [ns] device's clock      uint64 t_ns       # [ns] daemon's monotonic clock
    uint32 seq       # +1 per message           uint32 seq        # +1 per message
    float64[] x      # [m]   one per axis       uint8 safe        # 1: hold (zero force + brake)
    float64[] xdot   # [m/s]                    float64[] force   # [N]     one per axis
    float64[] f_ext  # [N] NaN: not measured    float64[] damping # [N s/m] dof, 1 (all axes) or 0 values
                                                float64[] x_ref   # [m]   the set-point: dof or 0 values
                                                float64[] xdot_ref # [m/s] its velocity: as x_ref

Encoding (OMG CDR v1, what ROS 2's rmw layers write): the 4-byte encapsulation header ``00 01 00 00``
(CDR little-endian, options 0), then the fields in order, each primitive aligned to its size and a sequence
as a ``uint32`` element count (aligned to 4) followed by the elements (aligned to 8 for float64, only when
there are any: Fast-CDR and ``mcap_ros2`` skip the padding of an empty sequence). Alignment is relative to
the first byte after the header.

Decoding never raises: :func:`decode_state` / :func:`decode_command` return ``(msg, None)`` or ``(None,
reason)`` with reason one of :data:`REASONS` -- ``header`` (not CDR little-endian), ``length`` (truncated,
a count beyond :data:`MAX_LEN`, or more than 3 trailing bytes: writers may pad the end to 4 bytes, nothing
else may follow), ``dof`` (an array of another length than the receiver's axes), ``value`` (non-finite
positions/velocities/forces, negative damping, safe not 0/1; ``f_ext`` may be NaN -- a device that cannot
measure its external force says so -- but not infinite).

The command's set-point (``x_ref``, ``xdot_ref``): what the core's force tracks, for a device that renders
it itself (the slave's wave-commanded position and velocity: its force is the PD ``kp (x_ref - x) + kd
(xdot_ref - xdot)``, which a robot's own impedance controller can close at its rate); empty when the core
has none (the master: its force is the wave port's).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

CDR_LE = b"\x00\x01\x00\x00"
MAX_LEN = 64  # elements per sequence a decoder accepts: bounds the work a hostile datagram can cause
REASONS = ("header", "length", "dof", "value")

STATE_TYPE = "waveteleop/msg/DeviceState"
COMMAND_TYPE = "waveteleop/msg/DeviceCommand"
STATE_FIELDS: tuple[tuple[str, str], ...] = (
    ("t_ns", "uint64"), ("seq", "uint32"), ("x", "float64[]"), ("xdot", "float64[]"), ("f_ext", "float64[]"))
COMMAND_FIELDS: tuple[tuple[str, str], ...] = (
    ("t_ns", "uint64"), ("seq", "uint32"), ("safe", "uint8"), ("force", "float64[]"), ("damping", "float64[]"),
    ("x_ref", "float64[]"), ("xdot_ref", "float64[]"))

# ros2msg schema texts (what an MCAP channel or a ROS 2 package's .msg file holds), units as comments
STATE_MSG = """\
uint64 t_ns  # [ns] when the device sampled this (its own clock; the daemon stamps arrival on its own)
uint32 seq  # +1 per message (wraps)
float64[] x  # [m] position, one per axis
float64[] xdot  # [m/s] velocity, one per axis
float64[] f_ext  # [N] external force (operator's hand / environment), NaN where not measured
"""
COMMAND_MSG = """\
uint64 t_ns  # [ns] when the daemon commanded this (its monotonic clock)
uint32 seq  # +1 per message (wraps)
uint8 safe  # 1: the daemon is in its safe state: apply zero force and brake (hold)
float64[] force  # [N] force to apply besides the damping, one per axis
float64[] damping  # [N s/m] apply force - damping * xdot; dof values, 1 (every axis) or none (0)
float64[] x_ref  # [m] the set-point the force tracks (slave: kp (x_ref - x) + kd (xdot_ref - xdot)); dof or 0 values
float64[] xdot_ref  # [m/s] its velocity; as many values as x_ref
"""

_PRIM = {"uint64": ("<Q", 8), "uint32": ("<I", 4), "uint8": ("<B", 1)}
_U32 = struct.Struct("<I")


class StateMsg(NamedTuple):
    """A decoded ``DeviceState``: ``t_ns`` (ns, device clock), ``seq``, ``x`` (m), ``xdot`` (m/s), ``f_ext``
    (N) as float64 arrays."""

    t_ns: int
    seq: int
    x: np.ndarray
    xdot: np.ndarray
    f_ext: np.ndarray


class CommandMsg(NamedTuple):
    """A decoded ``DeviceCommand``: ``t_ns`` (ns, daemon clock), ``seq``, ``safe`` (0/1), ``force`` (N),
    ``damping`` (N s/m), the set-point ``x_ref`` (m) and ``xdot_ref`` (m/s; both empty: none) as float64
    arrays."""

    t_ns: int
    seq: int
    safe: int
    force: np.ndarray
    damping: np.ndarray
    x_ref: np.ndarray
    xdot_ref: np.ndarray


def _pad(off: int, a: int) -> int:
    return (-off) % a


def _encode(fields, values) -> bytes:
    out = bytearray(CDR_LE)
    off = 0  # offset after the header: CDR aligns relative to it
    for (_, typ), v in zip(fields, values):
        if typ == "float64[]":
            a = np.ascontiguousarray(v, dtype="<f8").reshape(-1)
            p = _pad(off, 4)
            out += b"\x00" * p + _U32.pack(a.size)
            off += p + 4
            if a.size:
                p = _pad(off, 8)
                out += b"\x00" * p + a.tobytes()
                off += p + 8 * a.size
        else:
            fmt, size = _PRIM[typ]
            p = _pad(off, size)
            out += b"\x00" * p + struct.pack(fmt, v)
            off += p + size
    return bytes(out)


def _decode(fields, data) -> tuple[list | None, str | None]:
    # bytes-like only: bytes(12345) would be 12345 zero bytes, not an error
    if not isinstance(data, (bytes, bytearray, memoryview)):
        return None, "length"
    buf = bytes(data)
    if len(buf) < 4:
        return None, "length"
    if buf[:2] != CDR_LE[:2]:  # the options (bytes 2-3) are ignored, as ROS 2 readers do
        return None, "header"
    body = memoryview(buf)[4:]
    n, off, out = len(body), 0, []
    for _, typ in fields:
        if typ == "float64[]":
            off += _pad(off, 4)
            if off + 4 > n:
                return None, "length"
            k = _U32.unpack_from(body, off)[0]
            off += 4
            if k > MAX_LEN:
                return None, "length"
            if k:
                off += _pad(off, 8)
            if off + 8 * k > n:
                return None, "length"
            out.append(np.frombuffer(body, "<f8", k, off).astype(float))  # a copy, native order
            off += 8 * k
        else:
            fmt, size = _PRIM[typ]
            off += _pad(off, size)
            if off + size > n:
                return None, "length"
            out.append(struct.unpack_from(fmt, body, off)[0])
            off += size
    if n - off > 3:
        return None, "length"
    return out, None


def encode_state(t_ns: int, seq: int, x, xdot, f_ext) -> bytes:
    """A ``DeviceState`` message.

    Parameters
    ----------
    t_ns : int
        When the device sampled it (ns, 0..2^64-1).
    seq : int
        Sequence number (taken mod 2^32).
    x, xdot, f_ext : float or array_like
        Position (m), velocity (m/s), external force (N), one value per axis.

    Returns
    -------
    bytes
        The CDR encapsulation (header + body).
    """
    return _encode(STATE_FIELDS, (t_ns, seq & 0xFFFFFFFF, x, xdot, f_ext))


def encode_command(t_ns: int, seq: int, safe: bool, force, damping, x_ref=(), xdot_ref=()) -> bytes:
    """A ``DeviceCommand`` message.

    Parameters
    ----------
    t_ns : int
        When it was commanded (ns).
    seq : int
        Sequence number (taken mod 2^32).
    safe : bool
        The daemon's safe state (the device holds).
    force : float or array_like
        Force per axis (N).
    damping : float or array_like
        Damping per axis (N s/m), or one value for every axis, or an empty array for none.
    x_ref, xdot_ref : array_like
        The set-point the force tracks (m, m/s), one value per axis each; empty (the default): none.

    Returns
    -------
    bytes
    """
    return _encode(COMMAND_FIELDS, (t_ns, seq & 0xFFFFFFFF, 1 if safe else 0, force, damping, x_ref, xdot_ref))


def decode_state(data, dof: int | None = None) -> tuple[StateMsg | None, str | None]:
    """Decode (and, with ``dof``, check) a ``DeviceState``; never raises.

    Parameters
    ----------
    data : bytes-like
        The message as received.
    dof : int, optional
        The receiver's number of axes: every array must have this length, x and xdot be finite and
        f_ext finite or NaN. None: structure only.

    Returns
    -------
    msg : StateMsg or None
    reason : str or None
        Why it was refused (one of :data:`REASONS`), None when accepted.
    """
    vals, why = _decode(STATE_FIELDS, data)
    if vals is None:
        return None, why
    m = StateMsg(*vals)
    if dof is not None:
        if not (m.x.size == m.xdot.size == m.f_ext.size == dof):
            return None, "dof"
        if not (np.isfinite(m.x).all() and np.isfinite(m.xdot).all() and not np.isinf(m.f_ext).any()):
            return None, "value"
    return m, None


def decode_command(data, dof: int | None = None) -> tuple[CommandMsg | None, str | None]:
    """Decode (and, with ``dof``, check) a ``DeviceCommand``; never raises.

    Parameters
    ----------
    data : bytes-like
        The message as received.
    dof : int, optional
        The device's number of axes: force must have ``dof`` values, damping ``dof``, 1 or 0, the set-point
        ``dof`` or 0 (both alike); force and set-point finite, damping finite and >= 0 (a negative damping
        would inject energy), safe 0 or 1. None: structure only.

    Returns
    -------
    msg : CommandMsg or None
    reason : str or None
    """
    vals, why = _decode(COMMAND_FIELDS, data)
    if vals is None:
        return None, why
    m = CommandMsg(*vals)
    if dof is not None:
        if m.force.size != dof or m.damping.size not in (dof, 1, 0) or m.x_ref.size not in (dof, 0) \
                or m.xdot_ref.size != m.x_ref.size:
            return None, "dof"
        if m.safe > 1 or not np.isfinite(m.force).all() or not (np.isfinite(m.damping).all()
                                                                 and (m.damping >= 0).all()) \
                or not (np.isfinite(m.x_ref).all() and np.isfinite(m.xdot_ref).all()):
            return None, "value"
    return m, None


def damping_of(msg: CommandMsg, dof: int):
    """A checked command's damping as the Device protocol takes it (N s/m): a float for one axis or one
    value, an array ``(dof,)`` else; 0.0 when the message carries none."""
    d = msg.damping
    if d.size == 0:
        return 0.0
    if d.size == 1 or dof == 1:
        v = float(d[0])
        return v if dof == 1 else np.full(dof, v)
    return d


def as_axes(v: np.ndarray, dof: int):
    """An array of ``dof`` values as the Device protocol's shape: a float for one axis, else the array."""
    return float(v[0]) if dof == 1 else v

