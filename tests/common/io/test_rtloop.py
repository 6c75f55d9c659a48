"""Ticker: tick counting and overrun accounting (fake clock), plus a real short run with sanity bounds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from common.io.rtloop import Ticker, try_realtime


class FakeClock:
    def __init__(self, t: int = 1_000_000):
        self.t = t
        self.slept = []

    def __call__(self) -> int:
        self.t += 1_000  # every read costs 1 us: the spin loop terminates
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += int(s * 1e9)


def test_fake_clock_counts_ticks_and_schedule():
    c = FakeClock()
    t = Ticker(1000, spin_ns=200_000, clock=c, sleep=c.sleep)
    seen = list(t.ticks(50))
    assert [k for k, _ in seen] == list(range(50))
    t0 = t.t0_ns
    for k, now in seen:
        assert 0 <= now - (t0 + k * 1_000_000) < 10_000  # started at its deadline (+ a few fake reads)
    assert all(s < 1e-3 for s in c.slept) and c.slept  # slept, then spun
    st = t.stats()
    assert st.ticks == 50 and st.overruns == 0 and st.max_us < 10


def test_fake_clock_overrun_skips_and_counts():
    c = FakeClock()
    t = Ticker(1000, clock=c, sleep=c.sleep)
    ks = []
    for k, _ in t.ticks(10):
        ks.append(k)
        if k == 3:
            c.t += 3_500_000  # work took 3.5 periods: deadlines 4, 5, 6 are gone
    assert ks == [0, 1, 2, 3, 6, 7, 8, 9, 10, 11]
    st = t.stats()
    assert st.overruns == 2  # 4 and 5 skipped; 6 runs late
    assert st.max_us > 400  # tick 6 started ~0.5 ms late


def test_stop_ends_the_loop():
    c = FakeClock()
    t = Ticker(1000, clock=c, sleep=c.sleep)
    n = 0
    for _k, _ in t.ticks():
        n += 1
        if n == 7:
            t.stop()
    assert n == 7


def test_real_clock_short_run_sanity():
    t = Ticker(1000)
    t0 = time.monotonic()
    n = sum(1 for _ in t.ticks(300))
    el = time.monotonic() - t0
    st = t.stats()
    assert n == 300 and st.ticks == 300
    assert 0.25 < el < 3.0  # 0.3 s nominal; generous on a shared 2-core box
    assert st.p50_us <= st.p99_us <= st.max_us
    assert 0 <= st.p50_us < 5000


def test_try_realtime_reports_what_it_got():
    # in a child, so this test process keeps its normal policy
    code = ("from common.io.rtloop import try_realtime; import json; "
            "print(json.dumps(try_realtime(10, {0})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    got = json.loads(out.stdout)
    assert got["cpus"] == [0]
    if os.geteuid() == 0:
        assert got["policy"] in ("SCHED_FIFO", "SCHED_OTHER")  # containers may refuse even root
        if got["policy"] == "SCHED_OTHER":
            assert got["errors"]
    else:
        assert got["policy"] == "SCHED_OTHER" and got["errors"]
    assert try_realtime(0)["policy"] == "SCHED_OTHER"
