"""A delay beyond the probe timeout must not freeze the gain schedule (found by the 2 s delay-step
fault test): every probe is lost, the predictor skips lost samples and keeps its last forecast, so the
policy treats a forecast no valid sample refreshed for ``max_age_s`` as missing: the table's fallback."""

import math

from common.proto.link import Link
from master.core import MasterCore, MasterParams
from master.policy import GainPolicy, PolicyParams
from master.table import GainTable
from probe.predictors import make_predictor
from tests.integration.faultlib import B_HI, SIGMA_HI, write_table

MS = 1_000_000


def _core(tmp_path, max_age_s=1.0) -> tuple[MasterCore, Link]:
    table = GainTable.load(write_table(tmp_path / "t.json"))
    core = MasterCore(MasterParams(), Link(7, None, "master", insecure=True),
                      GainPolicy(table, PolicyParams(sigma_rate=1e9, ramp_s=0.0, ramp_rtts=0.0, max_age_s=max_age_s)),
                      make_predictor("last"))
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
        sig.append((out.state.sigma, out.state.b))
        events += [e.kind for e in out.events]
    return sig, events


def test_lost_probes_fall_back_after_max_age(tmp_path):
    core, slave = _core(tmp_path, max_age_s=1.0)
    sig, _ = _run(core, slave, 0, 2000, rtt_ms=300.0)  # one-way 150 ms: (B_HI, SIGMA_HI) in the table
    assert sig[-1] == (SIGMA_HI, B_HI)
    sig, ev = _run(core, slave, 2000, 3000, rtt_ms=math.nan)  # every probe lost from here on
    assert "forecast_stale" in ev
    # still the table's gains within the max age, the fallback (10, 0) after it, for as long as no valid
    # sample comes
    assert sig[900] == (SIGMA_HI, B_HI) and all(s == (0.0, 10.0) for s in sig[1100:])
    sig, ev = _run(core, slave, 5000, 200, rtt_ms=300.0)  # samples again: fresh, the table's gains back
    assert "forecast_fresh" in ev and sig[-1] == (SIGMA_HI, B_HI)


def test_undated_samples_are_never_fresh(tmp_path):
    """A sample without a time cannot prove the forecast fresh: the policy stays on the fallback."""
    core, slave = _core(tmp_path)
    for k in range(1000):
        core.receive(slave.encode(k * MS, 0.0, 0.0, 0.0), k * MS)
        if k % 50 == 0:
            core.rtt(300.0)  # no timestamp
        out = core.tick(k, k * MS)
    assert (out.state.sigma, out.state.b) == (0.0, 10.0)
