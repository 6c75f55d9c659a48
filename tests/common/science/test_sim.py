"""The simulator: passivity, analytic steady state, zero delay = direct coupling, batch == single,
eq. (5) under loss and jitter, drift correction after delay steps, gain schedules (b switching is
passive; ramps are bumpless) and the windowed stability verdict (the tasks: test_tasks.py)."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.science.channel import ChannelSpec, DelayModel
from common.science.plant import OperatorProfile, PlantParams, Wall
from common.science.sim import Scenario, default_scenario, simulate, simulate_batch
from common.science.tasks import TASK_NAMES, task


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
    assert res.generated_u <= 1e-8 and res.generated_v <= 1e-8  # the observers agree
    # 2 s are too few round trips at the longer delays to judge; never unstable
    assert res.stable or res.verdict.startswith("inconclusive"), res.verdict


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
    """i.i.d. jitter (90 % of packets overtaken) plus 10 % loss, 3 seeds: eq. (5) keeps the integral
    mismatch Delta well below its sigma = 0 random walk, both ways."""
    ch = ChannelSpec(DelayModel("iid", mean=0.1, std=0.02), loss=0.1)
    runs = simulate_batch([default_scenario(m2s=ch, sigma=s, duration=6.0, seed=k)
                           for k in range(3) for s in (0.0, 5.0)], record=True)
    for key in ("delta_u", "delta_v"):
        d = np.abs(runs.series[key][1000:]).mean(axis=0).reshape(3, 2)
        assert d[:, 1].sum() < 0.6 * d[:, 0].sum(), (key, d)
    assert runs.stable.all()


def test_sigma_at_both_ports_removes_the_drift_of_a_delay_step():
    """The issue's measurement: free motion with the delay stepping 20 -> 150 -> 20 ms leaves the slave
    offset from the master at rest (sigma = 0: 17.7 mm here); sigma = 4 at both ports removes it
    (0.05 mm); at the slave only it does not (11 mm)."""
    tk = task("free")
    ch = ChannelSpec(DelayModel.parse("steps:20ms@0s,150ms@2.5s,20ms@4s"))
    r = simulate_batch([Scenario(sigma=s, sigma_master=sm, operator=tk.operator, wall=tk.wall, m2s=ch,
                                 duration=9.6) for s, sm in ((0.0, True), (4.0, True), (4.0, False))])
    drift = r.metrics["drift"] * 1e3  # mm, at rest at the end of the run
    assert drift[0] > 10 and drift[1] < 0.5 and drift[2] > 5, drift


def test_switching_b_is_passive_under_constant_delay():
    """Wave power (u^2 - v^2)/2 = F xdot does not depend on b, and each packet carries the b it was
    encoded with: random b in [2, 200] every 100 ms over a 100 ms delay generates no energy in either
    direction (the observer's balance stays at rounding level)."""
    rng = np.random.default_rng(4)
    gains = tuple((0.1 * i, float(np.exp(rng.uniform(np.log(2), np.log(200)))), 0.0) for i in range(60))
    for name in TASK_NAMES:
        tk = task(name)
        res, _ = simulate(Scenario(operator=tk.operator, wall=tk.wall, m2s=const(100), duration=6.0, gains=gains),
                          record=False)
        assert res.generated_u < 1e-8 and res.generated_v < 1e-8, (name, res.generated_u, res.generated_v)
        assert res.stable, res.verdict


def test_the_slave_decodes_with_the_b_of_the_packet_it_holds():
    sc = Scenario(m2s=const(50), duration=1.0, gains=((0.0, 10.0, 0.0), (0.5, 20.0, 0.0)))
    _, batch = simulate(sc)
    bm, bs = batch.series["b_m"][:, 0], batch.series["b_s"][:, 0]
    assert bm[499] == 10.0 and bm[500] == 20.0
    assert bs[549] == 10.0 and bs[550] == 20.0  # 50 ms later: the first packet with b = 20 arrives


def test_constant_gain_schedule_equals_fixed_gains():
    a, _ = simulate(default_scenario(b=14.0, sigma=2.0, duration=2.0), record=False)
    b, _ = simulate(default_scenario(duration=2.0, gains=((0.0, 14.0, 2.0),)), record=False)
    assert a == b


def _stable_at(scs, dur):
    return simulate_batch([replace(sc, duration=dur) for sc in scs]).stable


@pytest.mark.slow
def test_verdict_does_not_flip_with_run_length_on_the_default_grid():
    """The verdict compares the observers' net energy drop with a rate x time plus a fluctuation
    allowance, so a stationary run gets the same verdict at 10 s and 30 s on the table's whole default
    grid (the old cumulative rule flipped at 100 ms for sigma = 34.6)."""
    from master.table import TableSpec

    grid, _ = TableSpec().scenarios()
    short = simulate_batch([replace(sc, duration=10.0) for sc in grid])
    long_ = simulate_batch([replace(sc, duration=30.0) for sc in grid])
    # never stable at 10 s and unstable at 30 s
    flips = [(g.m2s.delay.mean, g.b, g.sigma, g.operator.kind) for g, a, b in zip(grid, short.stable, long_.stable)
             if a and not b]
    assert not flips, flips
    # where both verdicts are conclusive they agree; inconclusive only at long delays (few round trips)
    both = (short.metrics["conclusive"] > 0) & (long_.metrics["conclusive"] > 0)
    assert np.array_equal(short.stable[both], long_.stable[both])
    inconclusive = [g.m2s.delay.mean for g, c in zip(grid, short.metrics["conclusive"]) if not c]
    assert min(inconclusive, default=1.0) >= 0.4, sorted(set(inconclusive))


def test_chatter_is_unstable_at_both_lengths():
    """The seed's i.i.d. jitter at 200 +- 40 ms (2 % loss): sigma = 20 pumps energy in (~19 mW
    sustained) and sigma = 200 diverges, at 10 s and at 30 s; sigma = 0 is stable at both. With FIFO
    delay of the same spread sigma = 200 is stable and only sigma = 1000 chatters (the seed's falling
    sigma limit is an artefact of packets overtaking each other)."""
    for spec, sigmas, want in (("iid:200ms,40ms", (0.0, 20.0, 200.0), [True, False, False]),
                               ("normal:200ms,40ms", (0.0, 200.0, 1000.0), [True, True, False])):
        ch = ChannelSpec(DelayModel.parse(spec), loss=0.02)
        scs = [default_scenario(m2s=ch, sigma=s) for s in sigmas]
        for dur in (10.0, 30.0):
            assert _stable_at(scs, dur).tolist() == want, (spec, dur)


def test_far_too_large_sigma_is_flagged_unstable_with_a_reason():
    ch = ChannelSpec(DelayModel("iid", mean=0.2, std=0.04), loss=0.02)
    res, _ = simulate(default_scenario(m2s=ch, sigma=200.0), record=False)
    assert not res.stable
    assert res.verdict.startswith("unstable: ") and "diverged" in res.verdict
    ok, _ = simulate(default_scenario(m2s=ch, sigma=0.0), record=False)
    assert ok.stable, ok.verdict


def test_integral_reconstruction_mode_is_exact_for_constant_delay_and_stays_bounded_under_jitter():
    a, _ = simulate(default_scenario(m2s=const(80), duration=3.0), record=False)
    b, _ = simulate(default_scenario(m2s=const(80), duration=3.0, reconstruction="integral"), record=False)
    assert b.F_err == pytest.approx(a.F_err, rel=1e-6) and b.x_s_final == pytest.approx(a.x_s_final, rel=1e-6)
    c, _ = simulate(default_scenario(reconstruction="integral", m2s=ChannelSpec(
        DelayModel("iid", mean=0.1, std=0.03), 0.1), duration=4.0), record=False)
    assert c.stable, c.verdict


def test_mixed_dt_batch_is_refused():
    with pytest.raises(ValueError):
        simulate_batch([default_scenario(), default_scenario(dt=0.002)])


# --- several axes (Scenario.dof): independent wave channels sharing the packets ---

D3 = (3.0, -4.0, 12.0)  # |D3| = 13: the unit direction's components are 3/13, -4/13, 12/13
U3 = np.array(D3) / 13.0


def _axis_runs(sc3: Scenario):
    """The 1-DOF scenarios whose side-by-side runs a 3-axis step scenario must equal: axis i's operator
    pushes with amplitude A d_i."""
    d, op = sc3.unit_direction, sc3.operator
    return [replace(sc3, dof=1, direction=(), operator=replace(op, amplitude=op.amplitude * d[i]))
            for i in range(sc3.dof)]


@pytest.mark.parametrize("mode", ["hold", "integral", "gains"])
def test_three_axes_equal_three_one_axis_runs_bit_for_bit(mode):
    """A step of amplitude A along d pushes axis i with A d_i (one product, the same float as a 1-DOF step of
    amplitude A d_i); the box wall, the channel and eq. (5) act per axis, so each axis of the (C, 3) run is
    the 1-DOF run of its own, to the bit, in every series and per-axis metric."""
    ch = ChannelSpec(DelayModel("iid", mean=0.08, std=0.02), loss=0.05)
    kw = dict(m2s=ch, duration=2.0, wall=Wall(500.0, 2.0, 0.01), dof=3, direction=D3,
              reconstruction="integral" if mode == "integral" else "hold")
    if mode == "gains":
        kw["gains"] = ((0.0, 8.0, 1.0), (0.7, 30.0, 4.0), (1.3, 12.0, 0.0))
    scs = [Scenario(sigma=2.0, seed=3, pc=True, **kw), Scenario(sigma=0.0, b=25.0, seed=5, **kw)]
    r3 = simulate_batch(scs, record=True)
    for c, sc in enumerate(scs):
        ones = simulate_batch(_axis_runs(sc), record=True)
        for k in ("F_h", "F_m", "F_s", "F_env", "x_m", "x_s", "xdot_s", "u_m", "v_s", "delta_u", "balance_v"):
            assert np.array_equal(r3.series[k][:, c, :], ones.series[k]), (mode, c, k)
        assert np.array_equal(r3.series["energy_axes"][:, c, :], ones.series["energy"]), (mode, c)
        for k, v in r3.axes.items():
            assert np.array_equal(v[c], ones.metrics[k]), (mode, c, k)
        assert np.array_equal(r3.series["b_s"][:, c], ones.series["b_s"][:, 0])
    assert np.all(np.abs(r3.axes["x_s_final"]) > 1e-3)  # every axis moved


def test_a_track_hand_along_one_axis_moves_that_axis_as_a_one_axis_run():
    op = OperatorProfile("track", points=((0.0, 0.0), (0.5, 0.04), (1.2, 0.01)))
    sc = Scenario(operator=op, m2s=const(40), duration=1.5, dof=3, direction=(0.0, 5.0, 0.0), sigma=1.0)
    _, r3 = simulate(sc)
    _, r1 = simulate(replace(sc, dof=1, direction=()))
    for k in ("x_m", "x_s", "F_h", "F_m"):
        assert np.array_equal(r3.series[k][:, 0, 1], r1.series[k][:, 0]), k
        assert not r3.series[k][:, 0, [0, 2]].any(), k
    assert r1.series["x_s"][:, 0].max() > 0.02


def test_the_scalar_metrics_of_several_axes_are_norms_and_totals():
    sc = Scenario(m2s=ChannelSpec(DelayModel("normal", mean=0.05, std=0.01)), duration=2.0, sigma=1.0,
                  dof=3, direction=D3, wall=Wall(800.0, 2.0, 0.005))
    res, batch = simulate(sc)
    ax = {k: np.array(v) for k, v in res.axes.items()}
    assert res.dof == 3 and set(ax) == set(batch.axes)
    for k in ("x_m_final", "x_s_final", "F_m_final", "F_s_final", "delta_u_final", "delta_v_final"):
        assert getattr(res, k) == pytest.approx(np.linalg.norm(ax[k]), rel=1e-12), k
    assert res.drift == pytest.approx(np.linalg.norm(ax["x_s_final"] - ax["x_m_final"]), rel=1e-12)
    # RMS of the mismatch vector: the squares add over the axes
    for k in ("F_rms", "xdot_rms", "pos_rms"):
        assert getattr(res, k) == pytest.approx(np.linalg.norm(ax[k]), rel=1e-9), k
    # the largest norm lies between the largest axis and the norm of the per-axis maxima
    for k in ("F_err", "xdot_err"):
        assert ax[k].max() <= getattr(res, k) <= np.linalg.norm(ax[k]) * (1 + 1e-12), k
    assert res.energy_through == pytest.approx(ax["energy_through"].sum(), rel=1e-12)
    E = batch.series["energy"][:, 0]
    assert np.allclose(E, batch.series["energy_axes"][:, 0, :].sum(axis=1), rtol=0, atol=1e-12)
    assert res.energy_min == E.min() and res.energy_min >= ax["energy_min"].sum() - 1e-12
    d = res.as_dict()
    assert d["axes"]["F_err"] == list(res.axes["F_err"])
    assert res.stable, res.verdict


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    pts=st.lists(st.tuples(st.floats(0, 1.5), st.floats(-5, 5)), min_size=1, max_size=5),
    delay_ms=st.integers(0, 200),
    direction=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.1, 1)),
)
def test_constant_delay_is_passive_per_axis_and_in_total(pts, delay_ms, direction):
    op = OperatorProfile("script", points=tuple(sorted(pts)))
    sc = Scenario(sigma=0.0, operator=op, m2s=const(delay_ms), duration=1.5, wall=Wall(800.0, 2.0, 0.02),
                  dof=3, direction=direction)
    res, batch = simulate(sc)
    scale = 1e-9 * (1 + res.energy_through)
    E_ax = batch.series["energy_axes"][:, 0, :]
    assert E_ax.min() >= -scale, f"an axis generated {-E_ax.min()} J"
    assert batch.series["energy"][:, 0].min() >= -scale
    assert max(res.axes["generated_u"] + res.axes["generated_v"]) <= 1e-8
    assert res.generated_u <= 1e-8 and res.generated_v <= 1e-8


def test_under_jitter_the_controller_keeps_every_axis_passive():
    """i.i.d. jitter and sigma = 10 make each axis's channel generate energy; the passivity controller clips
    every axis's wave, so each axis's observer (and the total) stays at its slack."""
    ch = ChannelSpec(DelayModel("iid", mean=0.1, std=0.03), loss=0.05)
    kw = dict(m2s=ch, sigma=10.0, duration=3.0, dof=3, direction=D3, operator=OperatorProfile("sine", 3.0, period=0.8))
    r = simulate_batch([Scenario(pc=False, **kw), Scenario(pc=True, **kw)])
    g_off = r.axes["generated_u"][0] + r.axes["generated_v"][0]
    g_on = r.axes["generated_u"][1] + r.axes["generated_v"][1]
    assert np.all(g_off > 1e-4), g_off
    assert np.all(g_on < 1e-6), g_on
    # the total observer cannot see more than the axes' deficits together
    tot = r.metrics["generated_u"] + r.metrics["generated_v"]
    assert np.all(tot <= (r.axes["generated_u"] + r.axes["generated_v"]).sum(axis=1) + 1e-12)
    assert tot[1] < 1e-6 and tot[0] > 1e-4


def test_several_axes_alone_equal_inside_a_batch_and_are_checked():
    scs = [default_scenario(duration=1.0, dof=2, direction=(1.0, 1.0), sigma=s, seed=s) for s in (0, 3)]
    batch = simulate_batch(scs)
    for i, sc in enumerate(scs):
        alone, _ = simulate(sc, record=False)
        assert alone == batch.run(i)
    with pytest.raises(ValueError, match="dof"):
        simulate_batch([default_scenario(), default_scenario(dof=2)])
    for bad in (dict(dof=0), dict(dof=2, direction=(1.0, 0.0, 0.0)), dict(dof=2, direction=(0.0, 0.0))):
        with pytest.raises(ValueError):
            default_scenario(**bad)
    one, _ = simulate(default_scenario(duration=0.5), record=False)
    assert one.axes is None and one.dof == 1 and "axes" not in one.as_dict()
    assert hash(default_scenario(dof=2, direction=[0.0, 1.0])) == hash(default_scenario(dof=2, direction=(0.0, 1.0)))
