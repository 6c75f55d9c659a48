"""The per-direction passivity observer and controller (common.science.passivity), against hand-made
energy accounts and in the receiver."""

from typing import NamedTuple

import numpy as np

from common.science.passivity import SLACK_J, GenerationGuard, passivity_step
from common.science.receiver import WaveReceiver


class Held(NamedTuple):
    """The fields of a packet the receiver reads."""

    seq: int
    send_ns: int
    wave: float
    integral: float
    b: float
    energy: float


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


def test_receiver_holds_b_and_spends_no_more_than_it_received_with_pc():
    dt = 1e-3
    rx = WaveReceiver(dt, 100_000_000)
    e = 0.0
    used = []
    held = arrival = None
    for k in range(100):
        wave = 1.0
        if k % 2 == 0:  # the sender's packets arrive every other tick: each is held twice
            e += 0.5 * wave * wave * dt
            held, arrival = Held(k, k * 1_000_000, wave, 0.0, 7.0, e), k * 1_000_000
        s = rx.step(k * 1_000_000, held, arrival, 0.0, pc=True)
        used.append(s.wave_used)
        assert s.b == 7.0 and s.balance >= -2 * SLACK_J
    # without the controller the repeats are spent twice: the balance goes negative
    rx2 = WaveReceiver(dt, 100_000_000)
    e = 0.0
    for k in range(100):
        if k % 2 == 0:
            e += 0.5 * dt
            held, arrival = Held(k, k * 1_000_000, 1.0, 0.0, 10.0, e), k * 1_000_000
        s = rx2.step(k * 1_000_000, held, arrival, 0.0)
    assert s.balance < -0.01
