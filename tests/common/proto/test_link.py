"""The sans-I/O link driven with literal timestamps and an in-memory lossy, delaying channel."""

from __future__ import annotations

import random

import pytest

from common.proto.link import Link
from common.wire.packet import FLAG_BYE, FLAG_SAFE, SIZE

KEY = b"k" * 32
MS = 1_000_000


def pair(**kw):
    """A master and a slave link half-way through the epoch handshake, as if the master had heard one
    slave packet: its first packet proves itself to the slave (tests/common/proto/test_fresh.py runs the
    handshake itself)."""
    m, s = Link(7, KEY, "master", **kw), Link(7, KEY, "slave", **kw)
    m.candidate_epoch = s.epoch
    return m, s


class Wire:
    """In-memory one-way channel: datagrams arrive ``delay`` ns after sending unless lost."""

    def __init__(self, delay_ns: int | None = None, loss: float = 0.0, seed: int = 1):
        self.delay_ns, self.loss = delay_ns, loss
        self.rng = random.Random(seed)
        self.in_flight: list[tuple[int, bytes]] = []

    def send(self, now_ns: int, data: bytes, delay_ns: int | None = None) -> None:
        if self.rng.random() >= self.loss:
            self.in_flight.append((now_ns + (self.delay_ns if delay_ns is None else delay_ns), data))

    def deliver(self, now_ns: int) -> list[bytes]:
        due = sorted((x for x in self.in_flight if x[0] <= now_ns), key=lambda x: x[0])
        self.in_flight = [x for x in self.in_flight if x[0] > now_ns]
        return [d for _, d in due]


def transfer(a: Link, b: Link, delay_ns: int, loss: float, ticks: int, period_ns: int = MS, seed: int = 1):
    """Both sides send one packet per tick for ``ticks`` ticks; returns the packets each side accepted."""
    ab, ba = Wire(delay_ns, loss, seed), Wire(delay_ns, loss, seed + 1)
    got_a, got_b = [], []
    for k in range(ticks):
        now = 10 * MS + k * period_ns
        for d in ab.deliver(now):
            if (p := b.receive(d, now)) is not None:
                got_b.append(p)
        for d in ba.deliver(now):
            if (p := a.receive(d, now)) is not None:
                got_a.append(p)
        ab.send(now, a.encode(now, wave=k * 1.0, integral=k * 0.5, sigma=1.0))
        ba.send(now, b.encode(now, wave=-k * 1.0, integral=-k * 0.5, sigma=1.0, seq=k))
    return got_a, got_b


def test_seq_and_echo_and_inband_rtt_exact():
    m, s = pair()
    d1 = m.encode(100, 0.1, 0.0, 0.0)
    assert len(d1) == SIZE and m.next_seq == 1
    p = s.receive(d1, 100 + 5 * MS)  # 5 ms one way
    assert p.seq == 0 and p.send_ns == 100 and not p.has_echo
    assert s.last_rx_ns == 100 + 5 * MS
    d2 = s.encode(100 + 7 * MS, 0.2, 0.0, 0.0)  # slave holds it 2 ms before replying
    q = m.receive(d2, 100 + 13 * MS)  # 6 ms back
    assert q.has_echo and q.echo_seq == 0 and q.echo_send_ns == 100 and q.echo_dwell_ns == 2 * MS
    assert m.last_rtt_ns == 11 * MS  # 5 + 6, the slave's 2 ms dwell removed
    assert list(m.rtt_samples) == [(100 + 13 * MS, 11 * MS)]
    assert s.last_rtt_ns is None  # no echo of its packets yet


def test_symmetric_delay_gives_twice_one_way():
    m, s = pair()
    got_m, got_s = transfer(m, s, delay_ns=20 * MS, loss=0.0, ticks=300)
    # the slave's first 20 packets left before it had heard the master: they cannot prove their freshness
    assert len(got_s) == 280 and len(got_m) == 260
    # each RTT sample: 20 ms each way, dwell removed exactly, so 40 ms give or take nothing
    assert {r for _, r in m.rtt_samples} == {40 * MS}
    assert {r for _, r in s.rtt_samples} == {40 * MS}
    assert m.counters["ok"] == 260 and m.counters.drops() == m.counters["unproven"] == 20


def test_loss_is_not_counted_as_drop_and_rtt_survives():
    m, s = pair()
    got_m, got_s = transfer(m, s, delay_ns=3 * MS, loss=0.3, ticks=1000)
    assert 600 < len(got_s) < 800
    assert s.counters.drops() == 0
    # with losses the echoed packet may be older, but the dwell compensates: still 6 ms exactly
    assert {r for _, r in m.rtt_samples} == {6 * MS}
    seqs = [p.seq for p in got_s]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_reordered_late_packet_is_stale_and_duplicate_is_refused():
    m, s = pair()
    d0 = m.encode(0, 0.0, 0.0, 0.0)
    d1 = m.encode(MS, 1.0, 0.0, 0.0)
    assert s.receive(d1, 2 * MS).seq == 1
    assert s.receive(d0, 3 * MS) is None and s.counters["stale"] == 1
    assert s.receive(d1, 4 * MS) is None and s.counters["duplicate"] == 1
    assert s.last_rx_ns == 2 * MS  # refused packets do not feed the watchdog


def test_reflected_own_packet_and_wrong_key_and_session():
    m, s = pair()
    d = m.encode(0, 1.0, 0.0, 0.0)
    assert m.receive(d, 1) is None and m.counters["direction"] == 1
    assert Link(7, b"x" * 32, "slave").receive(d, 1) is None
    assert Link(8, KEY, "slave").receive(d, 1) is None
    assert s.receive(b"garbage", 1) is None and s.counters["length"] == 1
    assert s.receive(d, 1) is not None


def test_flags_pass_through_and_a_restarted_peer_proves_its_new_epoch():
    m, s = pair()
    for k in range(5):
        s.receive(m.encode(k * MS, 0.0, 0.0, 0.0, flags=FLAG_SAFE if k == 4 else 0), k * MS + 1)
    assert s.peer.safe and s.peer.seq == 4
    bye = m.encode(5 * MS, 0.0, 0.0, 0.0, flags=FLAG_BYE)
    assert s.receive(bye, 5 * MS + 1).bye
    m2 = Link(7, KEY, "master")  # the master restarts: seqs from 0 again, a new epoch
    assert m2.epoch != m.epoch
    # it has not heard this slave yet: nothing it sends can prove it is not a recording
    assert s.receive(m2.encode(900 * MS, 0.0, 0.0, 0.0), 900 * MS) is None and s.counters["unproven"] == 1
    m2.receive(s.encode(901 * MS, 0.0, 0.0, 0.0), 902 * MS)  # it hears the slave, echoes its epoch
    p = s.receive(m2.encode(903 * MS, 0.0, 0.0, 0.0), 904 * MS)
    assert p is not None and p.seq == 1 and s.peer_epoch == m2.epoch
    # no reset_peer() needed, and the old incarnation is retired for good
    assert s.receive(m.encode(905 * MS, 0.0, 0.0, 0.0), 906 * MS) is None and s.counters["old_epoch"] == 1


def test_explicit_seq_must_increase():
    _, s = pair()
    assert s.peer is None and s.last_rx_ns is None and s.peer_arrival_ns is None
    s.encode(0, 0.0, 0.0, 0.0, seq=10)
    with pytest.raises(ValueError):
        s.encode(1, 0.0, 0.0, 0.0, seq=5)


def test_insecure_needs_flag():
    with pytest.raises(ValueError):
        Link(1, None, "master")
    with pytest.raises(ValueError):
        Link(1, KEY, "operator")
    a, b = Link(1, None, "master", insecure=True), Link(1, None, "slave", insecure=True)
    assert b.receive(a.encode(0, 1.0, 2.0, 3.0), 1).integral == 2.0


def test_multi_axis_link_and_dof_mismatch_refused_and_reported():
    import numpy as np

    m, s = Link(7, KEY, "master", dof=3), Link(7, KEY, "slave", dof=3)
    m.candidate_epoch = s.epoch
    d = m.encode(10 * MS, np.array([1.0, -2.0, 0.5]), np.array([0.1, 0.2, 0.3]), 1.0, b=np.array([10.0, 10.0, 4.0]),
                 energy=np.array([0.0, 0.1, 0.2]))
    assert len(d) == SIZE + 64
    p = s.receive(d, 11 * MS)
    assert p is not None and p.dof == 3 and p.wave.tolist() == [1.0, -2.0, 0.5] and p.b.tolist() == [10.0, 10.0, 4.0]
    assert s.peer is p
    # a 1-DOF slave refuses the 3-DOF master: counted as "dof" and reported once as dof_mismatch
    one = Link(7, KEY, "slave")
    m2 = Link(7, KEY, "master", dof=3)
    m2.candidate_epoch = one.epoch
    for k in range(5):
        assert one.receive(m2.encode((20 + k) * MS, np.zeros(3), np.zeros(3), 0.0), (20 + k) * MS) is None
    assert one.counters["dof"] == 5 and one.peer is None
    ev = [e for e in one.take_events(10**12) if e.kind == "dof_mismatch"]  # the first at once, then rate-limited
    assert sum(e.total for e in ev) == 5 and ev[0].total == 1 and ev[0].fields()["ours"] == 1
    with pytest.raises(ValueError):
        Link(7, KEY, "master", dof=0)
