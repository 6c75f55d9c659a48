"""The daemons' sans-I/O cores against the simulator: same step functions, same numbers.

Master and slave cores exchange real encoded packets through an in-memory channel with a literal
constant delay; the trajectories must match the batch simulator's to rounding."""

from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from common.io.logschema import rows_array
from common.proto.link import Link
from common.science.channel import ChannelSpec, DelayModel
from common.science.plant import OperatorProfile
from common.science.sim import default_scenario, simulate
from master.core import MasterCore, MasterParams
from master.policy import GainPolicy, PolicyParams
from slave.core import SlaveCore, SlaveParams


def transfer(queue: deque, now_tick: int):
    while queue and queue[0][0] <= now_tick:
        yield queue.popleft()[1]


def run_pair(n: int, delay_ticks: int, sigma: float = 0.0, drop=lambda k: False, timeout_ms=100.0):
    sc = default_scenario()
    mp = MasterParams(b=sc.b, plant=sc.plant, operator=sc.operator, timeout_ms=timeout_ms)
    sp = SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall, timeout_ms=timeout_ms)
    m = MasterCore(mp, Link(7, None, "master", insecure=True), GainPolicy(None, PolicyParams(mode="fixed", sigma=sigma,
                                                                                          sigma_rate=1e9)))
    s = SlaveCore(sp, Link(7, None, "slave", insecure=True))
    m2s, s2m = deque(), deque()
    rows_m, rows_s = [], []
    for k in range(n):
        now = k * 1_000_000
        for d in transfer(s2m, k):
            m.receive(d, now)
        for d in transfer(m2s, k):
            s.receive(d, now)
        om = m.tick(k, now)
        os_ = s.tick(k, now)
        if not drop(k):
            m2s.append((k + delay_ticks, om.datagram))
            s2m.append((k + delay_ticks, os_.datagram))
        rows_m.append(om.state)
        rows_s.append(os_.state)
    return rows_array(rows_m), rows_array(rows_s), m, s


def test_cores_reproduce_the_simulator_under_constant_delay():
    D, n = 40, 3000
    rm, rs, m, s = run_pair(n, D)
    sc = default_scenario()
    # the master's operator starts when the first packet arrives (tick D); shift the simulator to match
    sim_sc = replace(sc, m2s=ChannelSpec(DelayModel("const", mean=D * 1e-3)), duration=n * 1e-3,
                     operator=replace(sc.operator, start=sc.operator.start + D * 1e-3))
    _, b = simulate(sim_sc)
    ser = b.series
    assert np.allclose(rm["x"], ser["x_m"][:, 0], rtol=0, atol=1e-12)  # x_m
    assert np.allclose(rm["f"], ser["F_m"][:, 0], rtol=0, atol=1e-10)  # F_m
    assert np.allclose(rs["x"], ser["x_s"][:, 0], rtol=0, atol=1e-12)  # x_s
    assert np.allclose(rs["f"], ser["F_s"][:, 0], rtol=0, atol=1e-10)  # F_s
    assert m.link.counters["ok"] == n - D and s.link.counters["ok"] == n - D


def test_watchdog_safe_state_and_resume_without_energy_jump():
    # packets stop both ways for 300 ms (ticks 1500-1800): both sides go safe after the 100 ms timeout
    rm, rs, m, s = run_pair(4000, 20, sigma=2.0, drop=lambda k: 1500 <= k < 1800)
    safe = rs["safe"]
    first_safe = int(np.argmax(safe[1000:] > 0)) + 1000
    # last packet sent at 1499 arrives at 1519; silence > 100 ms from then
    assert first_safe == pytest.approx(1519 + 101, abs=2)
    assert safe[1700:1800].all() and not safe[2000:].any()
    # in the safe state no force from the slave is shown: the master port is a damper, F_m = b*xdot_m
    k = 1750
    assert rm["f"][k] == pytest.approx(10.0 * rm["xdot"][k], rel=1e-9)
    # Delta restarts at 0 on resume (no dump of the integral lost in the outage)
    resume = int(np.argmax(safe[1800:] == 0)) + 1800
    assert abs(rs["delta"][resume]) < 1e-9 and abs(rm["delta"][resume]) < 1e-9
    assert np.abs(rs["f"][resume:resume + 500]).max() < 3 * np.abs(rs["f"][1000:1500]).max() + 1.0


def test_bye_puts_the_peer_in_safe_state_at_once():
    sc = default_scenario()
    m = MasterCore(MasterParams(), Link(7, None, "master", insecure=True),
                   GainPolicy(None, PolicyParams(mode="fixed")))
    s = SlaveCore(SlaveParams(plant=sc.plant, wall=sc.wall), Link(7, None, "slave", insecure=True))
    for k in range(50):
        s.receive(m.tick(k, k * 1_000_000).datagram, k * 1_000_000 + 1)
        s.tick(k, k * 1_000_000 + 2)
    assert not s.port.safe
    s.receive(m.bye(50_000_000), 50_000_001)
    out = s.tick(50, 50_000_002)
    assert s.port.safe and out.state.safe == 1 and out.events and out.events[0].kind == "peer_bye"


def test_operator_waits_for_the_link():
    m = MasterCore(MasterParams(operator=OperatorProfile("step", 2.0, start=0.0)),
                   Link(7, None, "master", insecure=True), GainPolicy(None, PolicyParams(mode="fixed")))
    for k in range(500):
        st = m.tick(k, k * 1_000_000).state
    assert st.f_h == 0.0 and m.x == 0.0  # F_h = 0 while no slave was ever heard
