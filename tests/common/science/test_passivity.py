"""The per-direction passivity observer and controller (common.science.passivity), against hand-made
energy accounts (the receiver that applies them: tests/common/science/test_receiver.py)."""

import numpy as np

from common.science.passivity import SLACK_J, GenerationGuard, passivity_step


def test_observer_balance_is_energy_sent_minus_used():
    dt = 1e-3
    w, e_used, bal = passivity_step(2.0, 0.5 * 4.0 * dt, 0.0, dt)
    assert w == 2.0 and e_used == 0.5 * 4.0 * dt and bal == 0.0
    # using the same sample again (the delay grew): that energy was never sent
    w, e_used, bal = passivity_step(2.0, 0.5 * 4.0 * dt, e_used, dt)
    assert bal == -0.5 * 4.0 * dt


def test_controller_clips_to_the_available_energy_and_keeps_the_sign():
    dt = 1e-3
    avail = 0.5 * 1.0 * dt  # energy for |w| = 1 this tick
    w, e_used, bal = passivity_step(-3.0, avail, 0.0, dt, pc=True)
    assert np.isclose(w, -1.0, rtol=1e-4) and bal >= -2 * SLACK_J
    w, _, bal = passivity_step(-3.0, 0.0, 0.0, dt, pc=True)  # nothing available: (almost) zero
    assert abs(w) < 1e-2 and bal >= -2 * SLACK_J
    # vectorised, with pc per element
    w, _, _ = passivity_step(np.array([3.0, 3.0]), np.zeros(2), np.zeros(2), dt, np.array([True, False]))
    assert abs(w[0]) < 1e-2 and w[1] == 3.0


def test_guard_reports_the_largest_deficit():
    g = GenerationGuard()
    for b in (0.0, -0.1, 0.05, -0.3, 0.2):
        g.update(b)
    assert g.generated == 0.3
