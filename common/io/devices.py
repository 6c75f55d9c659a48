"""Which device a daemon's core drives (``[device]`` in its TOML): the built-in simulated plant, an external
process over Zenoh, a recorded operator, or an arm model. One builder, :func:`open_device`, so the two
daemons choose their plant the same way.

- ``kind = "sim"`` (default): :class:`~common.science.device.SimMaster` / :class:`~common.science.device.SimSlave`
  with the ``[control]`` plant, operator and wall (the core's own default).
- ``kind = "zenoh"``: :class:`~common.io.zdevice.ZenohDevice`, a separate Zenoh session on which an external
  process (``teleop device``, a driver in any language, a ROS 2 node through the Zenoh bridge) publishes
  ``teleop/<session>/device/<role>/state`` and takes ``.../command`` (``[device.zenoh]``: endpoints, lease).
- ``kind = "replay"`` (master only): :class:`~common.io.replaydevice.ReplayMaster` replays the operator of a
  recorded master log (``replay_log``, ``replay_mode = "force"`` or ``"motion"``).
- ``kind = "arm"`` (slave only): ``common.science.arm.PlanarArm``, an n-joint planar arm in task space
  (``dof`` 2 or 3), against the ``[control]`` wall.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.errors import UserError
from common.science.device import Device

KINDS = ("sim", "zenoh", "replay", "arm")


@dataclass(frozen=True)
class DeviceConfig:
    """``[device]``.

    Parameters
    ----------
    kind : str
        ``sim``, ``zenoh``, ``replay`` (master) or ``arm`` (slave).
    listen, connect : tuple of str
        ``zenoh``: the device session's endpoints (both empty: the daemon listens on
        ``tcp/127.0.0.1:7460`` (master) or ``7461`` (slave) and the device connects there).
    lease_ms : int
        ``zenoh``: the device session's lease (ms).
    replay_log : Path, optional
        ``replay``: the master log whose operator is replayed.
    replay_mode : str
        ``replay``: ``force`` (the recorded hand force drives a simulated master) or ``motion`` (the recorded
        motion is played back).
    """

    kind: str = field(default="sim", metadata={"choices": KINDS})
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_ms: int = field(default=1000, metadata={"min": 100, "max": 600_000})
    replay_log: Path | None = None
    replay_mode: str = field(default="force", metadata={"choices": ("force", "motion")})

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"device.kind must be one of {', '.join(KINDS)}, not {self.kind!r}")
        if self.kind == "replay" and self.replay_log is None:
            raise ValueError("device.kind = replay needs device.replay_log (a master's MCAP log)")


def open_device(cfg: DeviceConfig, role: str, session: str, control) -> Device | None:
    """The device of a daemon's core.

    Parameters
    ----------
    cfg : DeviceConfig
        ``[device]``.
    role : str
        ``master`` or ``slave``.
    session : str
        The daemon's session name (the zenoh device's key expressions).
    control : PortParams
        The daemon's ``[control]`` (dof, rate, plant; the slave's wall).

    Returns
    -------
    Device or None
        None for ``sim``: the core builds its own simulated plant from ``control``.

    Raises
    ------
    UserError
        A kind the role cannot use, or a device that cannot be opened (one line).
    """
    dt = 1.0 / control.rate_hz
    if cfg.kind == "sim":
        return None
    if cfg.kind == "zenoh":
        from common.io.zdevice import DeviceLinkConfig, ZenohDevice

        try:
            return ZenohDevice(DeviceLinkConfig(session=session, role=role, dof=control.dof, listen=cfg.listen,
                                                connect=cfg.connect, lease_ms=cfg.lease_ms))
        except (ValueError, OSError) as e:
            raise UserError(f"device: cannot open the Zenoh device session: {e}") from None
        except Exception as e:  # noqa: BLE001 -- zenoh raises its own ZError for a bad or busy endpoint
            raise UserError(f"device: cannot open the Zenoh device session: {e}") from None
    if cfg.kind == "replay":
        if role != "master":
            raise UserError("device.kind = replay replays an operator: a master's device, not the slave's")
        from common.io.replaydevice import ReplayMaster

        return ReplayMaster(cfg.replay_log, cfg.replay_mode, dt=dt, plant=control.plant, dof=control.dof)
    # arm
    if role != "slave":
        raise UserError("device.kind = arm is a robot: the slave's device, not the master's")
    from common.science.arm import ArmParams, PlanarArm

    try:
        return PlanarArm(ArmParams.default(control.dof), control.wall, dt, normal=control.wall_normal)
    except ValueError as e:
        raise UserError(f"device: {e}") from None
