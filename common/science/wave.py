"""Wave transform, paper eq. (1): u = (b*xdot + F)/sqrt(2b), v = (b*xdot - F)/sqrt(2b).

Sign convention (one for both ends). ``u`` travels master -> slave, ``v`` slave -> master. At each
port, ``F * xdot`` is the power flowing *into the channel* at the master and *out of the channel* at
the slave, with ``F`` the force the port exerts on its side of the line:

    P_m = F_m * xdot_m   = (u_m**2 - v_m**2) / 2      (power the master puts into the channel)
    P_s = F_s * xdot_sd  = (u_s**2 - v_s**2) / 2      (power the channel delivers to the slave)

so the energy stored in the channel is E(t) = integral of (P_m - P_s) dt. For a pure delay,
u_s(t) = u_m(t - T) and v_m(t) = v_s(t - T), E(t) is the energy of the waves in flight, >= 0: the
channel is passive. The identities hold sample by sample (they are algebra), so they hold for the
discrete loop too. All functions work elementwise on floats or numpy arrays (one live configuration or
a batch of thousands) and use only arithmetic and sqrt, so a batch and a single run are bit-identical.
"""

from __future__ import annotations

import numpy as np


def master_transform(xdot_m, v_m, b):
    """Master port (velocity in, force out), eq. (1) solved for F_m and u_m.

    Parameters
    ----------
    xdot_m : float or ndarray
        Master velocity (m/s).
    v_m : float or ndarray
        Wave arriving from the slave (sqrt(W)).
    b : float or ndarray
        Wave impedance (N s/m).

    Returns
    -------
    F_m : float or ndarray
        Force reflected to the operator, ``b*xdot_m - sqrt(2b)*v_m`` (N).
    u_m : float or ndarray
        Wave sent to the slave, ``sqrt(2b)*xdot_m - v_m`` (sqrt(W)).
    """
    return master_port(xdot_m, v_m, b, np.sqrt(2.0 * b))


def master_port(xdot_m, v_m, b, s):
    """:func:`master_transform` with ``s = sqrt(2b)`` precomputed (the plants' coefficients carry it, so
    the 1 kHz loop and the batch sweep take no square root per tick).

    Parameters
    ----------
    xdot_m : float or ndarray
        Master velocity (m/s).
    v_m : float or ndarray
        Wave arriving from the slave (sqrt(W)).
    b : float or ndarray
        Wave impedance (N s/m).
    s : float or ndarray
        ``sqrt(2 b)`` (sqrt(N s/m)).

    Returns
    -------
    F_m, u_m : float or ndarray
        Force reflected to the operator (N) and wave sent to the slave (sqrt(W)).
    """
    return b * xdot_m - s * v_m, s * xdot_m - v_m


def slave_transform(u_s, F_s, b):
    """Slave port (wave and force in, velocity command and wave out), eq. (1) solved for xdot and v.

    Parameters
    ----------
    u_s : float or ndarray
        Wave arriving from the master (sqrt(W)).
    F_s : float or ndarray
        Force the slave's controller exerts on the port (N).
    b : float or ndarray
        Wave impedance (N s/m).

    Returns
    -------
    xdot_sd : float or ndarray
        Commanded velocity, ``(sqrt(2b)*u_s - F_s)/b`` (m/s).
    v_s : float or ndarray
        Wave returned to the master, ``u_s - sqrt(2/b)*F_s`` (sqrt(W)).
    """
    s = np.sqrt(2.0 * b)
    return slave_port_waves(u_s, F_s, s / b, 1.0 / b, 2.0 / s)


def slave_port_waves(u_s, F_s, s_b, inv_b, two_s):
    """:func:`slave_transform` with its coefficients precomputed (the slave plant's coefficients carry them).

    Parameters
    ----------
    u_s : float or ndarray
        Wave arriving from the master (sqrt(W)).
    F_s : float or ndarray
        Force the slave's controller exerts on the port (N).
    s_b : float or ndarray
        ``sqrt(2b)/b`` (1/sqrt(N s/m)).
    inv_b : float or ndarray
        ``1/b`` (m/(N s)).
    two_s : float or ndarray
        ``2/sqrt(2b)`` (1/sqrt(N s/m)).

    Returns
    -------
    xdot_sd, v_s : float or ndarray
        Commanded velocity (m/s) and wave returned to the master (sqrt(W)).
    """
    return s_b * u_s - inv_b * F_s, u_s - two_s * F_s


def encode(xdot, F, b):
    """Eq. (1) forward: the two waves from a port's velocity and force.

    Parameters
    ----------
    xdot : float or ndarray
        Velocity (m/s).
    F : float or ndarray
        Force (N).
    b : float or ndarray
        Wave impedance (N s/m).

    Returns
    -------
    u, v : float or ndarray
        ``(b*xdot + F)/sqrt(2b)`` and ``(b*xdot - F)/sqrt(2b)`` (sqrt(W)).
    """
    s = np.sqrt(2.0 * b)
    return (b * xdot + F) / s, (b * xdot - F) / s


def decode(u, v, b):
    """Eq. (1) inverted: velocity and force from the two waves.

    Parameters
    ----------
    u, v : float or ndarray
        The waves (sqrt(W)).
    b : float or ndarray
        Wave impedance (N s/m).

    Returns
    -------
    xdot : float or ndarray
        Velocity (m/s).
    F : float or ndarray
        Force (N).
    """
    s = np.sqrt(2.0 * b)
    return s * (u + v) / (2.0 * b), s * (u - v) / 2.0


def port_power(u, v):
    """Power through a port in the direction of ``u``, equal to ``F*xdot``.

    Parameters
    ----------
    u, v : float or ndarray
        The waves (sqrt(W)).

    Returns
    -------
    float or ndarray
        ``(u^2 - v^2)/2`` (W).
    """
    return 0.5 * (u * u - v * v)
