"""The planar arm (common.science.arm) by invariants: kinematics against finite differences, the Coriolis
term against the Christoffel symbols of M, energy conservation in free flight, the virtual-work identity
of tau = J^T F, the analytic penetration into a wall, and the Device protocol's harmless calls."""

import numpy as np
import pytest

import common.science.arm as arm_mod
from common.science.arm import ArmParams, PlanarArm, coriolis, forward, inertia, jacobian
from common.science.plant import Wall

FREE = Wall(0.0, 0.0, 1.0)
ARMS = [ArmParams.default(2), ArmParams.default(3)]


def qs(n, k=5, seed=0):
    rng = np.random.default_rng(seed)
    out = rng.uniform(-np.pi, np.pi, (k, n))
    out[:, 1] = rng.uniform(0.3, 2.8, k)  # away from the elbow singularity
    return out


@pytest.mark.parametrize("p", ARMS, ids=lambda p: f"n{p.n}")
def test_jacobian_matches_finite_differences_of_forward_kinematics(p):
    h = 1e-6
    for q in qs(p.n):
        J = jacobian(p, q)
        fd = np.stack([(forward(p, q + h * e) - forward(p, q - h * e)) / (2 * h) for e in np.eye(p.n)], axis=1)
        # central differences: truncation ~ h^2 |f'''| ~ 1e-12, rounding ~ 1e-16 / h ~ 1e-10
        assert np.allclose(J, fd, atol=1e-8), (J, fd)


@pytest.mark.parametrize("p", ARMS, ids=lambda p: f"n{p.n}")
def test_inertia_is_symmetric_positive_definite_and_coriolis_is_the_christoffel_contraction(p):
    h = 1e-6
    rng = np.random.default_rng(1)
    for q in qs(p.n, seed=2):
        M = inertia(p, q)
        assert np.array_equal(M, M.T) or np.allclose(M, M.T, rtol=0, atol=1e-15)
        assert np.linalg.eigvalsh(M).min() > 0
        # dM[k] = dM/dq_k by central differences; c_ijk = (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) / 2
        dM = np.stack([(inertia(p, q + h * e) - inertia(p, q - h * e)) / (2 * h) for e in np.eye(p.n)])
        G = 0.5 * (np.einsum("kij->ijk", dM) + np.einsum("jik->ijk", dM) - np.einsum("ijk->ijk", dM))
        qd = rng.normal(0, 3, p.n)
        want = np.einsum("ijk,j,k->i", G, qd, qd)
        assert np.allclose(coriolis(p, q, qd), want, atol=1e-7), (coriolis(p, q, qd), want)


def _free_flight(p, dt, qdot0, T=2.0):
    a = PlanarArm(p, FREE, dt)
    a.qdot = np.array(qdot0, float)
    E0 = a.kinetic_energy()
    err = 0.0
    for _ in range(int(round(T / dt))):
        a.read(0)
        a.command(0, np.zeros(p.n))
        err = max(err, abs(a.kinetic_energy() - E0) / E0)
    return err


@pytest.mark.parametrize("p", ARMS, ids=lambda p: f"n{p.n}")
def test_kinetic_energy_is_conserved_in_free_flight_to_the_integrators_order(p):
    """No friction, no wall, zero force: T is conserved by the dynamics. Semi-implicit Euler is first order
    and, being symplectic, keeps the energy error bounded (an O(dt) oscillation, no secular drift): at
    dt = 1 ms and joint rates of a few rad/s the relative error stays below 2 %, and it halves with dt --
    the error is the integrator's, not the model's. Without the Coriolis term the same run is off by
    tens of per cent."""
    qd0 = [2.0, -3.0, 4.0][:p.n]
    e1 = _free_flight(p, 1e-3, qd0)
    e2 = _free_flight(p, 5e-4, qd0)
    assert e1 < 2e-2, e1
    assert 1.7 < e1 / e2 < 2.3, (e1, e2)  # first order


def test_energy_is_not_conserved_without_the_coriolis_term(monkeypatch):
    p = ARMS[0]
    good = _free_flight(p, 1e-3, [2.0, -3.0])
    monkeypatch.setattr(arm_mod, "coriolis", lambda p, q, qd: np.zeros(len(q)))
    bad = _free_flight(p, 1e-3, [2.0, -3.0])
    assert bad > 30 * good, (good, bad)


@pytest.mark.parametrize("p", ARMS, ids=lambda p: f"n{p.n}")
def test_power_identity_of_the_task_force_through_the_transposed_jacobian(p):
    """Each tick the torques do the work the task force does: ``f . (J qdot) == tau . qdot`` (virtual work),
    with the damping rendered (f = F - D xdot), against a wall, to rounding."""
    rng = np.random.default_rng(3)
    a = PlanarArm(p, Wall(300.0, 3.0, 0.01), 1e-3)
    vmax, touched = 0.0, False
    for _ in range(2000):
        touched |= bool(np.any(a.read(0).f_ext > 0))
        q_before = a.q.copy()
        a.command(0, rng.normal(0, 5, p.n), rng.uniform(0, 20, p.n))
        xdot = jacobian(p, q_before) @ a.qdot  # the task velocity over the tick the torques act
        p_task, p_joint = float(a.f_task @ xdot), float(a.tau @ a.qdot)
        scale = np.abs(a.f_task).max() * np.abs(xdot).max() + 1e-300
        assert abs(p_task - p_joint) <= 1e-12 * scale, (p_task, p_joint)
        vmax = max(vmax, float(np.abs(xdot).max()))
    assert vmax > 0.05 and touched  # it moved, and into the wall


@pytest.mark.parametrize("p", ARMS, ids=lambda p: f"n{p.n}")
def test_read_starts_at_zero_and_reports_the_task_velocity(p):
    a = PlanarArm(p, FREE, 1e-3)
    s = a.read(7)
    assert s.t_ns == 7 and np.array_equal(s.x, np.zeros(p.n)) and np.array_equal(s.xdot, np.zeros(p.n))
    for _ in range(50):
        a.command(0, np.ones(p.n))
    s = a.read(8)
    assert np.allclose(s.x, forward(p, a.q) - forward(p, p.q0), rtol=0, atol=1e-15)
    assert np.array_equal(s.xdot, jacobian(p, a.q) @ a.qdot)
    assert np.all(s.x != 0)


@pytest.mark.parametrize("p", ARMS, ids=lambda p: f"n{p.n}")
def test_constant_push_into_a_planar_wall_settles_at_the_analytic_penetration(p):
    """At rest J^T (F - F_env) = 0 with J invertible, so the wall balances F: normal . x - position = F_n / k."""
    fr = ArmParams(p.lengths, p.masses, (0.5,) * p.n, p.q0)
    nrm = np.array([1.0, 2.0, 0.0][:p.n]) / np.sqrt(5.0)
    w = Wall(500.0, 2.0, 0.03)
    a = PlanarArm(fr, w, 1e-3, normal=tuple(nrm))
    F_n = 3.0
    for _ in range(10000):
        s = a.read(0)
        a.command(0, F_n * nrm, 5.0)
    assert nrm @ s.x - w.position == pytest.approx(F_n / w.stiffness, rel=1e-6)
    assert np.allclose(s.f_ext, F_n * nrm, atol=1e-9)
    assert np.abs(s.xdot).max() < 1e-9


def test_box_wall_acts_per_task_axis():
    p = ArmParams(friction=(0.5, 0.5))
    w = Wall(400.0, 2.0, 0.02)
    a = PlanarArm(p, w, 1e-3)
    F = np.array([2.0, 1.0])
    for _ in range(10000):
        s = a.read(0)
        a.command(0, F, 5.0)
    assert np.allclose(s.x, w.position + F / w.stiffness, rtol=1e-6)


def test_set_safe_and_close_are_harmless():
    a, b = PlanarArm(ARMS[1], FREE, 1e-3), PlanarArm(ARMS[1], FREE, 1e-3)
    for k in range(100):
        if k == 10:
            a.set_safe(0, True)
        if k == 20:
            a.set_safe(0, False)
        for d in (a, b):
            d.read(0)
            d.command(0, np.array([1.0, -1.0, 0.1]), 2.0)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.qdot, b.qdot)
    a.close()
    a.close()


def test_params_are_checked():
    with pytest.raises(ValueError, match="2 or 3"):
        ArmParams((1.0,), (1.0,), (0.0,), (0.5,))
    with pytest.raises(ValueError, match="masses"):
        ArmParams(masses=(1.0,))
    with pytest.raises(ValueError, match="lengths"):
        ArmParams(lengths=(0.4, -0.3))
    with pytest.raises(ValueError, match="singularity"):
        ArmParams(q0=(0.3, 0.05))
    with pytest.raises(ValueError, match="friction"):
        ArmParams(friction=(0.0, -1.0))
    assert PlanarArm(ArmParams.default(3), FREE, 1e-3).dof == 3
