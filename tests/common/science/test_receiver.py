"""common.science.receiver: one direction's eq. (5) port with its watchdog, against hand-made packets.

The watchdog times the held packet's age (from when it would have arrived), not its arrival; a return
from the safe state or a new peer incarnation restarts the balance with Delta = 0 and no energy credit;
the passivity controller clips what is used; a stall of our own ticks is safe whatever is held; and the
step the live receiver and the batch simulator share is the same scalar or elementwise."""

from typing import NamedTuple

import numpy as np
import pytest

from common.science.passivity import SLACK_J
from common.science.receiver import WaveReceiver, receive_step

MS = 1_000_000
DT = 1e-3


class Held(NamedTuple):
    """The fields of a packet the receiver reads."""

    seq: int
    send_ns: int
    wave: float
    integral: float
    b: float
    energy: float


def stream(k: int, wave: float = 1.0) -> Held:
    """The sender's packet of tick ``k`` for a constant ``wave``: its running integral and energy up to k."""
    return Held(k, k * MS, wave, wave * (k + 1) * DT, 10.0, 0.5 * wave * wave * (k + 1) * DT)


def test_no_packet_yet_is_safe_and_uses_nothing():
    rx = WaveReceiver(DT, 100 * MS)
    s = rx.step(0, None, None, 2.0)
    assert s.safe and s.event is None and s.wave_used == 0.0 and s.seq == -1 and s.age_ns == -1


def test_watchdog_times_the_packets_age_not_its_arrival():
    rx = WaveReceiver(DT, 100 * MS)
    now = 10_000 * MS
    # arrived just now, but over the fastest path it would have arrived 150 ms ago: it queued, it is old
    s = rx.step(now, stream(1), now - 150 * MS, 0.0)
    assert s.safe and s.wave_used == 0.0 and s.age_ns == 150 * MS
    s = rx.step(now + MS, stream(2), now + MS - 100 * MS, 0.0)  # exactly the timeout: still live
    assert not s.safe and s.event == "resume" and s.wave_used == 1.0
    # the same packet held on: safe once its age passes the timeout, with the transition reported once
    events = [rx.step(now + MS * (2 + i), stream(2), now + MS - 100 * MS, 0.0).event for i in range(5)]
    assert events == ["safe", None, None, None, None] and rx.safe


def test_resume_restarts_the_balance_with_delta_zero_and_no_energy_credit():
    rx = WaveReceiver(DT, 100 * MS)
    for k in range(100):
        s = rx.step(k * MS, stream(k), k * MS, 2.0)
    assert not s.safe and s.delta == pytest.approx(0.0, abs=1e-12)
    for k in range(100, 400):  # 300 ms without a packet: safe
        s = rx.step(k * MS, stream(99), 99 * MS, 2.0)
    assert s.safe
    # packets return carrying the integral and energy of everything sent during the outage
    s = rx.step(400 * MS, stream(400), 400 * MS, 2.0)
    assert s.event == "resume" and s.delta == 0.0 and s.wave_used == pytest.approx(1.0)
    assert s.balance == pytest.approx(0.0, abs=1e-12)  # what was sent before is not credit to spend
    s = rx.step(401 * MS, stream(401), 401 * MS, 2.0)
    assert s.delta == pytest.approx(0.0, abs=1e-12) and s.wave_used == pytest.approx(1.0)


def test_a_new_peer_incarnation_resyncs_while_live():
    rx = WaveReceiver(DT, 100 * MS)
    for k in range(10):
        rx.step(k * MS, stream(k), k * MS, 2.0)
    fresh = Held(0, 10 * MS, 1.0, 1.0 * DT, 10.0, 0.5 * DT)  # a restarted sender: its integral from 0
    s = rx.step(10 * MS, fresh, 10 * MS, 2.0)
    assert s.delta < -0.005 and s.wave_used < 1.0  # without a resync the port pays back the old integral
    rx.resync()
    s = rx.step(11 * MS, fresh, 11 * MS, 2.0)
    assert s.delta == 0.0 and s.event is None and not s.safe


def test_delta_counts_what_the_channel_lost_and_sigma_feeds_it_back():
    rx = WaveReceiver(DT, 100 * MS)
    for k in range(5):
        rx.step(k * MS, stream(k), k * MS, 0.0)
    rx.step(5 * MS, stream(4), 4 * MS, 0.0)  # packet 5 lost: packet 4 is used a second time
    s = rx.step(6 * MS, stream(6), 6 * MS, 5.0)
    assert s.delta == pytest.approx(0.0, abs=1e-12)  # the repeat stood in for the lost sample
    s = rx.step(7 * MS, stream(8), 7 * MS, 5.0)  # packet 7 lost and 8 early (the delay shrank)
    assert s.delta == pytest.approx(1.0 * DT) and s.wave_used == pytest.approx(1.0 + 5.0 * DT)  # eq. (5)


def test_own_stall_is_safe_whatever_is_held_and_counted_once():
    rx = WaveReceiver(DT, 100 * MS)
    for k in range(10):
        rx.step(k * MS, stream(k), k * MS, 0.0)
    # our process stopped for 300 ms; the packet now held looks fresh, but we cannot trust our own timing
    now = 309 * MS
    assert rx.check_stall(now) and rx.check_stall(now)  # the same gap is recorded once
    s = rx.step(now, stream(309), now, 0.0)
    assert s.safe and s.stall and s.event == "safe" and s.wave_used == 0.0
    assert rx.stalls == 1 and rx.stall_ns == now and rx.stall_gap_ns == 300 * MS
    s = rx.step(now + MS, stream(310), now + MS, 0.0)
    assert not s.safe and not s.stall and s.event == "resume" and s.delta == 0.0
    assert not rx.check_stall(now + 2 * MS)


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


def test_receive_step_is_the_same_scalar_and_elementwise():
    """The batch simulator runs the live receiver's step on arrays (configurations x directions)."""
    rng = np.random.default_rng(5)
    wave, integral, used = rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
    e_in, e_used = rng.uniform(0, 1e-3, 6), rng.uniform(0, 1e-3, 6)
    sigma, pc = rng.uniform(0, 5, 6), np.array([True, False] * 3)
    batch = receive_step(wave, integral, used, e_in, e_used, sigma, DT, pc)
    for i in range(6):
        one = receive_step(wave[i], integral[i], used[i], e_in[i], e_used[i], sigma[i], DT, bool(pc[i]))
        assert np.allclose([b[i] for b in batch], [float(x) for x in one], rtol=0, atol=1e-15), i
    # with pc the used integral follows what was really applied
    out, used_new, delta, _, _ = receive_step(3.0, 3 * DT, 0.0, 0.0, 0.0, 0.0, DT, True)
    assert abs(out) < 1e-2 and used_new == pytest.approx(out * DT) and delta == pytest.approx(0.0)
