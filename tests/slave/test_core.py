"""The slave core alone: it applies the sigma the packets carry, and its safe state brings the arm to
rest against the wall with the contact force relaxing."""

import numpy as np
import pytest

from common.io.logschema import rows_array
from common.proto.link import Link
from common.science.sim import default_scenario
from master.core import MasterCore, MasterParams
from master.policy import GainPolicy, PolicyParams
from slave.core import SlaveCore, SlaveParams

MS = 1_000_000


def test_sigma_from_packets_and_safe_state_rest():
    sc = default_scenario()
    m = MasterCore(MasterParams(b=sc.b, plant=sc.plant, operator=sc.operator),
                   Link(3, None, "master", insecure=True),
                   GainPolicy(None, PolicyParams(mode="fixed", sigma=2.0, sigma_rate=1e9)))
    s = SlaveCore(SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall), Link(3, None, "slave", insecure=True))
    rows = []
    for k in range(6000):
        now = k * MS
        if k < 3000:  # master alive for 3 s (one-tick transport each way), then silent
            s.receive(m.tick(k, now).datagram, now + 1)
        out = s.tick(k, now + 2)
        if k < 3000:
            m.receive(out.datagram, now + 3)
        rows.append(out.state)
    st = rows_array(rows)
    sigma, safe, x, xdot, F = st["sigma"], st["safe"], st["x"], st["xdot"], st["f"]
    assert sigma[2000] == 2.0  # applied what the master sent
    assert x[2900] > sc.wall.position  # pushing into the wall while teleoperated
    assert not safe[100:3000].any() and safe[3101:].all()  # watchdog: 100 ms after the last packet
    assert abs(xdot[-1]) < 1e-4 and abs(F[-1]) < 0.01  # at rest, contact force relaxed
    assert np.max(np.abs(F[3101:])) <= np.max(np.abs(F[2500:3100])) + 1e-9  # no jump into the safe state


@pytest.mark.parametrize("dof", [1, 3])
def test_the_device_gets_the_set_point_its_pd_force_tracks(dof):
    """The slave's command carries the wave-commanded set-point: its force is exactly kp (x_ref - x) +
    kd (xdot_ref - xdot) on the state read before it, and x_ref advances by dt xdot_ref per tick (what a
    robot closing the PD itself needs)."""
    from common.science.device import SimSlave
    from tests.corepair import cores, step

    class Recording(SimSlave):
        def __init__(self, *a):
            super().__init__(*a)
            self.log = []

        def command(self, now_ns, force, damping=0.0, setpoint=None):
            self.log.append((np.copy(self.x), np.copy(self.xdot), np.copy(force), setpoint))
            super().command(now_ns, force, damping, setpoint)

    m, s, sc = cores(dof, Recording)
    dev = s.dev
    for k in range(2000):
        step(m, s, k)
    live = [r for r in dev.log if r[3] is not None]
    assert len(live) > 1500
    kp, kd = sc.plant.kp, sc.plant.kd
    for (x, xd, f, (x_ref, xd_ref)), nxt in zip(live, live[1:]):
        np.testing.assert_allclose(f, kp * (x_ref - x) + kd * (xd_ref - xd), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(nxt[3][0], x_ref + 1e-3 * xd_ref, rtol=1e-12, atol=1e-15)
    assert np.max(np.abs(np.asarray([r[3][0] for r in live]))) > 1e-3  # the set-point moved
