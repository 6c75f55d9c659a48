"""The real daemons in two network namespaces with delay injected on the veth link (probe.netem:
netem where the kernel has it, else NFQUEUE). Everything asserted is read back from the MCAP logs."""

import signal
import time

import numpy as np
import pytest

from app.pair import run_pair
from common.io.mcaplog import read_log
from tests.integration.faultlib import B_HI

pytestmark = [pytest.mark.root, pytest.mark.slow]

SIGMA_HI = 3.0


def _rows(log, topic):
    return log.channels[topic]


def test_delay_step_forecast_sigma_and_timing(tmp_path, table, require):
    require("iptables", "ip")
    duration, step_at = 10.0, 4.0
    res = run_pair(tmp_path / "run", table, duration, delay_ms=20, step_to_ms=150, step_at=step_at, jitter_frac=0.1,
                   mode="netns", extra_master=["--timeout-ms", "300"], extra_slave=["--timeout-ms", "300"])
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    assert res.t_up_ns is not None, res.stderr
    m, s = read_log(res.master_log), read_log(res.slave_log)
    assert not m.truncated and not s.truncated
    up = res.t_up_ns
    for log, topic in ((m, "/master/state"), (s, "/slave/state")):
        st = _rows(log, topic)
        sel = st["t_ns"] >= up
        span = (st["t_ns"][sel][-1] - st["t_ns"][sel][0]) / 1e9
        assert span > duration - 0.5
        assert sel.sum() - 1 >= 0.99 * 1000 * span, f"{topic}: {sel.sum()} ticks in {span:.2f} s"
    st = _rows(m, "/master/state")
    t = (st["t_ns"].astype(np.int64) - up) / 1e9
    dl = _rows(m, "/master/delay")
    td = (dl["t_ns"].astype(np.int64) - up) / 1e9
    before = dl["forecast_oneway_ms"][(td > 1.0) & (td < step_at - 0.3)]
    after = dl["forecast_oneway_ms"][td > step_at + 2.0]
    assert np.isfinite(before).all() and 14 < np.median(before) < 30, np.median(before)
    assert 120 < np.median(after) < 185, np.median(after)
    sig = st["sigma"]
    assert np.all(sig[(t > 1.0) & (t < step_at - 0.3)] == 0.0)
    reached = t[(t > step_at) & (sig >= SIGMA_HI - 1e-9)]
    assert reached.size and reached[0] - step_at < 3.0, "sigma did not follow the table after the step"
    assert np.all(sig[(t > reached[0] + 0.5) & (t < duration)] == SIGMA_HI)
    # b switched too, ramped in log b (bumpless), and the slave decoded with the b the packets carry
    b = st["b"]
    assert np.all(b[(t > 1.0) & (t < step_at - 0.3)] == 10.0)
    assert np.all(b[(t > reached[0] + 1.5) & (t < duration)] == B_HI)
    steps = np.abs(np.diff(np.log(b[t > step_at])))
    assert steps.max() < 0.01, "b jumped instead of ramping"
    ss = _rows(s, "/slave/state")
    assert np.max(ss["sigma"]) == SIGMA_HI and np.min(ss["b"]) == B_HI
    # stable: bounded forces, no watchdog trip, no observer trip
    assert np.max(np.abs(st["F"])) < 20 and np.max(np.abs(ss["F"])) < 20
    kinds = [e["kind"] for e in m.events] + [e["kind"] for e in s.events]
    assert "safe" not in kinds and "observer" not in kinds, kinds
    # the injector really delayed the traffic it saw
    assert all(v.get("delayed", 0) > 5000 or v.get("backend") == "netem" for v in res.injector.values()), res.injector


def test_watchdog_fires_when_the_master_is_killed(tmp_path, table, require):
    require("iptables", "ip")

    def kill_master(ctx):
        time.sleep(2.0)
        ctx.master.send_signal(signal.SIGKILL)

    res = run_pair(tmp_path / "run", table, 5.0, delay_ms=20, step_to_ms=None, jitter_frac=0.1, mode="netns",
                   during=kill_master)
    assert res.returncodes["master"] == -signal.SIGKILL and res.returncodes["slave"] == 0, res.stderr
    s = read_log(res.slave_log)
    st = s.channels["/slave/state"]
    safe = st["safe"].astype(bool)
    seq = st["peer_seq"]
    live = np.nonzero(~safe)[0]
    assert live.size > 1000, "teleoperation never ran"
    first_safe = live[-1] + 1
    assert first_safe < len(st) and safe[first_safe:].all(), "slave did not stay safe after the master died"
    # the last tick at which a new master packet was taken
    last_rx = np.nonzero(np.diff(seq[: first_safe].astype(np.int64)) != 0)[0][-1] + 1
    gap_ms = (int(st["t_ns"][first_safe]) - int(st["t_ns"][last_rx])) / 1e6
    prev_ms = (int(st["t_ns"][first_safe - 1]) - int(st["t_ns"][last_rx])) / 1e6
    # the watchdog fires at the first tick at which the held packet is older than the timeout beyond the
    # path delay (issue 8: packet age, not arrival; with 2 ms of jitter the last packet may have queued a
    # little, so the gap after its arrival can be a little under 100 ms: measured 98-100 ms)
    from tests.integration.faultlib import held_age_ms, watchdog_on_time

    assert watchdog_on_time(st, first_safe, 100.0, tol_ms=3.0), \
        f"safe at {gap_ms:.2f} ms (age {held_age_ms(st, first_safe):.2f} ms), previous tick at {prev_ms:.2f} ms"
    # never early: the gap after its arrival plus what it had already queued beyond the fastest path
    queued_ms = held_age_ms(st, last_rx)
    assert gap_ms + queued_ms > 100.0 - 1.5, f"safe {gap_ms:.2f} ms after a packet that had queued {queued_ms:.2f} ms"
    assert gap_ms < 150.0, f"safe state only {gap_ms:.2f} ms after the last packet"
    assert any(e["kind"] == "safe" for e in s.events)
    # brought to rest
    assert abs(st["xdot"][-1]) < 1e-3 and abs(st["F"][-1]) < 0.05
