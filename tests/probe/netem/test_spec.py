"""probe.netem.spec: the unit parsers, the spec's validation and JSON form, and the pure delay law
(constant, i.i.d. and correlated FIFO jitter, loss and duplication, trace replay)."""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest

from probe.netem.spec import NetemDelay, NetemSpec, parse_fraction, parse_ms

MS = 1_000_000


def test_parse_units():
    assert parse_ms("50ms") == 50 and parse_ms("0.05s") == 50 and parse_ms("500us") == 0.5
    assert parse_ms("7") == 7
    assert parse_fraction("1%") == 0.01 and parse_fraction("0.025") == 0.025
    with pytest.raises(ValueError, match="did you mean 2.5%"):  # one grammar: a bare loss is a fraction
        parse_fraction("2.5")
    for bad in ("fast", "-5ms", "5 m"):
        with pytest.raises(ValueError):
            parse_ms(bad)
    with pytest.raises(ValueError):
        parse_fraction("101%")


def test_spec_validation_and_json():
    with pytest.raises(ValueError, match="loss"):
        NetemSpec(loss=1.5)
    with pytest.raises(ValueError, match="delay_ms"):
        NetemSpec(delay_ms=math.nan)
    with pytest.raises(ValueError, match="unknown spec keys"):
        NetemSpec.from_json({"delay_ms": 1, "dleay": 2})
    s = NetemSpec(delay_ms=5, jitter_ms=1, loss=0.1, duplicate=0.2)
    assert NetemSpec.from_json(json.loads(json.dumps(s.to_json()))) == s


def test_constant_delay():
    m = NetemDelay(NetemSpec(delay_ms=20), 0, random.Random(0))
    assert m.decide(5 * MS) == [20 * MS]


def test_iid_jitter_is_normal_truncated_at_zero():
    m = NetemDelay(NetemSpec(delay_ms=10, jitter_ms=4, reorder=True), 0, random.Random(1))
    d = np.array([m.decide(0)[0] for _ in range(20000)]) / MS
    assert abs(d.mean() - 10) < 0.1 and abs(d.std() - 4) < 0.1
    m = NetemDelay(NetemSpec(delay_ms=1, jitter_ms=5, reorder=True), 0, random.Random(2))
    d = np.array([m.decide(0)[0] for _ in range(20000)])
    assert d.min() == 0 and (d == 0).mean() == pytest.approx(0.42, abs=0.02)  # P(N(1,5) < 0)


def test_default_jitter_is_correlated_and_fifo():
    """1 kHz packets with 20 ms jitter (tau 500 ms): the spread is as asked, consecutive delays are
    close (a queue's smooth delay), and no packet is due before the one sent ahead of it."""
    m = NetemDelay(NetemSpec(delay_ms=100, jitter_ms=20), 0, random.Random(1))
    sent = np.arange(60_000) * MS
    d = np.array([m.decide(int(t))[0] for t in sent])
    due = sent + d
    assert np.all(np.diff(due) >= 0)
    assert abs(d.mean() / MS - 100) < 8 and 12 < d.std() / MS < 28
    assert np.abs(np.diff(d)).mean() / MS < 0.2  # i.i.d. 20 ms jitter would move ~22 ms per packet
    iid = NetemDelay(NetemSpec(delay_ms=100, jitter_ms=20, reorder=True), 0, random.Random(1))
    di = np.array([iid.decide(int(t))[0] for t in sent[:5000]])
    assert (np.diff(sent[:5000] + di) < 0).mean() > 0.3  # the i.i.d. law reorders


def test_loss_and_duplicate_rates():
    m = NetemDelay(NetemSpec(delay_ms=1, loss=0.1, duplicate=0.2), 0, random.Random(3))
    out = [m.decide(0) for _ in range(20000)]
    lost = sum(not o for o in out) / len(out)
    dup = sum(len(o) == 2 for o in out) / sum(bool(o) for o in out)
    assert abs(lost - 0.1) < 0.01 and abs(dup - 0.2) < 0.015


def test_trace_replay_interpolates_like_the_simulator():
    t = np.array([0.0, 1.0, 2.0])
    r = np.array([20.0, 60.0, 100.0])
    m = NetemDelay(NetemSpec(), 0, random.Random(0), trace=(t, r))
    assert m.decide(250 * MS)[0] == pytest.approx(15 * MS)
    assert m.decide(1500 * MS)[0] == pytest.approx(40 * MS)


def test_trace_replay_step_hold_loop_and_loss():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    r = np.array([20.0, 60.0, np.nan, 100.0])
    m = NetemDelay(NetemSpec(trace_hold=True), 10 * 10**9, random.Random(0), trace=(t, r))
    t0 = 10 * 10**9
    assert m.decide(t0) == [10 * MS]
    assert m.decide(t0 + 999 * MS) == [10 * MS]
    assert m.decide(t0 + 1000 * MS) == [30 * MS]
    assert m.decide(t0 + 2500 * MS) == []  # a lost sample drops packets in its interval
    assert m.decide(t0 + 3500 * MS) == [50 * MS]
    assert m.decide(t0 + 4200 * MS) == [10 * MS]  # period 4 s: loops


def test_trace_replay_from_file(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("t_s,rtt_ms\n0,40\n0.5,80\n")
    m = NetemDelay(NetemSpec(trace=str(f), trace_hold=True), 0, random.Random(0))
    assert m.decide(0) == [20 * MS] and m.decide(600 * MS) == [40 * MS]

