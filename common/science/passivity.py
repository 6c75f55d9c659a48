"""Per-direction time-domain passivity observer and controller for a wave channel (Hannaford & Ryu
2002, "Time-domain passivity control of haptic interfaces"; in the wave domain after Ryu, Preusche et al.).

A wave w carries power w^2/2 one way (common.science.wave: P = (u^2 - v^2)/2 = F xdot at each port). A delayed,
jittered, lossy channel is passive in one direction iff the receiver never *uses* more wave energy than
the sender has *put in*:

    E_in(t)  = 1/2 integral w_sent^2 dt    (sender's running total, carried in every packet; J)
    E_out(t) = 1/2 integral w_used^2 dt    (receiver's running total of what it applied; J)
    W(t)     = E_in(held packet) - E_out(t) >= 0

With a constant delay and no correction W = 0 exactly. Holding a packet for a second tick (the delay
grew), or eq. (5) adding sigma*Delta, spends energy that was never sent: W goes negative -- the channel
generates energy. Skipped packets (the delay shrank) or loss leave credit.

The observer reports the deficit ``generated = max(0, -min_t W)`` (J). The controller (``pc=True``)
clips the used wave so W never drops below ``-SLACK_J``: it dissipates exactly the observed active
energy, an adaptive damping in the wave domain. Both are pure elementwise functions serving the live
scalar loop and the vectorised simulator.
"""

from __future__ import annotations

import numpy as np

# Below this the balance is rounding noise of the running sums (1e-9 J, far below any physical energy
# of a 1 kHz haptic loop: 1 N at 1 mm/s for 1 ms is 1e-6 J).
SLACK_J = 1e-9


def passivity_step(wave_used, energy_rx, energy_used, dt, pc=False):
    """One receive tick of the observer, and of the controller where ``pc``.

    Parameters
    ----------
    wave_used : float or ndarray
        The wave about to be applied, after eq. (5) (sqrt(W)).
    energy_rx : float or ndarray
        The sender's running wave energy carried by the held packet (J).
    energy_used : float or ndarray
        This receiver's running energy up to the previous tick (J).
    dt : float
        Tick period (s).
    pc : bool or ndarray of bool
        Clip the wave so this direction stays passive (per element for a batch).

    Returns
    -------
    wave_out : float or ndarray
        The wave applied (sqrt(W)).
    energy_used_new : float or ndarray
        The running energy used including this tick (J).
    balance : float or ndarray
        ``energy_rx - energy_used_new`` (J); negative: the channel generated energy.
    """
    want = energy_used + 0.5 * wave_used * wave_used * dt
    if pc is not False and np.any(pc):  # the scalar live loop with pc off skips the numpy call
        avail = np.maximum(energy_rx - energy_used + SLACK_J, 0.0)
        # largest |w| with w^2 dt / 2 <= avail, same sign as the wanted wave
        cap = np.sqrt(2.0 * avail / dt)
        clip = (want > energy_rx + SLACK_J) & np.asarray(pc, bool)
        wave_out = np.where(clip, np.clip(wave_used, -cap, cap), wave_used)
        new = energy_used + 0.5 * wave_out * wave_out * dt
    else:
        wave_out, new = wave_used, want
    return wave_out, new, energy_rx - new


class GenerationGuard:
    """The observer's running deficit for one direction: ``update(balance)`` -> generated energy so far (J),
    the largest excursion of W below zero."""

    def __init__(self) -> None:
        self.generated = 0.0

    def update(self, balance: float) -> float:
        """Take this tick's balance.

        Parameters
        ----------
        balance : float
            The observer's balance W (J).

        Returns
        -------
        float
            The energy generated so far, ``max(0, -min W)`` (J).
        """
        if -balance > self.generated:
            self.generated = -balance
        return self.generated
