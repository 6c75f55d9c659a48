"""A planar n-joint arm as a force-controlled :class:`~common.science.device.Device` (a stand-in slave robot).

The arm lies in a horizontal plane (no gravity). Link ``i`` has length ``l_i`` and carries a point mass
``m_i`` at its far end; joint ``i`` has viscous friction ``c_i``. With ``s_k = q_1 + ... + q_k`` the mass
``i`` sits at

    p_i(q) = sum_{k<=i} l_k (cos s_k, sin s_k)

and the end effector is ``p_n``. Task space: ``(x, y)`` for two joints, ``(x, y, phi)`` with
``phi = s_n`` for three, so the task space has as many axes as the arm has joints and J is square.

Dynamics (Lagrange). The kinetic energy is ``T = 1/2 sum_i m_i |J_i qdot|^2`` with ``J_i = dp_i/dq``, so
``M(q) = sum_i m_i J_i^T J_i``. The Coriolis/centrifugal vector ``C(q, qdot) qdot`` -- by definition
``Mdot qdot - dT/dq``, the contraction of the Christoffel symbols of M -- is, exactly,

    h(q, qdot) = sum_i m_i J_i^T (Jdot_i qdot),   Jdot_i qdot = -sum_{k<=i} l_k sdot_k^2 (cos s_k, sin s_k):

``d/dt dT/dqdot = M qddot + sum_i m_i (Jdot_i^T J_i + J_i^T Jdot_i) qdot`` and, because
``d(J_i qdot)/dq = Jdot_i`` (second derivatives of ``p_i`` commute), ``dT/dq = sum_i m_i Jdot_i^T J_i qdot``
cancels the first term. ``Jdot_i qdot`` is the centripetal acceleration of mass ``i`` at ``qddot = 0``.
This costs O(n^2) per tick, no symbolic derivation and no differentiation of M (tests check it against
Christoffel symbols of a finite-differenced M).

Equation of motion, with the commanded task force ``F``, damping ``D`` and environment force ``F_env``
(positive opposes +x, as for :class:`~common.science.device.SimSlave`):

    M qddot + h = J^T (F - D xdot - F_env) - c qdot,   xdot = J qdot

Integration at the loop dt, semi-implicit (symplectic) Euler: the velocity first, with the dissipative
terms ``c qdot`` and ``J^T D J qdot`` taken implicitly (stable for any ``D dt / m``, as the simulated
master takes its damping), then the position from the new velocity. ``h`` and ``F_env`` are explicit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.science.device import DeviceState, plane_force, unit_direction
from common.science.plant import Wall, wall_force

# |sin q_2| below this is too close to the elbow singularity (det J = l_1 l_2 sin q_2, for n = 2 and 3)
SING_MARGIN = 0.2


@dataclass(frozen=True)
class ArmParams:
    """A planar arm.

    Parameters
    ----------
    lengths : tuple of float
        Link lengths (m), 2 or 3 links, each in (0, 5].
    masses : tuple of float
        Point mass at the far end of each link (kg), each in (0, 100].
    friction : tuple of float
        Viscous friction of each joint (N m s/rad), each in [0, 100].
    q0 : tuple of float
        Initial joint angles (rad), finite; the elbow ``q0[1]`` away from the singularity
        (``|sin q0[1]| >= SING_MARGIN``).
    """

    lengths: tuple[float, ...] = (0.4, 0.3)
    masses: tuple[float, ...] = (1.0, 1.0)
    friction: tuple[float, ...] = (0.0, 0.0)
    q0: tuple[float, ...] = (0.3, 1.4)

    def __post_init__(self) -> None:
        n = len(self.lengths)
        if n not in (2, 3):
            raise ValueError(f"arm: 2 or 3 links, not {n}")
        for name in ("masses", "friction", "q0"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"arm.{name} needs {n} values (one per link)")
        if not all(0 < v <= 5 and math.isfinite(v) for v in self.lengths):
            raise ValueError("arm.lengths must be in (0, 5] m")
        if not all(0 < v <= 100 for v in self.masses):
            raise ValueError("arm.masses must be in (0, 100] kg")
        if not all(0 <= v <= 100 for v in self.friction):
            raise ValueError("arm.friction must be in [0, 100] N m s/rad")
        if not all(math.isfinite(v) for v in self.q0):
            raise ValueError("arm.q0 must be finite (rad)")
        if abs(math.sin(self.q0[1])) < SING_MARGIN:
            raise ValueError(f"arm.q0: the elbow angle must keep |sin q2| >= {SING_MARGIN} (singularity)")

    @property
    def n(self) -> int:
        return len(self.lengths)

    @classmethod
    def default(cls, n: int = 2) -> ArmParams:
        """A reasonable arm of ``n`` links (2 or 3): 0.4/0.3(/0.1) m, 1 kg each, no friction.

        Parameters
        ----------
        n : int
            Number of joints.

        Returns
        -------
        ArmParams

        Raises
        ------
        ValueError
            ``n`` is not 2 or 3.
        """
        if n == 3:
            return cls((0.4, 0.3, 0.1), (1.0, 1.0, 0.5), (0.0, 0.0, 0.0), (0.3, 1.4, -0.8))
        if n == 2:
            return cls()
        raise ValueError(f"a planar arm has 2 joints (task space x, y) or 3 (x, y, phi), not {n}")


def _angles(q: np.ndarray) -> np.ndarray:
    return np.cumsum(q)


def forward(p: ArmParams, q) -> np.ndarray:
    """Forward kinematics: the task-space pose of the end effector.

    Parameters
    ----------
    p : ArmParams
        The arm.
    q : array_like
        Joint angles (rad), shape (n,).

    Returns
    -------
    ndarray
        ``(x, y)`` (m) for 2 joints, ``(x, y, phi)`` (m, m, rad) for 3.
    """
    s = _angles(np.asarray(q, float))
    lv = np.asarray(p.lengths)
    xy = np.array([lv @ np.cos(s), lv @ np.sin(s)])
    return xy if p.n == 2 else np.array([xy[0], xy[1], s[-1]])


def mass_jacobians(p: ArmParams, q) -> np.ndarray:
    """The Jacobians ``J_i = dp_i/dq`` of the point masses.

    Parameters
    ----------
    p : ArmParams
        The arm.
    q : array_like
        Joint angles (rad), shape (n,).

    Returns
    -------
    ndarray
        Shape (n, 2, n): ``[i, :, j]`` is the velocity of mass i per unit ``qdot_j`` (m/rad); zero for
        ``j > i``.
    """
    n = p.n
    s = _angles(np.asarray(q, float))
    lv = np.asarray(p.lengths)
    # column j of J_i: sum over links k = j..i of l_k (-sin s_k, cos s_k)
    dx, dy = -lv * np.sin(s), lv * np.cos(s)
    J = np.zeros((n, 2, n))
    for i in range(n):
        for j in range(i + 1):
            J[i, 0, j] = dx[j:i + 1].sum()
            J[i, 1, j] = dy[j:i + 1].sum()
    return J


def jacobian(p: ArmParams, q) -> np.ndarray:
    """The task Jacobian ``J = d forward / dq``.

    Parameters
    ----------
    p : ArmParams
        The arm.
    q : array_like
        Joint angles (rad).

    Returns
    -------
    ndarray
        Shape (n, n): rows x, y (m/rad) and, for 3 joints, phi (rad/rad, all ones).
    """
    Jp = mass_jacobians(p, q)[-1]
    return Jp if p.n == 2 else np.vstack([Jp, np.ones((1, 3))])


def inertia(p: ArmParams, q) -> np.ndarray:
    """The joint-space inertia ``M(q) = sum_i m_i J_i^T J_i``.

    Parameters
    ----------
    p : ArmParams
        The arm.
    q : array_like
        Joint angles (rad).

    Returns
    -------
    ndarray
        Shape (n, n), symmetric positive definite (kg m^2).
    """
    J = mass_jacobians(p, q)
    return np.einsum("i,iaj,iak->jk", np.asarray(p.masses), J, J)


def coriolis(p: ArmParams, q, qdot) -> np.ndarray:
    """The Coriolis/centrifugal torques ``h = C(q, qdot) qdot = sum_i m_i J_i^T (Jdot_i qdot)`` (module
    docstring: exactly the Christoffel-symbol contraction of M).

    Parameters
    ----------
    p : ArmParams
        The arm.
    q, qdot : array_like
        Joint angles (rad) and velocities (rad/s).

    Returns
    -------
    ndarray
        Shape (n,) (N m).
    """
    q, qdot = np.asarray(q, float), np.asarray(qdot, float)
    s, sd = _angles(q), _angles(qdot)
    lv = np.asarray(p.lengths)
    w2 = lv * sd * sd
    # centripetal acceleration of each mass at qddot = 0: running sums over its links
    ax, ay = -np.cumsum(w2 * np.cos(s)), -np.cumsum(w2 * np.sin(s))
    J = mass_jacobians(p, q)
    return np.einsum("i,iaj,ia->j", np.asarray(p.masses), J, np.stack([ax, ay], axis=1))


class PlanarArm:
    """A planar arm behind the :class:`~common.science.device.Device` protocol, in task space.

    ``read`` gives the end-effector pose relative to the initial one (so ``x`` starts at 0, like the point
    masses), ``xdot = J qdot`` and the environment's force; ``command(now, F, damping)`` applies the joint
    torques ``tau = J^T (F - damping * xdot)`` (damping implicit, module docstring) until the next command.

    Parameters
    ----------
    params : ArmParams
        The arm (its number of joints is ``dof``).
    wall : Wall
        The environment, as for :class:`~common.science.device.SimSlave`: per task axis (a box corner:
        axis i touches at ``x_i > position``; on phi a rotational spring, N m/rad) or, with ``normal``,
        one planar wall ``normal . x > position``.
    dt : float
        Tick period (s).
    normal : sequence of float, optional
        The planar wall's normal (``dof`` values; empty: the per-axis wall).

    Attributes
    ----------
    q, qdot : ndarray
        Joint angles (rad) and velocities (rad/s).
    tau : ndarray
        The joint torques of the last command, ``J^T (F - damping * xdot)`` with the end-of-tick xdot
        (N m), environment and friction excluded.
    f_task : ndarray
        The task force those torques render, ``F - damping * xdot`` (N; N m on phi).
    """

    def __init__(self, params: ArmParams, wall: Wall, dt: float, normal=()):
        if not dt > 0:
            raise ValueError("dt must be > 0 s")
        self.p = params
        self.dof = params.n
        self.wall = wall
        self.dt = dt
        self.normal = None if len(normal) == 0 else unit_direction(normal, self.dof)
        self.q = np.array(params.q0, dtype=float)
        self.qdot = np.zeros(self.dof)
        self.x0 = forward(params, self.q)
        self._c = np.asarray(params.friction, float)
        self.tau = np.zeros(self.dof)
        self.f_task = np.zeros(self.dof)
        self._f_env = None  # the environment force read() computed for the present state

    def pose(self) -> np.ndarray:
        """End-effector pose relative to the initial one (m; rad on phi)."""
        return forward(self.p, self.q) - self.x0

    def velocity(self) -> np.ndarray:
        """End-effector velocity ``J qdot`` (m/s; rad/s on phi)."""
        return jacobian(self.p, self.q) @ self.qdot

    def kinetic_energy(self) -> float:
        """``1/2 qdot^T M qdot`` (J)."""
        return 0.5 * float(self.qdot @ inertia(self.p, self.q) @ self.qdot)

    def env_force(self, x=None, xdot=None) -> np.ndarray:
        """The environment's force on the end effector now (N, positive opposes +x)."""
        x = self.pose() if x is None else x
        xdot = self.velocity() if xdot is None else xdot
        if self.normal is not None:
            return plane_force(x, xdot, self.normal, self.wall)
        return wall_force(x, xdot, self.wall)

    def read(self, now_ns: int) -> DeviceState:
        x, xdot = self.pose(), self.velocity()
        self._f_env = self.env_force(x, xdot)
        return DeviceState(x, xdot, self._f_env, now_ns)

    def command(self, now_ns: int, force, damping=0.0, setpoint=None) -> None:
        p, dt = self.p, self.dt
        F = np.broadcast_to(np.asarray(force, float), (self.dof,))
        D = np.broadcast_to(np.asarray(damping, float), (self.dof,))
        f_env = self._f_env if self._f_env is not None else self.env_force()
        self._f_env = None
        J = jacobian(p, self.q)
        M = inertia(p, self.q)
        h = coriolis(p, self.q, self.qdot)
        # (M + dt (c + J^T D J)) qdot_new = M qdot + dt (J^T (F - F_env) - h): friction and the commanded
        # damping implicit, so a stiff impedance cannot make the tick unstable
        A = M + dt * (np.diag(self._c) + J.T @ (D[:, None] * J))
        rhs = M @ self.qdot + dt * (J.T @ (F - f_env) - h)
        qd = np.linalg.solve(A, rhs)
        self.f_task = F - D * (J @ qd)
        self.tau = J.T @ self.f_task
        self.q = self.q + dt * qd
        self.qdot = qd

    def set_safe(self, now_ns: int, safe: bool) -> None:
        pass

    def close(self) -> None:
        pass
