"""An external device process over Zenoh: :class:`ZenohDevice` (the daemon's side, a
:class:`~common.science.device.Device`) and :class:`DeviceServer` (the device's side, for Python drivers and
``teleop device``).

Key expressions (``<session>`` the daemon's session name, ``<role>`` ``master`` or ``slave``)::

    teleop/<session>/device/<role>/state    the device publishes  waveteleop/msg/DeviceState   (CDR)
    teleop/<session>/device/<role>/command  the daemon publishes  waveteleop/msg/DeviceCommand (CDR)

Both are CDR-encoded ROS 2 messages (common.wire.devicemsg has the schemas), so a device may be written in any
language with a Zenoh binding, or be a ROS 2 node behind ``zenoh-bridge-ros2dds``.

Behaviour:

- ``read(now_ns)`` drains the subscriber without blocking; the newest valid sample wins and is stamped with
  ``now_ns`` of the read that received it (the daemon's monotonic clock: the device's own ``t_ns`` is on
  another clock, kept in ``device_t_ns`` for diagnostics). When the device stops publishing, ``read`` keeps
  returning the last sample with its old stamp, so the core's watchdog times it out. None until the first.
- ``command(now_ns, force, damping)`` publishes one command (damping broadcast to every axis); the
  ``safe`` bit is the state the core last gave ``set_safe`` -- set (the device holds) until the first
  ``set_safe(now, False)``. ``set_safe(now, True)`` publishes a command at once, so a device brakes
  without waiting for the next tick.
- Bad messages (``header``, ``length``, ``dof``, ``value``: common.wire.devicemsg) are counted in
  ``counters`` and dropped; nothing on the hot path raises.

The device link has its own Zenoh session, apart from the control link's: a device on the robot's host
must not be reachable from the network the teleoperation crosses, and its link must not share a tx queue
with the packets. Default endpoints: the daemon listens on loopback tcp, port 7460 (master) / 7461
(slave), and the device connects there (TCP on loopback: reliable, no declaration can be lost; measured in
bench/bench_device.py). The session settings (scouting off, lease, retry, real-time queue) are the
control link's, built by :func:`common.io.transport.build_zenoh_config`.
"""

from __future__ import annotations

import os
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import UserError
from common.io.transport import TransportConfig, build_zenoh_config
from common.science.device import DeviceState
from common.wire.devicemsg import (
    REASONS,
    CommandMsg,
    as_axes,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
)
from common.wire.packet import MAX_DOF, ROLES

DEFAULT_PORTS = {"master": 7460, "slave": 7461}  # beside Zenoh's 7447 and the echo's 7450
_NO_SETPOINT = np.zeros(0)  # a command's empty x_ref / xdot_ref (the master's: its force has no set-point)


def device_keys(session: str, role: str) -> dict[str, str]:
    """The device link's key expressions: ``{"state": ..., "command": ...}``."""
    base = f"teleop/{session}/device/{role}"
    return {"state": f"{base}/state", "command": f"{base}/command"}


@dataclass(frozen=True)
class DeviceLinkConfig:
    """Where a daemon finds its external device (and the device its daemon).

    Parameters
    ----------
    session : str
        Key expressions ``teleop/<session>/device/<role>/...`` (the daemon's session name).
    role : str
        ``master`` or ``slave``: whose device.
    dof : int
        Number of axes (1..MAX_DOF); a message with another number is refused (``dof``).
    listen, connect : tuple of str
        Zenoh endpoints. Both empty: the daemon's side listens on ``tcp/127.0.0.1:<7460 master | 7461
        slave>`` and the device's side connects there (:meth:`endpoints`).
    lease_ms : int
        Zenoh lease (ms): a hung peer's session is closed after about its own lease.
    ring : int
        Samples held between two reads (the newest wins; a ring that overflows drops the oldest).
    rt_queue : int
        Zenoh's real-time tx queue (see TransportConfig: DROP + express loses samples with the default 2).
    zenoh_config : Path, optional
        A Zenoh JSON5 file as the base (TLS, access control, ...), as for the control link.
    """

    session: str = "default"
    role: str = field(default="slave", metadata={"choices": ROLES})
    dof: int = field(default=1, metadata={"min": 1, "max": MAX_DOF})
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_ms: int = field(default=1000, metadata={"min": 100, "max": 600_000})
    ring: int = field(default=16, metadata={"min": 1, "max": 65_536})
    rt_queue: int = field(default=16, metadata={"min": 1, "max": 256})
    zenoh_config: Path | None = None

    def __post_init__(self):
        if self.role not in ROLES:
            raise ValueError(f"role {self.role!r}: expected master or slave")
        # bounds here too (load_config checks metadata only for TOML): a daemon builds this directly
        for name in ("dof", "lease_ms", "ring", "rt_queue"):
            md = type(self).__dataclass_fields__[name].metadata
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not md["min"] <= v <= md["max"]:
                raise ValueError(f"{name} = {v!r}: expected an integer in {md['min']}..{md['max']}")
        self.transport(daemon=True)  # the endpoints and the session name, checked once by TransportConfig

    def endpoints(self, daemon: bool) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """``(listen, connect)`` for the daemon's side (``daemon=True``) or the device's.

        Parameters
        ----------
        daemon : bool
            The daemon's side (listens on the default endpoint) or the device's (connects to it).

        Returns
        -------
        tuple of (tuple of str, tuple of str)
        """
        if self.listen or self.connect:
            return self.listen, self.connect
        ep = (f"tcp/127.0.0.1:{DEFAULT_PORTS[self.role]}",)
        return (ep, ()) if daemon else ((), ep)

    def transport(self, daemon: bool) -> TransportConfig:
        """The session settings as a TransportConfig (for :func:`build_zenoh_config`)."""
        listen, connect = self.endpoints(daemon)
        return TransportConfig(session=self.session, listen=listen, connect=connect, lease_ms=self.lease_ms,
                               ring=self.ring, rt_queue=self.rt_queue, zenoh_config=self.zenoh_config)


class _Session:
    """One Zenoh session with one express publisher and one polled RingChannel subscriber."""

    def __init__(self, cfg: DeviceLinkConfig, daemon: bool, tx_key: str, rx_key: str):
        import zenoh

        tc = cfg.transport(daemon)
        zc = build_zenoh_config(tc)
        self._pid = os.getpid()
        who = "daemon" if daemon else "device"
        try:
            self.session = zenoh.open(zc)
        except Exception as e:  # noqa: BLE001 -- zenoh raises its own error types
            raise UserError(f"cannot open the device link's Zenoh session ({who}, {cfg.role}): "
                            f"{str(e).splitlines()[0]}") from None
        try:
            # as the control link's publisher (transport.py): never batch, never block the loop
            self._pub = self.session.declare_publisher(
                tx_key, priority=zenoh.Priority.REAL_TIME, congestion_control=zenoh.CongestionControl.DROP,
                express=True, reliability=zenoh.Reliability.BEST_EFFORT)
            self._sub = self.session.declare_subscriber(rx_key, zenoh.handlers.RingChannel(cfg.ring))
        except BaseException:
            self.session.close()
            raise
        self.closed = False

    def put(self, data: bytes) -> bool:
        if self.closed or os.getpid() != self._pid:
            return False
        try:
            self._pub.put(data)
        except Exception:  # noqa: BLE001 -- a transport error must not kill the control loop
            return False
        return True

    def drain(self, limit: int = 1024) -> list[bytes]:
        out: list[bytes] = []
        if self.closed or os.getpid() != self._pid:
            return out
        while len(out) < limit:
            s = self._sub.try_recv()
            if s is None:
                break
            out.append(s.payload.to_bytes())
        return out

    def links(self) -> list[str]:
        try:
            return [f"{lk.src} -> {lk.dst}" for lk in self.session.info.links()]
        except BaseException:  # noqa: BLE001 -- PanicException (lowlatency) is a BaseException
            return []

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if os.getpid() != self._pid:
            return  # a forked child must not touch the parent's session
        for ent in (self._sub, self._pub):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001
                pass
        try:
            self.session.close()  # an unclosed session hangs the process at exit
        except Exception as e:  # noqa: BLE001
            print(f"zenoh: device session close: {e}", file=sys.stderr)


def _counters() -> dict[str, int]:
    return {"rx": 0, "tx": 0, "tx_errors": 0, **{r: 0 for r in REASONS}}


class ZenohDevice:
    """The Device protocol over Zenoh: the daemon's side of an external device process (module docstring).

    Parameters
    ----------
    cfg : DeviceLinkConfig
        Session name, role, dof, endpoints.

    Attributes
    ----------
    dof : int
        Number of axes.
    counters : dict of str to int
        ``rx`` (valid states), ``tx`` / ``tx_errors`` (commands), and one per refusal reason.
    device_t_ns, device_seq : int or None
        The newest accepted state's own stamp (ns, the device's clock) and sequence number.
    """

    def __init__(self, cfg: DeviceLinkConfig):
        self.cfg = cfg
        self.dof = cfg.dof
        k = device_keys(cfg.session, cfg.role)
        self._z = _Session(cfg, True, k["command"], k["state"])
        self.counters = _counters()
        self._state: DeviceState | None = None
        self.device_t_ns: int | None = None
        self.device_seq: int | None = None
        self._seq = 0
        self._safe = True  # until the core first leaves its safe state, the device holds
        self._force = np.zeros(cfg.dof)
        self._damping = np.zeros(cfg.dof)
        self._ref = self._ref_dot = _NO_SETPOINT  # (none until a core gives one)

    def read(self, now_ns: int) -> DeviceState | None:
        """The newest sample, stamped ``now_ns`` when it arrived in this call (ns, the core's clock).

        Parameters
        ----------
        now_ns : int
            The core's monotonic time (ns).

        Returns
        -------
        DeviceState or None
            None until a first valid sample; afterwards the newest (with its arrival stamp).
        """
        newest = None
        for data in self._z.drain():
            m, why = decode_state(data, self.dof)
            if m is None:
                self.counters[why] += 1
                continue
            self.counters["rx"] += 1
            newest = m  # arrival order: the ring delivers in order, and on tcp/ nothing is reordered
        if newest is not None:
            d = self.dof
            self._state = DeviceState(as_axes(newest.x, d), as_axes(newest.xdot, d), as_axes(newest.f_ext, d),
                                      int(now_ns))
            self.device_t_ns, self.device_seq = newest.t_ns, newest.seq
        return self._state

    def _publish(self, now_ns: int) -> bool:
        self._seq += 1
        try:
            data = encode_command(int(now_ns), self._seq, self._safe, self._force, self._damping, self._ref,
                                  self._ref_dot)
        except (struct.error, ValueError, TypeError, OverflowError):
            self.counters["tx_errors"] += 1  # e.g. a negative now_ns: refuse, do not raise into the loop
            return False
        ok = self._z.put(data)
        self.counters["tx" if ok else "tx_errors"] += 1
        return ok

    def command(self, now_ns: int, force, damping=0.0, setpoint=None) -> None:
        """Publish ``force - damping * xdot`` for the device to apply until the next command.

        Parameters
        ----------
        now_ns : int
            The core's monotonic time (ns).
        force : float or ndarray
            Force per axis (N).
        damping : float or ndarray
            Damping (N s/m), per axis or one for all.
        setpoint : (x_ref, xdot_ref), optional
            What the force tracks (m, m/s per axis: the message's ``x_ref``, ``xdot_ref``); None: none sent.
        """
        try:
            self._force = np.broadcast_to(np.asarray(force, dtype=float), (self.dof,))
            self._damping = np.broadcast_to(np.asarray(damping, dtype=float), (self.dof,))
            if setpoint is None:
                self._ref = self._ref_dot = _NO_SETPOINT
            else:
                self._ref = np.broadcast_to(np.asarray(setpoint[0], dtype=float), (self.dof,))
                self._ref_dot = np.broadcast_to(np.asarray(setpoint[1], dtype=float), (self.dof,))
        except (ValueError, TypeError, IndexError):
            self.counters["tx_errors"] += 1  # a wrong shape is a bug upstream; the loop must go on
            return
        self._publish(now_ns)

    def set_safe(self, now_ns: int, safe: bool) -> None:
        """The core's watchdog state; entering it publishes a holding command at once.

        Parameters
        ----------
        now_ns : int
            The core's monotonic time (ns).
        safe : bool
            True: the core entered its safe state (the device holds); False: it left it.
        """
        self._safe = bool(safe)
        if self._safe:
            self._publish(now_ns)

    def links(self) -> list[str]:
        """Open Zenoh links as ``src -> dst`` strings (diagnostics)."""
        return self._z.links()

    def close(self) -> None:
        """Close the session (idempotent)."""
        self._z.close()

    def __enter__(self) -> ZenohDevice:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DeviceServer:
    """The device's side of the link: polls the daemon's commands, publishes the device's states.

    Parameters
    ----------
    cfg : DeviceLinkConfig
        The same session, role and dof as the daemon's; endpoints: by default it connects to the
        daemon's default listener.

    Attributes
    ----------
    counters : dict of str to int
        ``rx`` (valid commands), ``tx`` / ``tx_errors`` (states), one per refusal reason.
    """

    def __init__(self, cfg: DeviceLinkConfig):
        self.cfg = cfg
        self.dof = cfg.dof
        k = device_keys(cfg.session, cfg.role)
        self._z = _Session(cfg, False, k["state"], k["command"])
        self.counters = _counters()
        self._seq = 0

    def poll_command(self) -> CommandMsg | None:
        """The newest valid command received since the last poll (None: none new)."""
        newest = None
        for data in self._z.drain():
            m, why = decode_command(data, self.dof)
            if m is None:
                self.counters[why] += 1
                continue
            self.counters["rx"] += 1
            newest = m
        return newest

    def publish_state(self, t_ns: int, x, xdot, f_ext) -> bool:
        """Publish one state.

        Parameters
        ----------
        t_ns : int
            When it was sampled (ns, this process's clock).
        x, xdot, f_ext : float or ndarray
            Position (m), velocity (m/s), external force (N; NaN: not measured).

        Returns
        -------
        bool
            False (counted) if Zenoh refused it.
        """
        self._seq += 1
        ok = self._z.put(encode_state(int(t_ns), self._seq, x, xdot, f_ext))
        self.counters["tx" if ok else "tx_errors"] += 1
        return ok

    def links(self) -> list[str]:
        """Open Zenoh links (diagnostics)."""
        return self._z.links()

    def close(self) -> None:
        """Close the session (idempotent)."""
        self._z.close()

    def __enter__(self) -> DeviceServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
