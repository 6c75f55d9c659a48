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


# --- the adaptive spin margin (deterministic: fake clock and a sleep that oversleeps by a script) ---

from common.io.rtloop import AdaptiveSpin  # noqa: E402


class OversleepClock(FakeClock):
    """Each sleep ends `over(i)` ns later than asked (the kernel's wake-up lateness)."""

    def __init__(self, over):
        super().__init__()
        self.over, self.i = over, 0

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += int(s * 1e9) + self.over(self.i)
        self.i += 1


def test_adaptive_spin_follows_a_quantile_of_the_oversleep():
    a = AdaptiveSpin(250_000, min_ns=20_000, quantile=0.99, pad_ns=20_000, window=1000, every=100)
    assert a.margin_ns == 250_000  # nothing learned yet: the full margin
    for _ in range(99):
        a.observe(30_000)
    a.update()
    assert a.margin_ns == 250_000  # recomputed only every 100 wakes
    a.observe(30_000)
    a.update()
    assert a.margin_ns == 31_000 + 20_000  # the 1 us bin's upper edge + pad
    a.observe(180_000)  # one late wake in 200: within the 1 % the quantile leaves out
    for _ in range(99):
        a.observe(30_000)
    a.update()
    assert a.margin_ns == 51_000
    for i in range(1000):  # 3 % of wakes at 120 us: the 99 % quantile covers them
        a.observe(120_000 if i % 33 == 0 else 30_000)
    a.update()
    assert a.margin_ns == 141_000
    for _ in range(1000):
        a.observe(900_000)  # beyond the bound: clamped
    a.update()
    assert a.margin_ns == 250_000
    for _ in range(1000):
        a.observe(-5_000)  # a wake before the asked time counts as 0; the margin stops at min_ns
    a.update()
    assert a.margin_ns == 21_000
    b = AdaptiveSpin(250_000, min_ns=40_000, quantile=0.9, pad_ns=0, window=100, every=100)
    for i in range(100):
        b.observe(i * 1000)  # 0..99 us: 10 of them above 89 us
    b.update()
    assert b.margin_ns == 90_000


def test_adaptive_spin_rejects_bad_parameters():
    import pytest

    for kw in ({"quantile": 0.0}, {"quantile": 1.5}, {"window": 0}, {"every": 0}):
        with pytest.raises(ValueError):
            AdaptiveSpin(250_000, **kw)


def _run(clock, n=3000, **kw):
    t = Ticker(1000, spin_ns=250_000, clock=clock, sleep=clock.sleep, **kw)
    late = [now - (t.t0_ns + k * 1_000_000) for k, now in t.ticks(n)]
    return t, late


def test_ticker_spins_only_as_long_as_the_wake_up_lateness_needs():
    # wakes 40 us late, every 50th 110 us late (2 %, inside the 10 % the default 0.9 quantile leaves
    # out). The fixed 250 us margin busy-waits ~210 us per tick; the learned one (~40 us + 1 us bin +
    # 10 us pad) a fraction of that. Every tick still starts on time except the long wakes, which start
    # late by their excess over the margin (~60 us): no missed tick. (Each fake clock read costs 1 us.)
    def over(i):
        return 110_000 if i % 50 == 49 else 40_000

    fixed, late_f = _run(OversleepClock(over), n=2000, adaptive=False)
    ad, late_a = _run(OversleepClock(over), n=2000)
    sf, sa = fixed.stats(), ad.stats()
    assert sf.spin_us == 250 and max(late_f) < 5_000
    assert abs(sa.spin_us - (41 + 1 + 10)) <= 2
    late_a = late_a[100:]  # (the first 100 wakes use the full margin)
    assert sum(v > 5_000 for v in late_a) <= len(late_a) // 50 + 1 and max(late_a) < 70_000
    assert sa.overruns == 0 and sa.late == 0
    assert sf.spun_us > 190 and sa.spun_us < 0.2 * sf.spun_us, (sf.spun_us, sa.spun_us)


def test_ticker_adaptive_margin_follows_a_change_of_load_within_one_update():
    # quiet (10 us), then from sleep 500 on the machine is loaded: 200 us wakes. Until the next update
    # (every 100 wakes) the loaded wakes are late by their excess over the small margin; after the
    # quantile window holds more than 10 % loaded wakes the margin covers them.
    def over(i):
        return 10_000 if i < 500 else 200_000

    t, late = _run(OversleepClock(over), n=900)
    assert all(v > 100_000 for v in late[501:600])
    assert max(late[620:]) < 5_000
    assert abs(t.stats().spin_us - 211) <= 2


def test_ticker_without_adaptive_spins_the_fixed_margin():
    t, late = _run(OversleepClock(lambda i: 30_000), n=300, adaptive=False)
    assert t.adaptive is None and t.stats().spin_us == 250 and 210 < t.stats().spun_us < 225
