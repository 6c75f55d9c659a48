"""Simulated plants standing in for hardware (paper Sec. IV, Fig. 1).

Operator: a force source F_h(t) (step as in the seed; ramp, sine, scripted). Master: a mass
1/(M_m s) with optional local damping/spring (the "PD" of Fig. 1) driven by F_h and the reflected
force F_m. Slave: a mass with a PD controller tracking the wave-commanded motion, against an
environment (free space or a spring-damper wall). All step functions are elementwise over numpy
arrays (or floats) and use arithmetic only, so a batch and a single run are bit-identical.

Discretisation (dt = loop period): the master integrates its velocity implicitly in the wave damping
b (the channel presents b to the master), which keeps the loop well-posed for any b*dt/M_m; the slave
solves the algebraic loop between its PD force and the wave transform exactly, then integrates
semi-implicitly (velocity first, position from the new velocity).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np

from common.science.wave import master_port, slave_port_waves


@dataclass(frozen=True)
class OperatorProfile:
    """Operator force F_h(t) in N.

    ``kind``: "step" (``amplitude`` from ``start`` s on), "ramp" (slope ``amplitude``/``period`` N/s from
    ``start`` up to ``amplitude``), "sine" (``amplitude``*sin(2 pi t/``period``) from ``start``),
    "script" (piecewise-linear through ``points`` = ((t_s, F_N), ...), held after the last point), or
    "track": a human hand, an impedance (stiffness ``kh`` N/m, damping ``bh`` N s/m) pulling the
    master towards an intended position: ``points`` = ((t_s, x_m), ...) joined by minimum-jerk moves
    (a reaching hand's profile). ``F_h = kh (r - x) + bh (r' - xdot)``: a sluggish channel (large b)
    costs the operator force instead of hiding it, which a force source would not show.

    Parameters
    ----------
    kind : str
        "step", "ramp", "sine", "script" or "track".
    amplitude : float
        Force of step, ramp and sine (N).
    start : float
        When step, ramp and sine begin (s).
    period : float
        Ramp rise time / sine period (s).
    points : tuple of (float, float)
        "script": (t, F_h) pairs (s, N); "track": (t, intended position) pairs (s, m).
    kh : float
        "track": the hand's stiffness (N/m).
    bh : float
        "track": the hand's damping (N s/m).
    """

    kind: str = "step"
    amplitude: float = 2.0
    start: float = 0.1
    period: float = 1.0
    points: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    kh: float = 200.0
    bh: float = 10.0

    @property
    def is_track(self) -> bool:
        return self.kind == "track"

    def __post_init__(self) -> None:
        if self.kind not in ("step", "ramp", "sine", "script", "track"):
            raise ValueError(f"operator.kind must be step, ramp, sine, script or track, not {self.kind!r}")
        if self.kind in ("script", "track") and not self.points:
            raise ValueError(f"operator.points must list (t_s, value) pairs for kind {self.kind!r}")
        if not (self.kh >= 0 and self.bh >= 0 and math.isfinite(self.kh + self.bh)):
            raise ValueError("operator.kh and operator.bh must be finite and >= 0")
        if self.period <= 0:
            raise ValueError("operator.period must be > 0 s")

    @cached_property
    def _points(self) -> tuple[np.ndarray, np.ndarray]:
        # built once per profile, not on every 1 kHz tick of the master core
        return (np.array([p[0] for p in self.points], dtype=float), np.array([p[1] for p in self.points], dtype=float))

    def reference(self, t):
        """"track": the intended position and velocity, minimum-jerk between points.

        A float ``t`` (the live loop, once a tick) takes a scalar path of the same formula (equal to 1e-16,
        3 us instead of 50 us of numpy calls).

        Parameters
        ----------
        t : float or array_like
            Time(s) since the operator started (s).

        Returns
        -------
        r : float or ndarray
            Intended position (m).
        rd : float or ndarray
            Intended velocity (m/s).
        """
        if isinstance(t, float):
            return self._reference_scalar(t)
        t = np.asarray(t, dtype=float)
        ts, xs = self._points
        i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 1)
        i1 = np.minimum(i + 1, len(ts) - 1)
        T = np.maximum(ts[i1] - ts[i], 1e-12)
        tau = np.clip((t - ts[i]) / T, 0.0, 1.0)
        tau = np.where(i1 == i, 1.0, tau)
        s = tau ** 3 * (10 - 15 * tau + 6 * tau * tau)
        ds = 30 * tau ** 2 * (1 - tau) ** 2 / T
        r = xs[i] + (xs[i1] - xs[i]) * s
        rd = np.where((i1 == i) | (t < ts[0]), 0.0, (xs[i1] - xs[i]) * ds)
        return r, rd

    def _reference_scalar(self, t: float) -> tuple[float, float]:
        import bisect

        ts, xs = self._points_list
        n = len(ts)
        i = min(max(bisect.bisect_right(ts, t) - 1, 0), n - 1)
        i1 = min(i + 1, n - 1)
        if i1 == i:
            return xs[i], 0.0
        T = max(ts[i1] - ts[i], 1e-12)
        tau = min(max((t - ts[i]) / T, 0.0), 1.0)
        sj = tau ** 3 * (10 - 15 * tau + 6 * tau * tau)
        ds = 30 * tau ** 2 * (1 - tau) ** 2 / T
        return xs[i] + (xs[i1] - xs[i]) * sj, (0.0 if t < ts[0] else (xs[i1] - xs[i]) * ds)

    @cached_property
    def _points_list(self) -> tuple[list[float], list[float]]:
        return [float(p[0]) for p in self.points], [float(p[1]) for p in self.points]

    def force(self, t):
        """The operator force; for "track" the hand's force with the master at rest at 0 (use :func:`hand_force`
        with the master's state).

        Parameters
        ----------
        t : float or array_like
            Time(s) since the operator started (s).

        Returns
        -------
        float or ndarray
            F_h (N).
        """
        if self.kind == "track":
            r, rd = self.reference(t)
            return self.kh * r + self.bh * rd
        t = np.asarray(t, dtype=float)
        on = t >= self.start
        if self.kind == "step":
            f = np.where(on, self.amplitude, 0.0)
        elif self.kind == "ramp":
            lo, hi = min(0.0, self.amplitude), max(0.0, self.amplitude)
            f = np.where(on, np.clip((t - self.start) * self.amplitude / self.period, lo, hi), 0.0)
        elif self.kind == "sine":
            f = np.where(on, self.amplitude * np.sin(2 * math.pi * (t - self.start) / self.period), 0.0)
        else:
            ts, fs = self._points
            f = np.interp(t, ts, fs, left=0.0, right=fs[-1])
        return f


def hand_force(r, rd, x, xdot, kh, bh):
    """The "track" operator's force on the master: ``kh (r - x) + bh (r' - xdot)``.

    Parameters
    ----------
    r, rd : float or ndarray
        Intended position (m) and velocity (m/s) (:meth:`OperatorProfile.reference`).
    x, xdot : float or ndarray
        Master position (m) and velocity (m/s).
    kh, bh : float
        The hand's stiffness (N/m) and damping (N s/m).

    Returns
    -------
    float or ndarray
        F_h (N).
    """
    return kh * (r - x) + bh * (rd - xdot)


@dataclass(frozen=True)
class PlantParams:
    """Master and slave dynamics.

    Parameters
    ----------
    m_master : float
        Master mass (kg).
    b_master : float
        Master local damping to the origin (N s/m).
    k_master : float
        Master local stiffness to the origin (N/m).
    m_slave : float
        Slave mass (kg).
    b_slave : float
        Slave viscous friction (N s/m).
    kp : float
        Slave PD stiffness tracking the wave-commanded position (N/m).
    kd : float
        Slave PD damping tracking the wave-commanded velocity (N s/m).
    """

    m_master: float = 1.0
    b_master: float = 0.0
    k_master: float = 0.0
    m_slave: float = 1.0
    b_slave: float = 0.0
    kp: float = 400.0
    kd: float = 40.0

    def __post_init__(self) -> None:
        for name in ("m_master", "m_slave"):
            if not getattr(self, name) > 0:
                raise ValueError(f"plant.{name} must be > 0 kg")
        for name in ("b_master", "k_master", "b_slave", "kp", "kd"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"plant.{name} must be finite and >= 0")


@dataclass(frozen=True)
class Wall:
    """Environment: a spring-damper wall touched for x > position. Damping acts only in contact and the wall
    only pushes (no sticking).

    Parameters
    ----------
    stiffness : float
        K_e (N/m); 0 means free space.
    damping : float
        Contact damping (N s/m).
    position : float
        Where the wall is (m).
    """

    stiffness: float = 500.0
    damping: float = 2.0
    position: float = 0.05

    def __post_init__(self) -> None:
        if not (self.stiffness >= 0 and self.damping >= 0 and math.isfinite(self.position)):
            raise ValueError("wall stiffness/damping must be >= 0 and position finite")


def wall_force(x, xdot, wall: Wall | None = None, *, stiffness=None, damping=None, position=None):
    """Force the environment exerts back on the slave (positive opposes +x).

    Parameters
    ----------
    x, xdot : float or ndarray
        Slave position (m) and velocity (m/s).
    wall : Wall, optional
        The environment; the keyword arguments override its fields (the batch passes arrays).
    stiffness, damping, position : float or ndarray, optional
        N/m, N s/m, m.

    Returns
    -------
    float or ndarray
        F_env (N), 0 out of contact.
    """
    k = wall.stiffness if stiffness is None else stiffness
    c = wall.damping if damping is None else damping
    p = wall.position if position is None else position
    pen = x - p
    return np.maximum(k * pen + c * xdot, 0.0) * (pen > 0)


class MasterCoeffs(NamedTuple):
    """Per-configuration constants of :func:`master_step`, computed once (not on the 1 kHz path).

    Attributes
    ----------
    s : float or ndarray
        ``sqrt(2b)`` (sqrt(N s/m)).
    b : float or ndarray
        Wave impedance (N s/m).
    h : float or ndarray
        ``dt/m`` (s/kg).
    g : float or ndarray
        ``1/(1 + dt*(b + c)/m)``: the implicit damping.
    k : float or ndarray
        Local stiffness (N/m).
    dt : float
        Tick period (s).
    """

    s: np.ndarray | float  # sqrt(2b)
    b: np.ndarray | float
    h: np.ndarray | float  # dt/m
    g: np.ndarray | float  # 1/(1 + dt*(b + c)/m): the implicit damping
    k: np.ndarray | float
    dt: float

    @classmethod
    def make(cls, b, dt, m, c=0.0, k=0.0) -> MasterCoeffs:
        """The coefficients of a master.

        Parameters
        ----------
        b : float or ndarray
            Wave impedance (N s/m).
        dt : float
            Tick period (s).
        m : float or ndarray
            Master mass (kg).
        c, k : float or ndarray
            Local damping (N s/m) and stiffness (N/m).

        Returns
        -------
        MasterCoeffs
        """
        b = np.asarray(b, float)
        return cls(np.sqrt(2.0 * b), b, dt / np.asarray(m, float), 1.0 / (1.0 + dt * (b + c) / m),
                   np.asarray(k, float), dt)


def master_step(x, xdot, F_h, v_m, mc: MasterCoeffs):
    """Advance the master one tick and evaluate its wave port (eq. 1, common.science.wave.master_transform).

    ``M xddot = F_h - F_m - c*xdot - k*x`` with ``F_m = b*xdot - sqrt(2b)*v_m`` taken implicitly in
    xdot, so ``F_m*xdot_new == (u_m^2 - v_m^2)/2``.

    Parameters
    ----------
    x, xdot : float or ndarray
        Master position (m) and velocity (m/s).
    F_h : float or ndarray
        Operator force (N).
    v_m : float or ndarray
        Wave used from the slave this tick (sqrt(W)).
    mc : MasterCoeffs
        The master's constants.

    Returns
    -------
    x_new, xdot_new : float or ndarray
        Position (m) and velocity (m/s) after the tick.
    F_m : float or ndarray
        Force reflected to the operator (N).
    u_m : float or ndarray
        Wave to send (sqrt(W)).
    """
    x_new, xdot_new = master_plant_step(x, xdot, F_h, mc.s * v_m, mc)
    F_m, u_m = master_port(xdot_new, v_m, mc.b, mc.s)
    return x_new, xdot_new, F_m, u_m


def master_plant_step(x, xdot, F_h, f, mc: MasterCoeffs):
    """The master mass alone: ``M xddot = F_h + f - b*xdot - c*xdot - k*x`` with the damping ``b`` (the
    commanded damping, ``mc.b``) and ``c`` taken implicitly in xdot (``mc.g``). :func:`master_step` is this
    with ``f = sqrt(2b) v_m`` followed by the wave port; a device (common.science.device.SimMaster) runs it
    on the force and damping a core commands.

    Parameters
    ----------
    x, xdot : float or ndarray
        Position (m) and velocity (m/s).
    F_h : float or ndarray
        Operator force (N).
    f : float or ndarray
        Commanded force besides the damping (N).
    mc : MasterCoeffs
        Constants made with the commanded damping as ``b``.

    Returns
    -------
    x_new, xdot_new : float or ndarray
        m, m/s.
    """
    xdot_new = (xdot + mc.h * (F_h + f - mc.k * x)) * mc.g
    return x + mc.dt * xdot_new, xdot_new


class SlaveCoeffs(NamedTuple):
    """Per-configuration constants of :func:`slave_port` / :func:`slave_step`.

    Attributes
    ----------
    ku : float or ndarray
        ``kd*sqrt(2b)/b / (1 + kd/b)`` (N/sqrt(W)).
    kv : float or ndarray
        ``kd / (1 + kd/b)`` (N s/m).
    kx : float or ndarray
        ``kp / (1 + kd/b)`` (N/m).
    s_b : float or ndarray
        ``sqrt(2b)/b``.
    inv_b : float or ndarray
        ``1/b`` (m/(N s)).
    two_s : float or ndarray
        ``2/sqrt(2b) = sqrt(2/b)``.
    h : float or ndarray
        ``dt/m_s`` (s/kg).
    c : float or ndarray
        Viscous friction (N s/m).
    dt : float
        Tick period (s).
    """

    ku: np.ndarray | float  # kd*sqrt(2b)/b / (1 + kd/b)
    kv: np.ndarray | float  # kd / (1 + kd/b)
    kx: np.ndarray | float  # kp / (1 + kd/b)
    s_b: np.ndarray | float  # sqrt(2b)/b
    inv_b: np.ndarray | float
    two_s: np.ndarray | float  # 2/sqrt(2b) = sqrt(2/b)
    h: np.ndarray | float  # dt/m_s
    c: np.ndarray | float
    dt: float

    @classmethod
    def make(cls, b, dt, m, kp, kd, c=0.0) -> SlaveCoeffs:
        """The coefficients of a slave.

        Parameters
        ----------
        b : float or ndarray
            Wave impedance (N s/m).
        dt : float
            Tick period (s).
        m : float or ndarray
            Slave mass (kg).
        kp, kd : float or ndarray
            PD gains (N/m, N s/m).
        c : float or ndarray
            Viscous friction (N s/m).

        Returns
        -------
        SlaveCoeffs
        """
        b = np.asarray(b, float)
        s = np.sqrt(2.0 * b)
        den = 1.0 + np.asarray(kd, float) / b
        return cls(kd * s / b / den, kd / den, kp / den, s / b, 1.0 / b, 2.0 / s,
                   dt / np.asarray(m, float), np.asarray(c, float), dt)


def slave_port(u_s, x_sd, x_s, xdot_s, sc: SlaveCoeffs):
    """Slave wave port closed by its PD controller: solves F_s = kp*(x_sd - x_s) + kd*(xdot_sd - xdot_s)
    together with xdot_sd = (sqrt(2b) u_s - F_s)/b (eq. 1, common.science.wave.slave_transform).

    Parameters
    ----------
    u_s : float or ndarray
        Wave used from the master this tick (sqrt(W)).
    x_sd : float or ndarray
        Commanded position (m).
    x_s, xdot_s : float or ndarray
        Slave position (m) and velocity (m/s).
    sc : SlaveCoeffs
        The slave's constants.

    Returns
    -------
    F_s : float or ndarray
        PD force on the slave (N).
    xdot_sd : float or ndarray
        Commanded velocity (m/s).
    v_s : float or ndarray
        Wave returned to the master (sqrt(W)).
    """
    F_s = sc.ku * u_s - sc.kv * xdot_s + sc.kx * (x_sd - x_s)
    xdot_sd, v_s = slave_port_waves(u_s, F_s, sc.s_b, sc.inv_b, sc.two_s)
    return F_s, xdot_sd, v_s


def slave_step(x_s, xdot_s, x_sd, F_s, xdot_sd, F_env, sc: SlaveCoeffs):
    """Integrate the slave mass under its PD force and the environment force, and the commanded position.

    Parameters
    ----------
    x_s, xdot_s : float or ndarray
        Slave position (m) and velocity (m/s).
    x_sd : float or ndarray
        Commanded position (m).
    F_s : float or ndarray
        PD force (N), from :func:`slave_port`.
    xdot_sd : float or ndarray
        Commanded velocity (m/s), from :func:`slave_port`.
    F_env : float or ndarray
        Environment force (N), from :func:`wall_force`.
    sc : SlaveCoeffs
        The slave's constants.

    Returns
    -------
    x_s_new, xdot_s_new, x_sd_new : float or ndarray
        m, m/s, m.
    """
    x_new, xdot_new = slave_plant_step(x_s, xdot_s, F_s, F_env, sc)
    return x_new, xdot_new, x_sd + sc.dt * xdot_sd


def slave_plant_step(x_s, xdot_s, F, F_env, sc: SlaveCoeffs):
    """The slave mass alone, semi-implicit: velocity first under ``F - F_env - c*xdot``, then position.

    Parameters
    ----------
    x_s, xdot_s : float or ndarray
        Position (m) and velocity (m/s).
    F : float or ndarray
        Commanded force (N).
    F_env : float or ndarray
        Environment force (N).
    sc : SlaveCoeffs
        The slave's constants (``h``, ``c``, ``dt``).

    Returns
    -------
    x_new, xdot_new : float or ndarray
        m, m/s.
    """
    xdot_new = xdot_s + sc.h * (F - F_env - sc.c * xdot_s)
    return x_s + sc.dt * xdot_new, xdot_new

