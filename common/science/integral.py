"""Wave-integral transmission and energy-balance feedback (paper eqs. 4 and 5).

Every packet carries the running integral of the sent wave up to (and including) its send tick.
The receiver keeps the integral of the wave it actually used and compares the two.

Eq. (5), energy-balance monitoring after Yokokohji et al. The paper prints
``u_s = u_hat - sigma*Delta``. With ``Delta = (integral sent) - (integral used)`` that sign pushes the
used integral *away* from the sent one, so Delta grows like exp(sigma*t) (tests/common/science/test_integral.py
shows it). We implement the restoring sign: ``u_s = u_hat + sigma*Delta``, under which Delta obeys
``dDelta/dt = -sigma*Delta + (mismatch injected by the channel)`` and decays with time constant
1/sigma (sigma in 1/s).

Eq. (4), Niemeyer-Slotine wave-integral reconstruction. As printed, ``u_out = alpha*E/U`` with a
zero test on ``U`` is dimensionally loose; the filter it describes outputs a wave whose integral
follows the transmitted integral without spending more energy than was transmitted. Over one tick
``dt`` the largest passive output that moves the pending integral ``E_p`` is
``u = E_p/max(dt, E_p**2/U_p)`` (all of it when the energy budget ``U_p`` allows, otherwise the
energy-limited ``U_p/E_p``). The division is guarded by a noise margin ``eps`` instead of the exact
zero test the seed criticises: below it the output is zero.
"""

from __future__ import annotations

import numpy as np


def balance_step(wave_hat, int_received, int_used, sigma, dt, *, restoring: bool = True):
    """One tick of eq. (5) at a receiver.

    Delta compares the sender's integral with what has been used *including* this tick's raw sample, so a
    constant, lossless delay gives Delta == 0 exactly.

    Parameters
    ----------
    wave_hat : float or ndarray
        Held (newest received) wave value (sqrt(W)).
    int_received : float or ndarray
        The sender's running integral carried by that packet (sqrt(W) s).
    int_used : float or ndarray
        Integral of the used wave up to the previous tick (sqrt(W) s).
    sigma : float or ndarray
        Energy-balance gain (1/s).
    dt : float
        Tick period (s).
    restoring : bool
        The restoring sign ``u + sigma*Delta`` (default); False applies the sign as printed in the paper
        (kept only to demonstrate that it diverges).

    Returns
    -------
    wave_used : float or ndarray
        The wave to apply (sqrt(W)).
    int_used_new : float or ndarray
        The used integral including this tick (sqrt(W) s).
    delta : float or ndarray
        Delta of eq. (5) (sqrt(W) s).
    """
    delta = int_received - (int_used + wave_hat * dt)
    gain = sigma if restoring else -sigma
    used = wave_hat + gain * delta
    return used, int_used + used * dt, delta


def reconstruct(pending_int, pending_energy, dt, eps, alpha=1.0):
    """Eq. (4) with a noise margin: passive wave output that works off a pending integral.

    Parameters
    ----------
    pending_int : float or ndarray
        Transmitted integral not yet output (sqrt(W) s).
    pending_energy : float or ndarray
        Transmitted energy (integral of wave^2) not yet spent (J).
    dt : float
        Tick period (s).
    eps : float
        Noise margin on ``|pending_int|`` (sqrt(W) s): below it the output is zero.
    alpha : float
        Output scale (<= 1), as in the paper.

    Returns
    -------
    float or ndarray
        The wave value for this tick (sqrt(W)).
    """
    e = np.asarray(pending_int, dtype=float)
    u_budget = np.maximum(np.asarray(pending_energy, dtype=float), 0.0)
    big = np.abs(e) > eps
    safe_e = np.where(big, e, 1.0)
    # deliver E_p in one tick if the budget allows it, else spread it: u = E_p / tau, tau = E_p^2/U_p
    tau = np.maximum(dt, safe_e * safe_e / np.maximum(u_budget, 1e-300))
    return np.where(big, alpha * safe_e / tau, 0.0)


def reconstruct_step(int_received, energy_received, int_used, energy_used, dt, eps):
    """One tick of the eq. (4) receiver: work off the pending integral within the pending energy.

    Parameters
    ----------
    int_received : float or ndarray
        The sender's running integral in the held packet (sqrt(W) s).
    energy_received : float or ndarray
        The sender's running energy, integral of wave^2 (J).
    int_used, energy_used : float or ndarray
        What this receiver has output so far (sqrt(W) s, J).
    dt : float
        Tick period (s).
    eps : float
        Noise margin of :func:`reconstruct` (sqrt(W) s).

    Returns
    -------
    wave_used : float or ndarray
        The wave to apply (sqrt(W)).
    int_used_new, energy_used_new : float or ndarray
        The accounts including this tick (sqrt(W) s, J).
    delta : float or ndarray
        The pending integral left after this tick, the eq. (5) Delta of this mode (sqrt(W) s).
    """
    used = reconstruct(int_received - int_used, energy_received - energy_used, dt, eps)
    delta = int_received - int_used - used * dt
    return used, int_used + used * dt, energy_used + used * used * dt, delta
