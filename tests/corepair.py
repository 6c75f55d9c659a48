"""A master core and a slave core of the default scenario at ``dof`` axes, wired in memory by the tests that
drive both (one tick of transport each way: :func:`step`)."""

from __future__ import annotations

from common.proto.link import Link
from common.science.device import SimSlave
from common.science.sim import default_scenario
from master.core import MasterCore, MasterParams
from master.policy import GainPolicy, PolicyParams
from slave.core import SlaveCore, SlaveParams

MS = 1_000_000


def cores(dof: int, slave_device=SimSlave, sigma: float = 1.0):
    """``(master, slave, scenario)``: fixed gains (sigma), no keys; the slave's device is
    ``slave_device(plant, wall, dt, dof)`` (a SimSlave or a subclass that records)."""
    sc = default_scenario()
    d = tuple(1.0 / (i + 1) for i in range(dof)) if dof > 1 else ()
    m = MasterCore(MasterParams(b=sc.b, plant=sc.plant, operator=sc.operator, dof=dof, direction=d),
                   Link(3, None, "master", insecure=True, dof=dof),
                   GainPolicy(None, PolicyParams(mode="fixed", sigma=sigma)))
    p = SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall, dof=dof)
    s = SlaveCore(p, Link(3, None, "slave", insecure=True, dof=dof), slave_device(p.plant, p.wall, 1e-3, dof))
    return m, s, sc


def step(m, s, k: int) -> int:
    """Tick ``k`` of both (master at k ms, slave 2 us later); returns the slave's tick time (ns)."""
    now = k * MS
    s.receive(m.tick(k, now).datagram, now + 1)
    m.receive(s.tick(k, now + 2).datagram, now + 3)
    return now + 2
