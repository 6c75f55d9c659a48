"""A delay beyond the probe timeout must not freeze the sigma schedule (found by the 2 s delay-step
fault test): every probe is lost, the predictor skips lost samples and keeps its last forecast, so the
master core treats a forecast no valid sample refreshed for ``forecast_max_age_ms`` as missing."""

import math

from common.link import Link
from master.core import MasterCore, MasterParams
from master.scheduler import SchedulerParams, SigmaScheduler
from master.table import SigmaTable
from probe.predictors import make_predictor
from tests.integration.faultlib import SIGMA_HI, write_table

MS = 1_000_000


def _core(tmp_path, **kw) -> tuple[MasterCore, Link]:
    table = SigmaTable.load(write_table(tmp_path / "t.json"))
    core = MasterCore(MasterParams(**kw), Link(7, None, "master", insecure=True),
                      SigmaScheduler(table, SchedulerParams(rate=1e9)), make_predictor("last"))
    return core, Link(7, None, "slave", insecure=True)


def _run(core, slave, k0, n, rtt_ms=None, every=50):
    """n ticks with a slave packet each tick; an RTT sample every ``every`` ticks (NaN = lost)."""
    sig, events = [], []
    for k in range(k0, k0 + n):
        now = k * MS
        core.receive(slave.encode(now, 0.0, 0.0, 0.0), now)
        if rtt_ms is not None and k % every == 0:
            core.rtt(rtt_ms, now)
        out = core.tick(k, now)
        sig.append(out.state[14])
        events += [e for e, _ in out.events]
    return sig, events


def test_lost_probes_force_sigma_to_zero_after_max_age(tmp_path):
    core, slave = _core(tmp_path, forecast_max_age_ms=1000.0)
    sig, _ = _run(core, slave, 0, 2000, rtt_ms=300.0)  # one-way 150 ms: SIGMA_HI in the table
    assert sig[-1] == SIGMA_HI
    sig, ev = _run(core, slave, 2000, 3000, rtt_ms=math.nan)  # every probe lost from here on
    assert "forecast_stale" in ev
    # still SIGMA_HI within the max age, 0 after it, and 0 for as long as no valid sample comes
    assert sig[900] == SIGMA_HI and all(s == 0.0 for s in sig[1100:])
    sig, ev = _run(core, slave, 5000, 200, rtt_ms=300.0)  # samples again: fresh, table sigma back
    assert "forecast_fresh" in ev and sig[-1] == SIGMA_HI


def test_undated_samples_keep_the_old_behaviour(tmp_path):
    core, slave = _core(tmp_path)
    for k in range(1000):
        core.receive(slave.encode(k * MS, 0.0, 0.0, 0.0), k * MS)
        if k % 50 == 0:
            core.rtt(300.0)  # no timestamp: staleness is not tracked
        out = core.tick(k, k * MS)
    assert out.state[14] == SIGMA_HI and not core.forecast_stale
