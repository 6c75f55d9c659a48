"""The headline experiment (master.experiment): gain schedules through the one policy, identical delay
sequences for every condition, the targets' arithmetic and the volatility class. The command's JSON, bad
inputs and the online run: tests/app/commands/test_experiment.py."""

from __future__ import annotations

import numpy as np
import pytest

from common.science.channel import DelayModel, realise
from common.science.sim import simulate
from master import DEFAULT_TABLE
from master.experiment import (
    CONDITIONS,
    ExperimentParams,
    is_volatile,
    load_replay,
    offline_gains,
    offline_scenarios,
    oracle_forecast,
    predictor_forecast,
    probe_samples,
    targets,
)
from master.policy import GainPolicy, PolicyParams
from master.table import GainTable


@pytest.fixture(scope="module")
def table() -> GainTable:
    return GainTable.load(DEFAULT_TABLE)


def test_probes_see_both_one_way_delays_and_loss():
    model = DelayModel("trace", mean=0.1, trace_s=(0.1, 0.3), step=1.0, hold=True)
    arrive, rtt = probe_samples(model, 2.0, 10.0, loss=0.0)
    assert np.all(np.diff(arrive) >= 0)
    i = np.argmin(np.abs(arrive - 1.0))
    assert rtt[i] == pytest.approx(200.0)
    assert 400.0 in np.round(rtt, 6)
    _, lossy = probe_samples(model, 20.0, 20.0, loss=0.3)
    assert 0.4 < np.mean(np.isnan(lossy)) < 0.6  # 1 - 0.7^2 = 0.51 lost one way or the other


def test_schedules_come_from_the_one_policy_with_its_staleness_rule():
    """The offline schedule is GainPolicy's output tick by tick: the oracle follows the delay (and
    ramps), the forecast-fed schedule falls back when its samples stop."""
    tab = GainTable.from_path([0.02, 0.2], [(16.0, 0.0), (4.0, 2.0)], fallback=(10.0, 0.0))
    model = DelayModel("trace", mean=0.1, trace_s=(0.02, 0.02) + (0.2,) * 6, step=1.0, hold=True)
    g = np.asarray(offline_gains(GainPolicy(tab, PolicyParams()), oracle_forecast(model, 0.5), 8.0))
    b_at = lambda t: g[np.searchsorted(g[:, 0], t, side="right") - 1, 1]  # noqa: E731
    # two doublings at 0.5 s + 2.5 RTT (0.4 s) each: 3 s of ramp from 1.5 s (0.5 s ahead of the step)
    assert b_at(1.0) == 16.0 and 4.0 < b_at(3.0) < 16.0 and b_at(4.6) == 4.0
    arrive = np.array([0.1, 0.2, 0.3])  # three probes, then silence
    fc = predictor_forecast("last", arrive, np.array([400.0, 400.0, 400.0]))
    g2 = np.asarray(offline_gains(GainPolicy(tab, PolicyParams(ramp_s=0.0, ramp_rtts=0.0)), fc, 3.0))
    b2 = lambda t: g2[np.searchsorted(g2[:, 0], t, side="right") - 1, 1]  # noqa: E731
    assert b2(0.5) == 4.0 and b2(2.0) == 10.0  # 1 s after the last sample: the fallback


def test_conditions_run_on_identical_delay_sequences(tmp_path, table, rtt_csv):
    rp = load_replay(rtt_csv(tmp_path / "syn.csv", [100, 300, 700, 200, 650, 800]), 3.0, 0.5)
    scs, keys, _ = offline_scenarios(table, [rp], ExperimentParams(duration_s=3.0, loss=0.05, task="free"))
    assert {k[2] for k in keys if isinstance(k[2], str)} == set(CONDITIONS) - {"best_fixed"}
    assert len({(s.m2s, s.channel_s2m, s.seed) for s in scs}) == 1
    n = scs[0].steps
    ref = [realise(scs[0].m2s, n, 0.001, scs[0].seed, d) for d in (0, 1)]
    for s in scs[1:]:
        for d, ch in ((0, s.m2s), (1, s.channel_s2m)):
            assert np.array_equal(realise(ch, n, 0.001, s.seed, d), ref[d])
    # the simulator replays the trace, interpolated: the held packet's age a at t solves a = T(t - a)
    _, rec = simulate(scs[0])
    age = rec.series["delay_m2s"][:, 0]
    model = scs[0].m2s.delay
    for t in (0.25, 0.8, 1.4, 2.2):
        a = 0.1
        for _ in range(50):
            a = model.mean_at(t - a)
        assert age[int(t * 1000)] == pytest.approx(a, abs=0.003), t


def test_targets_arithmetic():
    def g(**c):
        return {k: {"cost": v, "unstable": 0} for k, v in c.items()}

    t = targets({"volatile": g(plain=1.0, best_fixed=0.8, scheduled=0.66, oracle=0.64, sigma_path=0.9),
                 "steady": g(plain=1.0, best_fixed=0.9, scheduled=0.915, oracle=0.9, sigma_path=1.0)})
    assert t["volatile_scheduled_le_0.70_plain"]["ok"]
    # gains over best fixed: scheduled 17.5 %, oracle 20 %: 87.5 % captured
    assert t["volatile_captures_80pct_of_oracle_gain"]["ok"]
    assert t["volatile_oracle_le_0.85_best_fixed"]["ok"] and t["steady_scheduled_within_2pct_of_best_fixed"]["ok"]
    t = targets({"volatile": g(plain=1.0, best_fixed=0.8, scheduled=0.82, oracle=0.7, sigma_path=0.9)})
    assert not t["volatile_scheduled_le_best_fixed"]["ok"] and not t["volatile_captures_80pct_of_oracle_gain"]["ok"]


def test_volatile_class_is_p95_over_p5(tmp_path, rtt_csv):
    burst = load_replay(rtt_csv(tmp_path / "b.csv", [50] * 8 + [400, 900]), 10.0, 1.0)
    flat = load_replay(rtt_csv(tmp_path / "f.csv", [50, 55, 60, 52, 58, 50, 51, 59, 57, 53]), 10.0, 1.0)
    assert is_volatile(burst) and not is_volatile(flat)
