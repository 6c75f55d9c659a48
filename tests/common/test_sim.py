"""The simulator: passivity, analytic steady state, zero delay = direct coupling, batch == single,
eq. (5) under loss and jitter, and the stability verdict."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.channel import ChannelSpec, DelayModel
from common.plant import OperatorProfile, PlantParams, Wall
from common.sim import Scenario, default_scenario, simulate, simulate_batch


def const(ms: float, loss: float = 0.0) -> ChannelSpec:
    return ChannelSpec(DelayModel("const", mean=ms / 1e3), loss=loss)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    pts=st.lists(st.tuples(st.floats(0, 2), st.floats(-5, 5)), min_size=1, max_size=6),
    delay_ms=st.integers(0, 300),
    b=st.floats(1, 50),
    wall=st.booleans(),
)
def test_constant_delay_channel_never_generates_energy(pts, delay_ms, b, wall):
    op = OperatorProfile("script", points=tuple(sorted(pts)))
    sc = Scenario(b=b, sigma=0.0, operator=op, m2s=const(delay_ms), duration=2.0,
                  wall=Wall(stiffness=800.0 if wall else 0.0, position=0.02))
    res, batch = simulate(sc)
    E = batch.series["energy"][:, 0]
    scale = 1e-9 * (1 + res.energy_through)
    assert E.min() >= -scale, f"channel generated {-E.min()} J"
    assert res.stable, res.verdict


def test_step_against_spring_wall_reaches_analytic_steady_state():
    F_h, K, x_w = 2.0, 500.0, 0.05
    sc = default_scenario(m2s=const(50), duration=20.0, plant=PlantParams(b_master=2.0, b_slave=2.0))
    sc = replace(sc, operator=OperatorProfile("step", F_h, start=0.1), wall=Wall(K, 2.0, x_w))
    res, _ = simulate(sc, record=False)
    assert res.x_s_final == pytest.approx(x_w + F_h / K, abs=1e-4)
    assert res.F_m_final == pytest.approx(F_h, abs=1e-3)
    assert res.F_s_final == pytest.approx(F_h, abs=1e-3)
    assert res.stable


def test_zero_delay_is_direct_coupling():
    """With no delay the wave pair is a lossless junction: the master drives the slave PD set-point
    directly. Compare with a hand-written direct-coupled model of the same masses and gains."""
    p = PlantParams(m_master=1.0, m_slave=1.0, kp=400.0, kd=40.0)
    w = Wall(500.0, 2.0, 0.05)
    sc = Scenario(b=10.0, sigma=0.0, plant=p, wall=w, m2s=const(0), duration=3.0)
    _, batch = simulate(sc)
    s = batch.series
    dt, n = sc.dt, sc.steps
    F_h = sc.operator.force(np.arange(n) * dt)
    xm = vm = xs = vs = 0.0
    xm_d, xs_d = np.zeros(n), np.zeros(n)
    for j in range(n):
        F = p.kp * (xm - xs) + p.kd * (vm - vs)  # coupling force: master pulls the slave PD set-point
        F_env = max(w.stiffness * (xs - w.position) + w.damping * vs, 0.0) if xs > w.position else 0.0
        vm += dt / p.m_master * (F_h[j] - F)
        vs += dt / p.m_slave * (F - F_env)
        xm += dt * vm
        xs += dt * vs
        xm_d[j], xs_d[j] = xm, xs
    # a one-tick transport each way and the wave damping b at the ports keep them close, not equal
    assert np.max(np.abs(s["x_s"][:, 0] - xs_d)) < 0.1 * np.max(np.abs(xs_d))
    assert np.max(np.abs(s["x_m"][:, 0] - xm_d)) < 0.1 * np.max(np.abs(xm_d))
    assert s["x_s"][-1, 0] == pytest.approx(xs_d[-1], rel=0.02)


def test_batch_equals_single_runs_bit_for_bit():
    scs = [
        default_scenario(sigma=2.0, seed=1, duration=2.0),
        default_scenario(sigma=0.0, b=30.0, m2s=ChannelSpec(DelayModel("exp", base=0.01, mean=0.05), 0.05),
                         duration=2.0),
        default_scenario(sigma=10.0, seed=7, m2s=const(120, 0.1), duration=2.0),
    ]
    batch = simulate_batch(scs)
    for i, sc in enumerate(scs):
        alone, _ = simulate(sc, record=False)
        assert alone == batch.run(i)
    # and regardless of position in the batch
    rev = simulate_batch(scs[::-1])
    assert rev.run(0) == batch.run(2)


def test_sigma_restores_the_integral_under_loss_and_jitter():
    ch = ChannelSpec(DelayModel("normal", mean=0.1, std=0.02), loss=0.1)
    runs = simulate_batch([default_scenario(m2s=ch, sigma=s, duration=6.0) for s in (0.0, 5.0)], record=True)
    du = np.abs(runs.series["delta_u"][-2000:])
    dv = np.abs(runs.series["delta_v"][-2000:])
    assert du[:, 1].mean() < 0.3 * du[:, 0].mean()
    assert dv[:, 1].mean() < 0.3 * dv[:, 0].mean()
    assert runs.stable.all()


def test_far_too_large_sigma_is_flagged_unstable_with_a_reason():
    ch = ChannelSpec(DelayModel("normal", mean=0.2, std=0.04), loss=0.02)
    res, _ = simulate(default_scenario(m2s=ch, sigma=200.0), record=False)
    assert not res.stable
    assert res.verdict.startswith("unstable: ")
    ok, _ = simulate(default_scenario(m2s=ch, sigma=0.0), record=False)
    assert ok.stable, ok.verdict


def test_integral_reconstruction_mode_is_exact_for_constant_delay_and_stays_bounded_under_jitter():
    a, _ = simulate(default_scenario(m2s=const(80), duration=3.0), record=False)
    b, _ = simulate(default_scenario(m2s=const(80), duration=3.0, reconstruction="integral"), record=False)
    assert b.F_err == pytest.approx(a.F_err, rel=1e-6) and b.x_s_final == pytest.approx(a.x_s_final, rel=1e-6)
    c, _ = simulate(default_scenario(reconstruction="integral", m2s=ChannelSpec(
        DelayModel("normal", mean=0.1, std=0.03), 0.1), duration=4.0), record=False)
    assert c.stable, c.verdict


def test_mixed_dt_batch_is_refused():
    with pytest.raises(ValueError):
        simulate_batch([default_scenario(), default_scenario(dt=0.002)])
