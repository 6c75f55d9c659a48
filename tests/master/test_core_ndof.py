"""The cores at n axes (issue 12), in process with literal time: per-axis wave channels that reduce exactly
to the 1-DOF loop, passivity per axis and in total, b per axis, refusal of a peer with another dof, and the
device watchdog."""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from common.proto.link import Link
from common.science.device import SimSlave
from common.science.sim import default_scenario
from master.core import MasterCore, MasterParams
from master.policy import GainPolicy, PolicyParams
from slave.core import SlaveCore, SlaveParams

MS = 1_000_000


def run(n: int, delay_ticks: int = 20, dof: int = 1, direction=(), sigma: float = 1.0, b_scale=(),
        slave_dof: int | None = None, slave_device=None, wall_normal=(), drop=lambda k: False):
    sc = default_scenario()
    mp = MasterParams(b=sc.b, plant=sc.plant, operator=sc.operator, dof=dof, direction=direction, b_scale=b_scale)
    sd = dof if slave_dof is None else slave_dof
    sp = SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall, dof=sd, wall_normal=wall_normal)
    m = MasterCore(mp, Link(7, None, "master", insecure=True, dof=dof),
                   GainPolicy(None, PolicyParams(mode="fixed", sigma=sigma, sigma_rate=1e9)))
    s = SlaveCore(sp, Link(7, None, "slave", insecure=True, dof=sd), device=slave_device)
    m2s, s2m = deque(), deque()
    rows_m, rows_s, events = [], [], []
    for k in range(n):
        now = k * MS
        while s2m and s2m[0][0] <= k:
            m.receive(s2m.popleft()[1], now)
        while m2s and m2s[0][0] <= k:
            s.receive(m2s.popleft()[1], now)
        om, os_ = m.tick(k, now), s.tick(k, now)
        events += om.events + os_.events
        if not drop(k):
            m2s.append((k + delay_ticks, om.datagram))
            s2m.append((k + delay_ticks, os_.datagram))
        rows_m.append(om.state)
        rows_s.append(os_.state)
    return _cols(rows_m), _cols(rows_s), m, s, events


def _cols(rows) -> dict[str, np.ndarray]:
    """Rows as columns by field name; per-axis fields become (ticks, dof) arrays."""
    return {f: np.array([getattr(r, f) for r in rows]) for f in type(rows[0])._fields}


def test_one_axis_of_three_is_the_one_dof_loop_bit_for_bit():
    """Operator along axis 0, box wall: axis 0 is the 1-DOF loop to the bit, the others never move."""
    n = 2500
    m1, s1, *_ = run(n)
    m3, s3, mc, sc, _ = run(n, dof=3)
    for f in ("x", "xdot", "f", "wave_out", "wave_used", "int_out", "delta", "balance"):
        np.testing.assert_array_equal(m3[f][:, 0], m1[f], err_msg=f"master {f}")
        np.testing.assert_array_equal(s3[f][:, 0], s1[f], err_msg=f"slave {f}")
        assert not np.any(m3[f][:, 1:]) and not np.any(s3[f][:, 1:]), f
    assert s1["f_env"].max() > 0.5  # the 1-DOF run does touch the wall: the test exercises contact
    assert len(mc.link.peer.wave) == 3 and mc.link.counters["ok"] > 0


def test_symmetric_axes_and_the_amplitude_along_the_direction():
    """Pushing along (1, 1, 0)/sqrt(2): axes 0 and 1 are identical, and each is the 1-DOF loop with the
    operator's force scaled by 1/sqrt(2) (the loop and the wall are per axis)."""
    n = 2000
    m3, s3, *_ = run(n, dof=3, direction=(1.0, 1.0, 0.0))
    np.testing.assert_array_equal(m3["x"][:, 0], m3["x"][:, 1])
    np.testing.assert_array_equal(s3["x"][:, 0], s3["x"][:, 1])
    assert not np.any(s3["x"][:, 2])
    m1, s1, *_ = run(n)  # reference amplitude
    xs = one_dof_x(n, 1 / np.sqrt(2.0))
    np.testing.assert_allclose(s3["x"][:, 0], xs, rtol=0, atol=1e-12)
    assert not np.allclose(xs, s1["x"])  # the scaling matters


def one_dof_x(n: int, scale: float) -> np.ndarray:
    """The slave's x in the 1-DOF loop of :func:`run` with the operator's force scaled by ``scale``."""
    sc = default_scenario()
    op = replace(sc.operator, amplitude=sc.operator.amplitude * scale)
    mp = MasterParams(b=sc.b, plant=sc.plant, operator=op)
    sp = SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall)
    m = MasterCore(mp, Link(7, None, "master", insecure=True),
                   GainPolicy(None, PolicyParams(mode="fixed", sigma=1.0, sigma_rate=1e9)))
    s = SlaveCore(sp, Link(7, None, "slave", insecure=True))
    q1, q2, xs = deque(), deque(), []
    for k in range(n):
        while q2 and q2[0][0] <= k:
            m.receive(q2.popleft()[1], k * MS)
        while q1 and q1[0][0] <= k:
            s.receive(q1.popleft()[1], k * MS)
        om, os_ = m.tick(k, k * MS), s.tick(k, k * MS)
        q1.append((k + 20, om.datagram))
        q2.append((k + 20, os_.datagram))
        xs.append(os_.state.x)
    return np.array(xs)


@pytest.mark.parametrize("dof", [3, 6])
def test_passivity_per_axis_and_in_total(dof):
    """Pure delay, sigma = 0: per axis the channel stores the energy of the waves in flight (>= 0), so the
    energy the master put in minus what the slave received never goes negative, per axis and in total."""
    d = np.linspace(1.0, 0.2, dof)
    m, s, *_ = run(3000, dof=dof, direction=tuple(d), sigma=0.0)
    dt = 1e-3
    p_m = 0.5 * (m["wave_out"] ** 2 - m["wave_used"] ** 2)  # into the channel at the master, per axis
    p_s = 0.5 * (s["wave_used"] ** 2 - s["wave_out"] ** 2)  # out of it at the slave
    stored = np.cumsum((p_m - p_s) * dt, axis=0)
    assert stored.shape == (3000, dof)
    assert stored.min() > -1e-12, stored.min()
    assert stored.sum(axis=1).min() > -1e-12
    assert np.abs(s["x"]).max(axis=0).min() > 1e-4  # every axis moved


def test_b_per_axis_travels_in_the_packet_and_the_slave_decodes_with_it():
    m, s, mc, sc, _ = run(1500, dof=3, direction=(1.0, 1.0, 1.0), b_scale=(1.0, 2.0, 0.5))
    np.testing.assert_array_equal(m["b"][-1], [10.0, 20.0, 5.0])
    np.testing.assert_array_equal(s["b"][-1], [10.0, 20.0, 5.0])
    np.testing.assert_array_equal(sc.link.peer.b, [10.0, 20.0, 5.0])
    # b matters per axis, and only on its axis: axis 0 (scale 1) is the 1-DOF loop with the push scaled by
    # 1/sqrt(3), while the other two differ from it
    ref = one_dof_x(1500, 1 / np.sqrt(3.0))
    np.testing.assert_allclose(s["x"][:, 0], ref, rtol=0, atol=1e-12)
    for ax in (1, 2):
        assert np.abs(s["x"][:, ax] - ref).max() > 1e-4, ax


def test_a_peer_with_another_dof_is_refused_and_reported():
    m, s, mc, sc, events = run(500, dof=3, slave_dof=1)
    assert sc.link.counters["dof"] > 400 and mc.link.counters["dof"] > 400
    assert s["safe"].all() and not m["has_peer"].any()
    assert {"dof_mismatch"} <= {e.kind for e in events}


def test_the_planar_wall_couples_the_axes():
    """A push along x into a wall tilted in x-y pushes the slave sideways too (zero force along y)."""
    m, s, *_ = run(3000, dof=3, direction=(1.0, 0.0, 0.0), wall_normal=(1.0, 1.0, 0.0))
    assert s["f_env"][:, 1].max() > 0.1 and s["x"][:, 1].min() < -1e-3
    box_m, box_s, *_ = run(3000, dof=3, direction=(1.0, 0.0, 0.0))
    assert not np.any(box_s["x"][:, 1])


class Stopping(SimSlave):
    """A simulated slave whose stream stops at ``stop_ns`` (its samples keep the old stamp)."""

    def __init__(self, *a, stop_ns: int, **kw):
        super().__init__(*a, **kw)
        self.stop_ns = stop_ns
        self.safe_calls: list[tuple[int, bool]] = []

    def read(self, now_ns):
        st = super().read(min(now_ns, self.stop_ns))
        return st

    def set_safe(self, now_ns, safe):
        self.safe_calls.append((now_ns, safe))


def test_a_silent_device_puts_the_core_in_the_safe_state_within_the_timeout():
    sc = default_scenario()
    dev = Stopping(sc.plant, sc.wall, 1e-3, 3, stop_ns=1000 * MS)
    m, s, mc, scr, events = run(1500, dof=3, slave_device=dev)
    safe = s["safe"]
    assert not safe[100:1000].any()
    first = int(np.argmax(safe[1000:])) + 1000
    assert first == 1000 + 101  # the first tick whose newest sample is older than the 100 ms timeout
    assert safe[first:].all()
    assert not np.any(s["wave_out"][first:])  # nothing is sent from a robot we cannot sense
    kinds = [e.kind for e in events]
    assert "device_lost" in kinds
    assert (first * MS, True) in dev.safe_calls
