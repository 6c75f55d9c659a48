"""The one gain policy (master.policy), shared by the master core and the offline experiment: table
lookup, retarget hysteresis, log-b ramps, staleness, safety overrides; and bumpless switching in the
simulator."""

import math
from dataclasses import replace

import numpy as np
import pytest

from common.science.channel import ChannelSpec, DelayModel
from common.science.sim import Scenario, simulate_batch
from common.science.tasks import task
from master.experiment import offline_gains
from master.policy import GainPolicy, PolicyParams
from master.table import GainTable

S = 1_000_000_000


def table():
    return GainTable.from_path([0.02, 0.2], [(16.0, 0.0), (4.0, 2.0)], sigma_path=[0.0, 2.0], fallback=(10.0, 0.0))


def test_ramps_log_b_linearly_and_reaches_the_target():
    p = GainPolicy(table(), PolicyParams(ramp_s=0.5, ramp_rtts=0.0, sigma_rate=1e9))
    assert p.b == 10.0  # starts at the fallback
    bs = [p.update(int(k * 1e6), 0.2, int(k * 1e6)).b for k in range(2000)]
    lb = np.log(bs)
    # 10 -> 4 is 1.32 doublings at 0.5 s per doubling: ~0.66 s, straight in log b
    k_done = int(np.argmax(np.isclose(bs, 4.0)))
    assert 0.6 < k_done / 1000 < 0.72 and bs[-1] == 4.0
    steps = np.diff(lb[1:k_done])
    assert np.allclose(steps, steps[0], rtol=1e-6)


def test_retarget_hysteresis_ignores_small_forecast_noise():
    p = GainPolicy(table(), PolicyParams(retarget=0.1))
    p.update(0, 0.02, 0)
    changes = [p.update(int(k * 1e6), 0.02 * (1 + 0.05 * math.sin(k)), int(k * 1e6)).changed for k in range(1, 500)]
    assert not any(changes)


def test_stale_forecast_falls_back_and_link_down_forces_sigma_zero():
    pp = PolicyParams(ramp_s=0.0, ramp_rtts=0.0, sigma_rate=1e9, max_age_s=1.0)
    p = GainPolicy(table(), pp)
    p.update(0, 0.2, 0)
    g = p.update(1_000_000, 0.2, 0)
    assert (g.b, g.sigma) == (4.0, 2.0)
    g = p.update(int(1.5 * S), 0.2, 0)  # the newest sample is 1.5 s old
    assert (g.b, g.sigma) == (10.0, 0.0) and p.stale and "fallback" in g.changed
    g = p.update(int(1.6 * S), 0.2, int(1.6 * S))
    assert (g.b, g.sigma) == (4.0, 2.0)
    g = p.update(int(1.7 * S), 0.2, int(1.7 * S), link_up=False)
    assert g.sigma == 0.0 and g.b == 4.0  # b held while the link is down
    g = p.update(int(1.8 * S), 0.2, int(1.8 * S), observer_ok=False)
    assert g.sigma == 0.0
    assert p.update(int(3.0 * S), 0.2, int(3.0 * S)).sigma == 0.0  # holdoff 2 s
    assert p.update(int(3.9 * S), 0.2, int(3.9 * S)).sigma == 2.0


def test_sigma_path_mode_keeps_b_and_fixed_mode_needs_no_table():
    p = GainPolicy(table(), PolicyParams(mode="sigma_path", b=10.0, sigma_rate=1e9))
    p.update(0, 0.2, 0)
    g = p.update(1_000_000, 0.2, 0)  # 1 ms later: sigma moved at its (huge) rate
    assert (g.b, g.sigma) == (10.0, 2.0)
    f = GainPolicy(None, PolicyParams(mode="fixed", b=7.0, sigma=1.5, sigma_rate=1e9))
    assert (f.update(0, math.nan, None).b, f.update(1_000_000, math.nan, None).sigma) == (7.0, 1.5)
    with pytest.raises(ValueError, match="needs a gain table"):
        GainPolicy(None, PolicyParams())
    with pytest.raises(ValueError, match="policy task"):
        PolicyParams(task="juggle")


def _excursion(tn: str, d_ms: float, b0: float, b1: float, ramp: bool) -> float:
    """Force at the master outside the envelope of the two fixed-gain runs after a switch b0 -> b1 at
    3 s, relative to the largest operator force."""
    tk = task(tn)
    tab = GainTable.from_path([0.001, 1.0], [(b0, 0.0), (b1, 0.0)], fallback=(b0, 0.0))
    pol = GainPolicy(tab, PolicyParams(ramp_s=0.5 if ramp else 0.0, ramp_rtts=2.5 if ramp else 0.0))
    g = offline_gains(pol, lambda t: (0.0005 if t < 3.0 else 0.9, t), 8.0)
    base = Scenario(operator=tk.operator, wall=tk.wall, m2s=ChannelSpec(DelayModel("const", mean=d_ms / 1e3)),
                    duration=8.0)
    r = simulate_batch([replace(base, b=b0), replace(base, b=b1), replace(base, b=b0, gains=g)], record=True)
    F = r.series["F_m"]
    lo, hi = np.minimum(F[:, 0], F[:, 1]), np.maximum(F[:, 0], F[:, 1])
    out = np.maximum(F[:, 2] - hi, 0) + np.maximum(lo - F[:, 2], 0)
    return float(out[3000:].max() / np.abs(r.series["F_h"]).max())


@pytest.mark.parametrize("tn,d_ms", [("wall", 20), ("wall", 50), ("free", 20), ("free", 50)])
def test_a_ramped_switch_is_bumpless_and_an_abrupt_one_is_not(tn, d_ms):
    """b 10 -> 14 (the size of the shipped table's switches): ramped, the master's force leaves the
    envelope of the two fixed-gain runs by < 10 % of the operator force; abrupt, by > 10 %. (Large
    switches at long delays are not bumpless even ramped: 4 -> 14 at 150 ms leaves it by ~50 %;
    docs/science.md lists them.)"""
    assert _excursion(tn, d_ms, 10.0, 14.0, ramp=True) < 0.10
    assert _excursion(tn, d_ms, 10.0, 14.0, ramp=False) > 0.10
