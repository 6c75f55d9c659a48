"""The slave core alone: it applies the sigma the packets carry, and its safe state brings the arm to
rest against the wall with the contact force relaxing."""

import numpy as np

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
