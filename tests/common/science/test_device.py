"""The simulated devices (common.science.device) against the plant step functions the batch simulator runs:
bit for bit at one axis, per-axis independence with the box wall, the planar wall's coupling, the
operator's direction and its start at teleoperation."""

import math

import numpy as np
import pytest

from common.science.device import SimMaster, SimSlave, plane_force, unit_direction
from common.science.plant import (
    MasterCoeffs,
    OperatorProfile,
    PlantParams,
    SlaveCoeffs,
    Wall,
    master_step,
    slave_port,
    slave_step,
    wall_force,
)

DT = 1e-3
PLANT = PlantParams(m_master=0.8, b_master=1.5, k_master=3.0, m_slave=1.3, b_slave=2.0, kp=300.0, kd=30.0)


@pytest.mark.parametrize("op", [OperatorProfile("sine", 3.0, start=0.05, period=0.7),
                                OperatorProfile("track", points=((0.0, 0.0), (0.5, 0.04), (1.0, -0.02)))],
                         ids=["sine", "track"])
def test_sim_master_with_the_wave_force_and_damping_is_master_step_bit_for_bit(op):
    b, n = 12.0, 1500
    rng = np.random.default_rng(0)
    v = rng.normal(0, 0.5, n)
    dev = SimMaster(PLANT, op, DT)
    dev.set_safe(0, False)
    mc = MasterCoeffs.make(b, DT, PLANT.m_master, PLANT.b_master, PLANT.k_master)
    x = xd = 0.0
    for j in range(n):
        dev.command(j, math.sqrt(2 * b) * v[j], damping=b)
        s = dev.read(j)
        if op.is_track:
            r, rd = op.reference(j * DT)
            F_h = op.kh * (r - x) + op.bh * (rd - xd)
        else:
            F_h = float(op.force(j * DT))
        x, xd, _, _ = master_step(x, xd, F_h, v[j], mc)
        assert (s.x, s.xdot, s.f_ext) == (x, xd, F_h), j
        assert type(s.x) is float and type(s.xdot) is float
    assert abs(x) > 1e-3  # it moved


def test_sim_slave_driven_by_the_port_force_is_slave_step_bit_for_bit():
    b, n = 12.0, 1500
    wall = Wall(800.0, 3.0, 0.01)
    sc = SlaveCoeffs.make(b, DT, PLANT.m_slave, PLANT.kp, PLANT.kd, PLANT.b_slave)
    u = np.random.default_rng(1).normal(0.4, 0.3, n)
    dev = SimSlave(PLANT, wall, DT)
    x = xd = x_sd = 0.0
    touched = False
    for j in range(n):
        s = dev.read(j)
        assert (s.x, s.xdot) == (x, xd), j
        F_env = wall_force(x, xd, wall)
        assert s.f_ext == F_env
        touched |= F_env > 0
        F_s, xd_sd, _ = slave_port(u[j], x_sd, x, xd, sc)
        dev.command(j, F_s)
        x, xd, x_sd = slave_step(x, xd, x_sd, F_s, xd_sd, F_env, sc)
    assert touched


@pytest.mark.parametrize("dof", [1, 3])
def test_sim_slave_environment_force_is_that_of_the_present_state_however_it_is_read(dof):
    """The force is computed once per state (a core reads before and after its command): every read, and a
    command without a read before it, sees the force of the state the device is in now."""
    wall = Wall(800.0, 3.0, 0.002)
    dev, ref = SimSlave(PLANT, wall, DT, dof=dof), SimSlave(PLANT, wall, DT, dof=dof)
    rng = np.random.default_rng(3)
    touched = False
    for j in range(600):
        f = rng.normal(2.0, 3.0, dof) if dof > 1 else float(rng.normal(2.0, 3.0))
        for _ in range(j % 3):  # 0, 1 or 2 reads between commands
            s = dev.read(j)
            assert np.array_equal(s.f_ext, wall_force(dev.x, dev.xdot, wall)), j
            touched |= bool(np.any(np.asarray(s.f_ext) > 0))
        dev.command(j, f)
        # the reference recomputes everything: bit for bit the same trajectory
        ref._f_env, ref._env_at = None, None
        ref.command(j, f)
        assert np.array_equal(dev.x, ref.x) and np.array_equal(dev.xdot, ref.xdot), j
    assert touched  # in contact part of the time: the force moved with the state


def test_sim_slave_damping_is_force_minus_damping_times_velocity():
    a, b = SimSlave(PLANT, Wall(), DT), SimSlave(PLANT, Wall(), DT)
    rng = np.random.default_rng(2)
    for j in range(500):
        f, d = rng.normal(0, 3), rng.uniform(0, 20)
        a.read(j)
        b_state = b.read(j)
        a.command(j, f, d)
        b.command(j, f - d * b_state.xdot)
        assert (a.x, a.xdot) == (b.x, b.xdot)


def test_master_axes_are_independent_one_axis_runs():
    """dof 3, a step pushing along d: axis i is the 1-DOF master whose operator pushes with amplitude A d_i,
    commanded with its own force and damping."""
    op = OperatorProfile("step", 2.0, start=0.02)
    d = unit_direction((3.0, -4.0, 12.0), 3)
    n = 800
    rng = np.random.default_rng(3)
    F = rng.normal(0, 1, (n, 3))
    damp = np.array([5.0, 20.0, 1.0])
    dev = SimMaster(PLANT, op, DT, dof=3, direction=(3.0, -4.0, 12.0))
    ones = [SimMaster(PLANT, OperatorProfile("step", 2.0 * d[i], start=0.02), DT) for i in range(3)]
    for m in (dev, *ones):
        m.set_safe(0, False)
    for j in range(n):
        dev.command(j, F[j], damp)
        s = dev.read(j)
        for i, m in enumerate(ones):
            m.command(j, F[j, i], damp[i])
            si = m.read(j)
            assert (s.x[i], s.xdot[i], s.f_ext[i]) == (si.x, si.xdot, si.f_ext), (j, i)
    assert np.all(np.abs(dev.x) > 1e-4)


def test_track_operator_along_an_axis_moves_only_that_axis_like_one_axis():
    op = OperatorProfile("track", points=((0.0, 0.0), (0.4, 0.03)))
    dev = SimMaster(PLANT, op, DT, dof=3, direction=(0.0, 2.0, 0.0))
    one = SimMaster(PLANT, op, DT)
    for m in (dev, one):
        m.set_safe(0, False)
    for j in range(600):
        dev.command(j, np.zeros(3), 10.0)
        one.command(j, 0.0, 10.0)
        assert dev.x[1] == one.x and dev.x[0] == 0.0 and dev.x[2] == 0.0
    assert one.x > 0.01


def test_slave_axes_are_independent_with_the_box_wall():
    wall = Wall(600.0, 2.0, 0.005)
    dev = SimSlave(PLANT, wall, DT, dof=3)
    ones = [SimSlave(PLANT, wall, DT) for _ in range(3)]
    F = np.array([4.0, -2.0, 1.0])
    damp = np.array([3.0, 0.0, 10.0])
    for j in range(800):
        s = dev.read(j)
        dev.command(j, F, damp)
        for i, m in enumerate(ones):
            si = m.read(j)
            m.command(j, F[i], damp[i])
            assert (s.x[i], s.xdot[i], s.f_ext[i]) == (si.x, si.xdot, si.f_ext), (j, i)
    assert s.f_ext[0] > 0 and s.f_ext[1] == 0.0  # axis 0 in contact, axis 1 pulled away from the corner


def test_the_planar_wall_couples_the_axes():
    """Pushing along x into the wall x + y > p (normal at 45 deg) drives y negative: the wall's reaction has
    a y component. The box wall leaves y at exactly 0."""
    wall = Wall(800.0, 2.0, 0.01)
    tilted = SimSlave(PLANT, wall, DT, dof=2, normal=(1.0, 1.0))
    box = SimSlave(PLANT, wall, DT, dof=2)
    for j in range(2000):
        for d in (tilted, box):
            d.read(j)
            d.command(j, np.array([3.0, 0.0]), 5.0)
    assert tilted.x[1] < -1e-3 and box.x[1] == 0.0
    s = tilted.read(0)
    assert s.f_ext[0] == pytest.approx(s.f_ext[1]) and s.f_ext[0] > 0
    # at rest on the wall the push's normal component balances the wall: pen = (F . n) / k
    assert np.array(tilted.normal) @ tilted.x - wall.position == pytest.approx(3.0 / math.sqrt(2) / 800.0, rel=2e-2)


def test_plane_force_only_pushes_and_acts_along_the_normal():
    nrm = np.array([0.6, 0.8])
    w = Wall(100.0, 10.0, 0.1)
    assert np.array_equal(plane_force(np.array([0.0, 0.1]), np.zeros(2), nrm, w), np.zeros(2))
    f = plane_force(np.array([0.1, 0.1]), np.zeros(2), nrm, w)  # n . x = 0.14: 4 cm in
    assert np.allclose(f, 100.0 * 0.04 * nrm)
    # leaving fast: the damping would pull, the wall does not stick
    assert np.array_equal(plane_force(np.array([0.1, 0.1]), -1.0 * nrm, nrm, w), np.zeros(2))


def test_operator_direction_is_normalised_and_checked():
    assert unit_direction((5.0,), 1) == 1.0
    assert np.array_equal(unit_direction((), 3), [1.0, 0.0, 0.0])
    assert np.allclose(unit_direction((3.0, 4.0), 2), [0.6, 0.8])
    with pytest.raises(ValueError, match="3 values"):
        unit_direction((1.0, 0.0, 0.0), 2)
    with pytest.raises(ValueError, match="non-zero"):
        unit_direction((0.0, 0.0), 2)
    with pytest.raises(ValueError, match="non-zero"):
        unit_direction((float("nan"), 1.0), 2)
    m = SimMaster(PLANT, OperatorProfile("step", 2.0, start=0.0), DT, dof=2, direction=(0.0, -7.0))
    m.set_safe(0, False)
    assert np.array_equal(m.operator_force(), [0.0, -2.0])
    with pytest.raises(ValueError):
        SimMaster(PLANT, OperatorProfile(), DT, dof=2, direction=(1.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        SimSlave(PLANT, Wall(), DT, dof=3, normal=(0.0, 0.0, 0.0))


def test_the_operator_starts_only_when_teleoperation_comes_up():
    op = OperatorProfile("step", 2.0, start=0.0)
    m = SimMaster(PLANT, op, DT)
    for j in range(50):
        m.command(j, 0.0, 10.0)
    assert m.read(0).f_ext == 0.0 and m.x == 0.0 and m.ticks is None
    m.set_safe(50, True)  # the watchdog staying safe is not teleoperation
    m.command(51, 0.0, 10.0)
    assert m.ticks is None and m.x == 0.0
    m.set_safe(52, False)
    m.command(53, 0.0, 10.0)
    assert m.read(53).f_ext == 2.0 and m.x > 0 and m.ticks == 1
    # a later safe spell does not restart the operator's clock
    m.set_safe(54, True)
    m.set_safe(55, False)
    assert m.ticks == 1
