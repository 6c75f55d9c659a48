"""Watchdog on packet age (issue 8): a side whose own loop stalls 3 s (SIGSTOP, a host stall) while the
peer's packets queue up must not act on them when it resumes. The real cores with keyed links, driven
tick by tick through an in-memory channel with a constant delay; one clock for both, so a command's true
age is simply ``now - send_ns``."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from common.io.logschema import rows_array
from common.proto.link import Link
from common.science.sim import default_scenario
from master.core import MasterCore, MasterParams
from master.policy import GainPolicy, PolicyParams
from slave.core import SlaveCore, SlaveParams

KEY = bytes(range(32))
MS = 1_000_000
TIMEOUT_MS = 100.0


def run(stalled: str, stall_ticks: int = 3000, delay_ticks: int = 20, n: int = 6000, k_stall: int = 1500,
        dof: int = 1):
    sc = default_scenario()
    d = tuple(1.0 / (i + 1) for i in range(dof)) if dof > 1 else ()
    m = MasterCore(MasterParams(b=sc.b, plant=sc.plant, operator=sc.operator, timeout_ms=TIMEOUT_MS, dof=dof,
                                direction=d),
                   Link(7, KEY, "master", dof=dof),
                   GainPolicy(None, PolicyParams(mode="fixed", sigma=2.0, sigma_rate=1e9)))
    s = SlaveCore(SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall, timeout_ms=TIMEOUT_MS, dof=dof),
                  Link(7, KEY, "slave", dof=dof))
    q = {"m": deque(), "s": deque()}  # datagrams in flight *to* the master / the slave: (due tick, data)
    rows = {"m": [], "s": []}
    events = {"m": [], "s": []}
    for k in range(n):
        now = k * MS
        for name, core in (("m", m), ("s", s)):
            if name == stalled[0] and k_stall <= k < k_stall + stall_ticks:
                continue  # this process is stopped: it neither reads nor ticks; its queue fills
            while q[name] and q[name][0][0] <= k:
                core.receive(q[name].popleft()[1], now)
            out = core.tick(k, now)
            events[name] += [(k, e.kind, e.fields()) for e in out.events]
            rows[name].append(out.state)
            (q["s"] if name == "m" else q["m"]).append((k + delay_ticks, out.datagram))
    return {n_: rows_array(r) for n_, r in rows.items()}, events, m, s


@pytest.mark.parametrize("dof", [1, 6])
@pytest.mark.parametrize("stalled", ["slave", "master"])
def test_after_a_3s_stall_no_command_older_than_the_timeout_reaches_the_plant(stalled, dof):
    """The same at one axis and at six (issue 12: faults behave the same for n = 6)."""
    rows, events, m, s = run(stalled, dof=dof)
    me = stalled[0]
    st = rows[me]
    t = st["t_ns"]
    k_resume = int(np.nonzero(t >= 4500 * MS)[0][0])  # first tick after the stall
    live = (st["flags"].astype(int) & 1) == 0
    after = np.arange(len(st)) >= k_resume
    ages_ms = (t - st["peer_send_ns"]) / 1e6  # true age of the command held (acted on) at each live tick
    assert not live[k_resume], "the first tick after the stall must be safe (self-stall rule)"
    acted = live & after
    assert acted.sum() > 1000, "never resumed after the stall"
    oldest = float(ages_ms[acted].max())
    print(f"MEASURED stall_{stalled}_dof{dof} oldest_command_after_resume_ms={oldest:.1f} "
          f"resume_after_ms={(t[np.nonzero(acted)[0][0]] - t[k_resume]) / 1e6:.1f}")
    assert oldest <= TIMEOUT_MS, f"acted on a command {oldest:.0f} ms old after the stall"
    # resync: nothing sent while we were stopped is taken, however little it queued -- only what would
    # have arrived after we were back: the oldest command is one path delay old (20 ms)
    assert oldest <= 20.0 + 1.0, oldest
    # resumed within a couple of round trips (the peer must hear us again first)
    first_live = int(np.nonzero(acted)[0][0])
    assert (t[first_live] - t[k_resume]) / 1e6 <= 2 * 40 + 5
    kinds = [kind for _, kind, _ in events[me]]
    assert "stall" in kinds and kinds.count("resume") >= 2
    core = s if stalled == "slave" else m
    assert core.link.counters["late"] > 0
    # the integrals resynchronised: Delta restarts at 0 on the resume (no energy dumped into the port)
    assert np.abs(st["delta"][first_live]).max() < 1e-9


def test_without_stall_the_pair_runs_live_and_ages_stay_at_the_path_delay():
    rows, events, m, s = run("slave", stall_ticks=0)
    for name in ("m", "s"):
        st = rows[name]
        live = (st["flags"].astype(int) & 1) == 0
        assert live[100:].all()
        ages = (st["t_ns"][100:] - st["peer_send_ns"][100:]) / 1e6
        assert ages.max() == pytest.approx(20.0)  # the held command is exactly one path delay old
    assert s.link.counters["late"] == 0 and m.link.counters["late"] == 0


def test_both_sides_stalled_while_the_link_was_down_resume_when_it_returns():
    """Found by the netns SIGSTOP test (1 run in 9): the slave stopped 3 s, Zenoh dropped the session for
    6 s, the master stopped 3 s meanwhile. Each side then took only packets echoing one it sent after its
    stall, but each still echoed the other's pre-stall packets: neither ever resumed. Both must resume
    within a few round trips of the link's return, still taking nothing older than the timeout."""
    sc = default_scenario()
    m = MasterCore(MasterParams(b=sc.b, plant=sc.plant, operator=sc.operator, timeout_ms=TIMEOUT_MS),
                   Link(7, KEY, "master"), GainPolicy(None, PolicyParams(mode="fixed", sigma=2.0, sigma_rate=1e9)))
    s = SlaveCore(SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall, timeout_ms=TIMEOUT_MS), Link(7, KEY, "slave"))
    q = {"m": deque(), "s": deque()}
    rows = {"m": [], "s": []}
    stalled = {"s": range(1000, 4000), "m": range(5000, 8000)}
    down = range(2000, 9000)  # nothing crosses the link (the Zenoh session is gone)
    for k in range(12000):
        now = k * MS
        for name, core in (("m", m), ("s", s)):
            if k in stalled[name]:
                continue
            while q[name] and q[name][0][0] <= k:
                core.receive(q[name].popleft()[1], now)
            out = core.tick(k, now)
            rows[name].append(out.state)
            if k not in down:
                (q["s"] if name == "m" else q["m"]).append((k + 20, out.datagram))
    for name in ("m", "s"):
        st = rows_array(rows[name])
        t = st["t_ns"]
        live = (st["flags"].astype(int) & 1) == 0
        back = live & (t >= 9000 * MS)
        assert back.any(), f"{name} never resumed after the link returned"
        assert (t[np.nonzero(back)[0][0]] - 9000 * MS) / 1e6 <= 100, "resumed too late"
        ages = (t - st["peer_send_ns"]) / 1e6
        # throughout: never older than the timeout beyond the 20 ms path (the watchdog's rule; the last live
        # tick before a side goes safe holds a packet 100 + 20 ms old)
        assert ages[live].max() - 20.0 <= TIMEOUT_MS
        # after the return: what is acted on is fresh
        assert ages[back].max() <= TIMEOUT_MS, ages[back].max()
