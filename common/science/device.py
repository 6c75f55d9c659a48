"""The plant interface: the one narrow protocol a core calls to sense its device and to command it.

A core (master.core, slave.core) never touches plant dynamics. Once per tick it calls, on its
:class:`Device`:

- ``command(now_ns, force, damping, setpoint=None)``: apply ``force - damping * xdot`` (N, per axis; damping
  N s/m) until the next command. Naming the damping apart lets a device render it at its own rate (a haptic
  device's local loop, a robot's impedance mode) or, as the simulator does, implicitly; the wave port's
  ``b * xdot`` term goes there, which keeps the loop well-posed for any ``b dt / m`` (common.science.plant).
  ``setpoint`` ``(x_ref, xdot_ref)`` (m, m/s), where the core has one, is what its force tracks: the slave's
  wave-commanded position and velocity, its force the PD ``kp (x_ref - x) + kd (xdot_ref - xdot)``. A device
  may close that PD itself at its own rate (a robot's impedance controller); the simulated plants ignore it.
- ``read(now_ns) -> DeviceState``: position x (m), velocity xdot (m/s) and the external force F_ext (N:
  the operator's hand on a master, the environment on a slave; NaN where the device cannot measure it),
  stamped with when it was sampled on our monotonic clock. The master reads after commanding (its wave u
  is encoded from the velocity the command produced), the slave before (its PD law needs the state).
- ``set_safe(now_ns, safe)``: the core's watchdog entered (True) or left (False) the safe state. A device
  may brake or hold; a simulated operator starts pushing when teleoperation first comes up.

A device whose own stream stops (``read`` stamps older than the watchdog timeout) puts the core in the safe
state, as a silent network peer does. Shapes: floats for one axis (``dof = 1``), arrays ``(dof,)`` else.

Implementations: :class:`SimMaster` and :class:`SimSlave` here (the built-in simulated plants: the very
step functions the batch simulator runs, so a live run and ``common.science.sim`` agree to the bit),
``common.science.arm.PlanarArm`` (an n-joint arm in task space), ``common.io.zdevice`` (an external
process over Zenoh: any language, or ROS 2 through the Zenoh bridge) and ``common.io.replaydevice`` (a
recorded operator replayed from an MCAP log).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import numpy as np

from common.science.plant import (
    MasterCoeffs,
    OperatorProfile,
    PlantParams,
    SlaveCoeffs,
    Wall,
    hand_force,
    master_plant_step,
    slave_plant_step,
    wall_force,
)


class DeviceState(NamedTuple):
    """One sample of a device.

    Attributes
    ----------
    x : float or ndarray
        Position (m), one per axis.
    xdot : float or ndarray
        Velocity (m/s).
    f_ext : float or ndarray
        External force on the device (N): the operator's hand (master) or the environment (slave); NaN where
        not measured.
    t_ns : int
        When it was sampled (ns, the core's monotonic clock).
    """

    x: float | np.ndarray
    xdot: float | np.ndarray
    f_ext: float | np.ndarray
    t_ns: int


class Device(Protocol):
    """What a core calls on its plant (module docstring)."""

    dof: int

    def read(self, now_ns: int) -> DeviceState | None:
        """The newest sample (None: none yet)."""

    def command(self, now_ns: int, force, damping=0.0, setpoint=None) -> None:
        """Apply ``force - damping * xdot`` (N) until the next command; ``setpoint`` ``(x_ref, xdot_ref)``: what
        the force tracks, if the core has one (module docstring)."""

    def set_safe(self, now_ns: int, safe: bool) -> None:
        """The core's watchdog state changed."""

    def close(self) -> None:
        """Release what the device holds (sockets, processes)."""


def zeros(dof: int):
    """The zero of a state with ``dof`` axes: 0.0 for one axis (the scalar fast path), else zeros(dof)."""
    return 0.0 if dof == 1 else np.zeros(dof)


def unit_direction(direction, dof: int) -> np.ndarray | float:
    """The operator's push direction as a unit vector of ``dof`` axes (1.0 for one axis).

    Parameters
    ----------
    direction : sequence of float
        The direction (any length > 0 norm); empty: the first axis.
    dof : int
        Number of axes.

    Returns
    -------
    float or ndarray
    """
    if dof == 1:
        return 1.0
    d = np.zeros(dof)
    if len(direction) == 0:
        d[0] = 1.0
        return d
    if len(direction) != dof:
        raise ValueError(f"operator.direction has {len(direction)} values, control.dof is {dof}")
    d = np.asarray(direction, dtype=float)
    n = float(np.linalg.norm(d))
    if not (n > 0 and math.isfinite(n)):
        raise ValueError("operator.direction must be a finite non-zero vector")
    return d / n


class SimMaster:
    """The simulated master: a mass (plus local damping/spring) under the operator's hand
    (:class:`~common.science.plant.OperatorProfile`, pushing along ``direction``) and the commanded force,
    integrated implicitly in the commanded damping (:func:`~common.science.plant.master_plant_step`).

    The operator's clock starts at the first ``set_safe(now, False)`` (teleoperation established) and
    advances one tick per ``command``.

    Parameters
    ----------
    plant : PlantParams
        m_master, b_master, k_master.
    operator : OperatorProfile
        The simulated hand.
    dt : float
        Tick period (s).
    dof : int
        Number of axes.
    direction : sequence of float
        The operator's push (or reach) direction (empty: the first axis).
    """

    def __init__(self, plant: PlantParams, operator: OperatorProfile, dt: float, dof: int = 1, direction=()):
        self.dof = dof
        self.p = plant
        self.op = operator
        self.dt = dt
        self.dir = unit_direction(direction, dof)
        self.x = zeros(dof)
        self.xdot = zeros(dof)
        self.f_h = zeros(dof)
        self.ticks: int | None = None  # operator ticks since teleoperation came up (None: not yet)
        self._mc: MasterCoeffs | None = None
        self._damping = None

    def _coeffs(self, damping) -> MasterCoeffs:
        if self._mc is None or (damping is not self._damping and not np.array_equal(damping, self._damping)):
            pl = self.p
            self._mc = MasterCoeffs.make(damping, self.dt, pl.m_master, pl.b_master, pl.k_master)
            self._damping = damping
        return self._mc

    def operator_force(self):
        """The hand's force this tick (N), from the operator's clock and the device's state."""
        if self.ticks is None:
            return zeros(self.dof)
        op, t = self.op, self.ticks * self.dt
        if op.is_track:
            r, rd = op.reference(float(t))
            if self.dof == 1:
                return float(hand_force(r, rd, self.x, self.xdot, op.kh, op.bh))
            return hand_force(r * self.dir, rd * self.dir, self.x, self.xdot, op.kh, op.bh)
        f = float(op.force(t))
        return f if self.dof == 1 else f * self.dir

    def read(self, now_ns: int) -> DeviceState:
        return DeviceState(self.x, self.xdot, self.f_h, now_ns)

    def command(self, now_ns: int, force, damping=0.0, setpoint=None) -> None:
        mc = self._coeffs(damping)
        self.f_h = self.operator_force()
        self.x, self.xdot = master_plant_step(self.x, self.xdot, self.f_h, force, mc)
        if self.dof == 1:
            self.x, self.xdot = float(self.x), float(self.xdot)
        if self.ticks is not None:
            self.ticks += 1

    def set_safe(self, now_ns: int, safe: bool) -> None:
        if not safe and self.ticks is None:
            self.ticks = 0

    def close(self) -> None:
        pass


def plane_force(x, xdot, normal: np.ndarray, wall: Wall):
    """A planar wall ``normal . x > position``: the spring-damper force along the normal, pushing only.

    Parameters
    ----------
    x, xdot : ndarray
        Position (m) and velocity (m/s) of the point touching it.
    normal : ndarray
        The wall's unit normal (pointing into the wall).
    wall : Wall
        Stiffness (N/m), damping (N s/m), position along the normal (m).

    Returns
    -------
    ndarray
        The force on the point (N), opposing penetration: ``F_env`` (positive along +normal opposes).
    """
    pen = float(normal @ x) - wall.position
    if pen <= 0:
        return np.zeros_like(x)
    mag = max(wall.stiffness * pen + wall.damping * float(normal @ xdot), 0.0)
    return mag * normal


class SimSlave:
    """The simulated slave: a mass (per axis) with viscous friction against the environment, driven by
    the commanded force (:func:`~common.science.plant.slave_plant_step`).

    Parameters
    ----------
    plant : PlantParams
        m_slave, b_slave.
    wall : Wall
        The environment: per axis (a box corner: axis i touches at ``x_i > position``) or, with ``normal``,
        one planar wall ``normal . x > position`` (couples the axes).
    dt : float
        Tick period (s).
    dof : int
        Number of axes.
    normal : sequence of float, optional
        The planar wall's normal (``dof`` values; empty: the per-axis wall).
    """

    def __init__(self, plant: PlantParams, wall: Wall, dt: float, dof: int = 1, normal=()):
        self.dof = dof
        self.wall = wall
        self.dt = dt
        self.normal = None if len(normal) == 0 else unit_direction(normal, dof)
        if self.normal is not None and dof == 1:
            self.normal = None  # one axis: a plane is the per-axis wall
        self.sc = SlaveCoeffs.make(10.0, dt, plant.m_slave, plant.kp, plant.kd, plant.b_slave)  # h, c, dt only
        self.x = zeros(dof)
        self.xdot = zeros(dof)
        # the environment force at the state (x, xdot) it was computed for: a core reads twice per tick (before
        # and after its command), and the state after one tick's command is the next tick's
        self._f_env = None
        self._env_at: tuple | None = None

    def env_force(self):
        """The environment's force on the slave now (N)."""
        if self.normal is not None:
            return plane_force(self.x, self.xdot, self.normal, self.wall)
        f = wall_force(self.x, self.xdot, self.wall)
        return float(f) if self.dof == 1 else f

    def _env_now(self):
        at = self._env_at
        if at is None or at[0] is not self.x or at[1] is not self.xdot:  # the state moved (a new object)
            self._f_env, self._env_at = self.env_force(), (self.x, self.xdot)
        return self._f_env

    def read(self, now_ns: int) -> DeviceState:
        return DeviceState(self.x, self.xdot, self._env_now(), now_ns)

    def command(self, now_ns: int, force, damping=0.0, setpoint=None) -> None:
        f = force if (type(damping) is float and damping == 0.0) else force - damping * self.xdot
        self.x, self.xdot = slave_plant_step(self.x, self.xdot, f, self._env_now(), self.sc)
        if self.dof == 1:
            self.x, self.xdot = float(self.x), float(self.xdot)

    def set_safe(self, now_ns: int, safe: bool) -> None:
        pass

    def close(self) -> None:
        pass
