"""Performance metrics and the stability verdict.

F_err and xdot_err follow eqs. (6)-(7): the largest mismatch between a master quantity and the slave
quantity it corresponds to across the delay. We align each direction causally through the packet
actually in use: the force the master displays at tick t is compared with the slave force of the
packet it holds (sent at t - T_s2m(t)); the slave velocity at t with the master velocity of the packet
the slave holds (sent at t - T_m2s(t)). (Eq. 7 as printed compares the master's velocity with an older
slave velocity, which would count twice the delay as error.) RMS versions average the same
differences over every tick that holds a packet.

Stability is judged from physics: a run is unstable if the state diverges (a force beyond
``force_factor`` x the largest operator force + ``force_abs``, or non-finite), or if the channel
generates energy: its stored energy E(t) = integral (P_m - P_s) dt (common.wave) falls, at any time
in the run, below -(``energy_abs`` + ``energy_rel`` x the energy that passed through the two ports
over the run, integral |P_m| + |P_s| dt). A passive channel keeps E(t) >= 0; the margin admits the
bounded sample-and-hold error of a digital channel under jitter and loss (measured on the default table:
up to 9.6 % of the throughput with sigma = 0, mostly during the wall impact) while a gain that pumps
energy in reaches 15-40 %.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StabilityBounds:
    """Thresholds of the verdict (see module docstring). energy in J, forces in N."""

    energy_abs: float = 1e-3
    energy_rel: float = 0.10
    force_factor: float = 20.0
    force_abs: float = 1.0

    def force_limit(self, f_h_max):
        return self.force_factor * np.abs(f_h_max) + self.force_abs
