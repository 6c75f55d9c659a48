"""Performance metrics and the stability verdict.

F_err and xdot_err follow eqs. (6)-(7): the largest mismatch between a master quantity and the slave
quantity it corresponds to across the delay. We align each direction causally through the packet
actually in use: the force the master displays at tick t is compared with the slave force of the
packet it holds (sent at t - T_s2m(t)); the slave velocity at t with the master velocity of the packet
the slave holds (sent at t - T_m2s(t)). (Eq. 7 as printed compares the master's velocity with an older
slave velocity, which would count twice the delay as error.) RMS versions average the same
differences over every tick that holds a packet.

Position tracking: ``pos_rms`` = RMS |x_s(t) - x_m(t - T(t))| with the same causal alignment (the
master position of the packet the slave holds); ``drift`` = |x_s - x_m| at the end of the run (after
the last release/rest of the task).

Stability verdict (:class:`VerdictRule`), from physics and independent of run length: the
per-direction passivity observers (common.science.passivity) give the channel's energy balance W(t) = energy
sent - energy used, both directions (J). Unstable = **sustained active power**: W falls by more than
``power_w`` (5 mW) x the time after the first ``settle_s`` (2 s, the impact transient) plus
``fluct_j`` (50 mJ) plus ``wander_k`` (3) x the balance's own wander about its straight-line trend
(the balance of a jittered hold is a bounded random process whose swing grows with the delay:
+-50 mJ at 250 ms), or **divergence** (a force beyond ``force_factor`` x the largest operator force +
``force_abs``, or non-finite). A mean rate converges as the run gets longer instead of accumulating
extremes, so a stationary run gets the same verdict at 10 s and 30 s (the old rule compared a
cumulative generated energy with 10 % of the cumulative throughput, and flipped with run length; a
count of consecutive active 1 s windows flipped too, on the random walk of a jittered balance). The
worst 1 s window is reported beside it. A run whose evaluated part spans fewer than ``min_rtts``
round trips is **inconclusive** (counted as not stable): at 650 ms one-way delay a 10 s run holds 6 round
trips after settling, and the energy exchange of a held wave at that delay is only visible over longer runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StabilityBounds:
    """Thresholds of the divergence test (see module docstring).

    Parameters
    ----------
    energy_abs : float
        Absolute energy allowance (J).
    energy_rel : float
        Energy allowance as a fraction of the energy throughput.
    force_factor : float
        A force beyond this many times the largest operator force counts as divergence.
    force_abs : float
        Plus this much (N).
    """

    energy_abs: float = 1e-3
    energy_rel: float = 0.10
    force_factor: float = 20.0
    force_abs: float = 1.0

    def force_limit(self, f_h_max):
        """The force beyond which a run has diverged.

        Parameters
        ----------
        f_h_max : float or ndarray
            The largest operator force of the run (N).

        Returns
        -------
        float or ndarray
            ``force_factor * |f_h_max| + force_abs`` (N).
        """
        return self.force_factor * np.abs(f_h_max) + self.force_abs


@dataclass(frozen=True)
class VerdictRule:
    """Passivity verdict (module docstring).

    Parameters
    ----------
    window_s : float
        Window of the reported worst-window power (s).
    power_w : float
        Sustained active power allowed after the settling time (W).
    settle_s : float
        Impact transient left out of the verdict (s).
    fluct_j : float
        Fluctuation allowance of the balance (J).
    wander_k : float
        Multiple of the balance's own wander about its trend that is allowed.
    min_rtts : float
        Round trips the evaluated part must span, else the run is inconclusive.
    """

    window_s: float = 1.0
    power_w: float = 5e-3
    settle_s: float = 2.0
    fluct_j: float = 0.05
    wander_k: float = 3.0
    min_rtts: float = 8.0


COST_KEYS = ("pos_rms", "F_rms", "xdot_rms")


def normalised_cost(m: dict, ref: dict, keys=COST_KEYS) -> np.ndarray:
    """The experiment's and the table's objective (v1): the equal-weight mean of ``pos_rms``, ``F_rms`` and
    ``xdot_rms``, each divided by the reference's (plain wave variables on the same trace and task), so the
    reference scores 1.

    Parameters
    ----------
    m : dict
        The metrics of the runs scored: key -> float or ndarray (m, N, m/s); arrays broadcast
        (configurations x ...).
    ref : dict
        The reference's metrics, the same keys (a zero is guarded, not divided by).
    keys : tuple of str
        The metrics averaged (default :data:`COST_KEYS`).

    Returns
    -------
    ndarray
        The cost (dimensionless; 1 = the reference).
    """
    parts = []
    for k in keys:
        r = np.maximum(np.asarray(ref[k], float), 1e-12)
        parts.append(np.asarray(m[k], float) / r)
    return np.mean(parts, axis=0)
