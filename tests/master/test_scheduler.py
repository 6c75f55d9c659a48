"""Sigma scheduling: table lookup, bumpless rate limit, forced zero, and the passivity observer."""

import math

import numpy as np
import pytest

from master.scheduler import PassivityObserver, SchedulerParams, SigmaScheduler
from master.table import SigmaTable

MS = 1_000_000


def table(path=(0.0, 4.0, 4.0, 1.0), delays=(0.02, 0.1, 0.2, 0.4)):
    d = len(delays)
    z = np.zeros((d, 2))
    return SigmaTable(tuple(delays), (0.0, 4.0), z, z, z, z, np.zeros((d, 2), bool), {"name": "force"},
                      tuple(path), {})


def test_rate_limited_towards_the_table_value():
    s = SigmaScheduler(table(), SchedulerParams(rate=20.0))
    out = [s.update(k * MS, 0.1, True, True) for k in range(400)]
    sig = np.array([o[0] for o in out])
    assert sig[0] == 0.0 and np.all(np.diff(sig) <= 20.0 * 1e-3 + 1e-12)
    assert sig[150] == pytest.approx(3.0, abs=0.03) and sig[-1] == 4.0
    assert "0 -> 4" in out[0][1] and all(o[1] is None for o in out[1:])


def test_forced_to_zero_at_once():
    s = SigmaScheduler(table(), SchedulerParams(rate=20.0))
    for k in range(300):
        s.update(k * MS, 0.1, True, True)
    assert s.sigma == 4.0
    assert s.update(301 * MS, 0.1, False, True)[0] == 0.0  # link down: no ramp
    for k in range(302, 600):
        s.update(k * MS, 0.1, True, True)
    assert s.sigma == 4.0
    sig, why = s.update(601 * MS, 2.0, True, True)  # forecast far beyond the table: ramps to 0
    assert "outside table" in why and sig < 4.0
    assert s.update(602 * MS, math.nan, True, True)[0] < 4.0


def test_observer_trip_holds_sigma_at_zero():
    s = SigmaScheduler(table(), SchedulerParams(rate=1e6, holdoff_s=0.5))
    s.update(0, 0.1, True, True)
    assert s.update(MS, 0.1, True, True)[0] == 4.0
    assert s.update(2 * MS, 0.1, True, False)[0] == 0.0
    assert s.update(400 * MS, 0.1, True, True)[0] == 0.0  # still within the hold-off
    assert s.update(503 * MS, 0.1, True, True)[0] == 4.0


def test_passivity_observer_trips_only_when_the_correction_adds_energy():
    obs = PassivityObserver(1e-3)
    assert all(obs.update(1.0, 1.0) for _ in range(5000))  # no correction
    assert all(obs.update(1.0, 0.9) for _ in range(5000))  # correction removes energy
    tripped = [obs.update(1.0, 1.5) for _ in range(5000)]  # adds 0.625 W on 0.5 W received
    assert not all(tripped) and tripped[0]


def test_fixed_sigma_and_missing_table():
    s = SigmaScheduler(None, SchedulerParams(fixed=2.5, rate=1e9))
    assert s.update(0, math.nan, True, True)[0] == 0.0  # bumpless: starts from 0
    assert s.update(MS, math.nan, True, True)[0] == 2.5
    with pytest.raises(ValueError):
        SigmaScheduler(None, SchedulerParams())
