"""Plants: operator profiles, coefficient consistency with eq. (1), the wall."""

import numpy as np
import pytest

from common.science.plant import (
    MasterCoeffs,
    OperatorProfile,
    PlantParams,
    SlaveCoeffs,
    Wall,
    master_step,
    slave_port,
    wall_force,
)
from common.science.wave import master_transform, port_power, slave_transform


def test_operator_profiles():
    t = np.array([0.0, 0.5, 1.0, 2.0])
    assert OperatorProfile("step", 2.0, start=0.5).force(t).tolist() == [0, 2, 2, 2]
    assert OperatorProfile("ramp", 2.0, start=0.0, period=1.0).force(t).tolist() == [0, 1, 2, 2]
    assert OperatorProfile("ramp", -2.0, start=0.0, period=1.0).force(t).tolist() == [0, -1, -2, -2]
    s = OperatorProfile("script", points=((0.0, 0.0), (1.0, 4.0))).force(t)
    assert s.tolist() == [0, 2, 4, 4]
    assert OperatorProfile("sine", 1.0, start=0.0, period=2.0).force(np.array([0.5]))[0] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        OperatorProfile("jerk")
    with pytest.raises(ValueError):
        PlantParams(m_master=0)


def test_master_step_matches_eq1_and_power():
    mc = MasterCoeffs.make(10.0, 1e-3, 1.0, 0.5, 2.0)
    x, xd, F, u = master_step(0.01, 0.2, 3.0, -0.4, mc)
    F2, u2 = master_transform(xd, -0.4, 10.0)
    assert F == pytest.approx(F2) and u == pytest.approx(u2)
    assert F * xd == pytest.approx(port_power(u, -0.4))
    # implicit: M (xd - xd0)/dt = F_h - F_m - c xd - k x0
    assert 1.0 * (xd - 0.2) / 1e-3 == pytest.approx(3.0 - F - 0.5 * xd - 2.0 * 0.01)


def test_slave_port_solves_pd_and_eq1_together():
    b, kp, kd = 10.0, 400.0, 40.0
    sc = SlaveCoeffs.make(b, 1e-3, 1.0, kp, kd)
    F, xdot_sd, v = slave_port(0.8, 0.02, 0.015, 0.1, sc)
    assert F == pytest.approx(kp * (0.02 - 0.015) + kd * (xdot_sd - 0.1))
    x2, v2 = slave_transform(0.8, F, b)
    assert xdot_sd == pytest.approx(x2) and v == pytest.approx(v2)


def test_wall_pushes_only_in_contact():
    w = Wall(stiffness=100.0, damping=5.0, position=0.1)
    f = wall_force(np.array([0.0, 0.1, 0.11, 0.11]), np.array([1.0, 1.0, 0.0, -10.0]), w)
    assert f.tolist() == pytest.approx([0.0, 0.0, 1.0, 0.0])  # no sticking when pulling away fast
