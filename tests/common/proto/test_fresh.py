"""Fresh sessions (issue 8): per-start epochs, the authenticated epoch echo, retired epochs, one peer per
session, and the link's events. Sans-I/O: literal timestamps, an in-memory wire, real encoded packets."""

from __future__ import annotations

import pytest

from common.proto.link import Link
from common.wire.packet import FLAG_BYE, Packet, encode

KEY = b"k" * 32
MS = 1_000_000


class Wire:
    """One-way channel with a constant delay; ``tap`` records every datagram sent (the attacker's capture)."""

    def __init__(self, delay_ns: int = 20 * MS):
        self.delay_ns = delay_ns
        self.q: list[tuple[int, bytes]] = []
        self.tap: list[bytes] = []

    def send(self, now: int, d: bytes) -> None:
        self.q.append((now + self.delay_ns, d))
        self.tap.append(d)

    def due(self, now: int) -> list[bytes]:
        out = [d for t, d in self.q if t <= now]
        self.q = [(t, d) for t, d in self.q if t > now]
        return out


class Net:
    """A master and a slave link exchanging one packet per 1 ms tick over two wires."""

    def __init__(self, m: Link | None, s: Link | None, delay_ns: int = 20 * MS):
        self.m, self.s = m, s
        self.m_clock_ns = 0  # the master's monotonic clock minus the slave's (a rebooted host: far below)
        self.m2s, self.s2m = Wire(delay_ns), Wire(delay_ns)
        self.got_m: list[tuple[int, Packet]] = []
        self.got_s: list[tuple[int, Packet]] = []
        self.inject_s: list[bytes] = []  # extra datagrams delivered to the slave (a replay), one per tick

    def run(self, t0: int, ticks: int) -> int:
        now = t0
        for k in range(ticks):
            now = t0 + k * MS
            for d in self.m2s.due(now):
                if self.s is not None and (p := self.s.receive(d, now)) is not None:
                    self.got_s.append((now, p))
            if self.inject_s and self.s is not None:
                if (p := self.s.receive(self.inject_s.pop(0), now)) is not None:
                    self.got_s.append((now, p))
            for d in self.s2m.due(now):
                if self.m is not None and (p := self.m.receive(d, now + self.m_clock_ns)) is not None:
                    self.got_m.append((now, p))
            if self.m is not None:
                self.m2s.send(now, self.m.encode(now + self.m_clock_ns, 1.0, 0.0, 0.0))
            if self.s is not None:
                self.s2m.send(now, self.s.encode(now, -1.0, 0.0, 0.0))
        return now + MS


def test_epochs_are_random_nonzero_and_travel_in_every_packet():
    a, b = Link(1, KEY, "master"), Link(1, KEY, "master")
    assert a.epoch != b.epoch and a.epoch != 0 and b.epoch != 0
    with pytest.raises(ValueError):
        Link(1, KEY, "master", epoch=0)
    s = Link(1, KEY, "slave")
    d = a.encode(5, 0.0, 0.0, 0.0)
    assert s.receive(d, 6) is None and s.counters["unproven"] == 1  # a has not heard s: no proof
    assert s.candidate_epoch == a.epoch  # ... but s echoes a's epoch from now on
    assert a.receive(s.encode(7, 0.0, 0.0, 0.0), 8) is not None and a.peer_epoch == s.epoch


def test_handshake_takes_one_round_trip_from_a_cold_start():
    m, s = Link(7, KEY, "master"), Link(7, KEY, "slave")
    net = Net(m, s, delay_ns=20 * MS)
    net.run(10 * MS, 200)
    # each side's first accepted packet is the first one its peer sent after hearing it: 1 RTT (40 ms)
    assert net.got_s[0][0] - 10 * MS == 40 * MS and net.got_s[0][1].seq == 20
    assert net.got_m[0][0] - 10 * MS == 40 * MS and net.got_m[0][1].seq == 20
    assert m.peer_epoch == s.epoch and s.peer_epoch == m.epoch
    assert len(net.got_s) == 160 and len(net.got_m) == 160  # then every packet
    assert s.counters["unproven"] == 20 and m.counters["unproven"] == 20
    kinds = [e.kind for e in s.take_events()]
    assert kinds == ["peer_epoch"]


def run_restart(slave_restarts: bool, replay_after: bool):
    """Master A runs 300 ms and is captured; A dies; after 1 s a new master B starts with *lower* seqs (a
    rebooted host's monotonic clock); the capture of A is replayed into the slave (while B comes up, or
    after B is up). Returns what the slave accepted from each."""
    s = Link(7, KEY, "slave", max_age_ns=100 * MS)  # the age gate on, as PeerPort sets it
    a = Link(7, KEY, "master", first_seq=1_000_000)
    net = Net(a, s)
    t = net.run(10 * MS, 300)
    capture = list(net.m2s.tap)
    accepted_a = len(net.got_s)
    assert accepted_a > 200
    net.m = None  # A dies (no BYE)
    t = net.run(t, 1000)
    if slave_restarts:
        s = net.s = Link(7, KEY, "slave", max_age_ns=100 * MS)
    b = net.m = Link(7, KEY, "master", first_seq=10)
    net.m_clock_ns = -t + 5 * MS  # B's host rebooted: its monotonic clock starts near 0
    net.got_s, tap_start = [], len(net.m2s.tap)
    if not replay_after:
        net.inject_s = list(capture)
    t = net.run(t, 400)
    if replay_after:
        net.inject_s = list(capture)
        t = net.run(t, len(capture) + 50)
    genuine_b = set(net.m2s.tap[tap_start:])
    from_b = [p for _, p in net.got_s if p.epoch == b.epoch]
    replayed = [p for _, p in net.got_s if p.epoch != b.epoch]
    return s, b, net, from_b, replayed, genuine_b, capture


@pytest.mark.parametrize("slave_restarts", [False, True], ids=["master-reboot", "both-reboot"])
@pytest.mark.parametrize("replay_after", [False, True], ids=["replay-during-handshake", "replay-after"])
def test_captured_pre_restart_stream_replayed_after_restart_is_never_accepted(slave_restarts, replay_after):
    s, b, net, from_b, replayed, genuine_b, capture = run_restart(slave_restarts, replay_after)
    assert replayed == [], f"{len(replayed)} replayed packets of the old incarnation accepted"
    assert s.peer_epoch == b.epoch
    # the genuine new master is accepted within a few packets of hearing the slave: one RTT (40 ms) after
    # its start, and then not locked out by the replay
    assert from_b[0].seq <= 10 + 20 + 2  # B heard the slave 20 ms after its start: its seq 30 proves itself
    assert len(from_b) >= 400 - 45
    refused = s.counters["old_epoch"] + s.counters["unproven"] + s.counters["duplicate"] + s.counters["too_old"]
    assert refused >= len(capture)


def test_replayed_old_epoch_never_resets_a_window_and_is_reported():
    s, b, net, from_b, replayed, genuine_b, capture = run_restart(False, True)
    assert s.counters["old_epoch"] == len(capture)  # every replayed packet: refused as a retired epoch
    kinds = [e.kind for e in s.take_events(10**12)]
    assert "replay" in kinds and kinds.count("peer_epoch") == 2  # A, then B


def test_bye_retires_the_epoch_and_replayed_bye_cannot_stop_the_next_session():
    m, s = Link(7, KEY, "master"), Link(7, KEY, "slave")
    net = Net(m, s)
    t = net.run(10 * MS, 100)
    bye = m.encode(t, 0.0, 0.0, 0.0, flags=FLAG_BYE)
    assert s.receive(bye, t + 20 * MS).bye
    s.retire_peer()  # what PeerPort does on a BYE
    assert s.receive(m.encode(t + MS, 0.0, 0.0, 0.0), t + 21 * MS) is None and s.counters["old_epoch"] == 1
    m2 = net.m = Link(7, KEY, "master")
    net.got_s = []
    net.run(t + 100 * MS, 200)
    assert s.peer_epoch == m2.epoch and len(net.got_s) > 100
    assert s.receive(bye, t + 400 * MS) is None  # the recorded BYE: refused, the session goes on
    assert s.peer_epoch == m2.epoch


def test_second_master_on_the_session_is_refused_for_good_and_reported_a_restart_is_accepted():
    m1, s = Link(7, KEY, "master"), Link(7, KEY, "slave")
    net = Net(m1, s)
    t = net.run(10 * MS, 200)
    m2 = Link(7, KEY, "master")
    w = Wire()  # m2's own wires, sharing the slave
    back = Wire()
    got2 = []
    for k in range(3000):
        now = t + k * MS
        for d in net.m2s.due(now) + w.due(now):
            if (p := s.receive(d, now)) is not None:
                got2.append(p)
        for d in net.s2m.due(now):
            m1.receive(d, now)
            back.send(now, d)  # Zenoh delivers the slave's packets to both masters
        for d in back.due(now):
            m2.receive(d, now)
        if k < 2500:  # m1 dies at 2.5 s
            net.m2s.send(now, m1.encode(now, 1.0, 0.0, 0.0))
        w.send(now, m2.encode(now, 2.0, 0.0, 0.0))
        net.s2m.send(now, s.encode(now, -1.0, 0.0, 0.0))
    assert not [p for p in got2 if p.epoch == m2.epoch], "m2 drove the slave"
    # refused once as a second peer, then as a retired epoch -- also after m1 died at 2.5 s: m2 never takes
    # over (a recording of its packets, which echo the slave's epoch, could otherwise)
    assert s.counters["second_peer"] > 2900 and s.counters["old_epoch"] == 0
    assert s.peer_epoch == m1.epoch
    ev_s = {e.kind: e.fields() for e in s.take_events(t + 10_000 * MS)}
    assert ev_s["second_peer"]["total"] >= 1
    # m2 saw the slave answer another master for > 2 s: it reports a foreign session
    assert any(e.kind == "foreign_session" for e in m2.take_events(t + 10_000 * MS))
    # a restarted m2 (new epoch) is accepted now that m1 is silent; m1's epoch is then retired
    m3 = Link(7, KEY, "master")
    m3.receive(s.encode(t + 3100 * MS, 0.0, 0.0, 0.0), t + 3120 * MS)
    assert s.receive(m3.encode(t + 3121 * MS, 0.0, 0.0, 0.0), t + 3141 * MS) is not None
    assert s.peer_epoch == m3.epoch
    assert s.receive(m1.encode(t + 3150 * MS, 0.0, 0.0, 0.0), t + 3151 * MS) is None


def test_wrong_key_traffic_is_reported_at_once_then_rate_limited():
    m, s = Link(7, KEY, "master"), Link(7, KEY, "slave")
    rogue = encode(Packet(7, 5, 0, 1.0, 0.0, 0.0, epoch=3, echo_epoch=s.epoch), b"x" * 32)
    t0 = 50 * MS
    for i in range(500):  # 500 in 0.5 s
        assert s.receive(rogue, t0 + i * MS) is None
    ev = s.take_events(t0 + 500 * MS)
    assert [e.kind for e in ev] == ["auth_fail"] and ev[0].counts == {"bad_tag": 1}  # the first, at once
    assert s.take_events(t0 + 900 * MS) == []  # rate-limited: nothing more within the second
    ev = s.take_events(t0 + 1000 * MS)  # then the summary of the rest
    assert ev[0].kind == "auth_fail" and ev[0].counts == {"bad_tag": 499} and ev[0].since_ms == 1000
    junk = s.receive(b"\x00" * 7, t0 + 1001 * MS)
    assert junk is None and s.take_events(t0 + 1500 * MS) == []
    assert s.take_events(t0 + 2000 * MS)[0].counts == {"length": 1}
    assert s.counters["bad_tag"] == 500 and m.counters["ok"] == 0


def test_zero_epoch_and_forged_echo_without_key_are_refused():
    s = Link(7, KEY, "slave")
    # a packet signed with the key but no epoch (not made by this protocol's senders)
    assert s.receive(encode(Packet(7, 1, 0, 1.0, 0.0, 0.0), KEY), 1) is None and s.counters["epoch"] == 1
    # insecure: anyone can forge an echo, so epochs switch at once -- but a retired one never comes back
    a, b = Link(1, None, "master", insecure=True), Link(1, None, "slave", insecure=True)
    assert b.receive(a.encode(0, 1.0, 0.0, 0.0), 1) is not None
    a2 = Link(1, None, "master", insecure=True)
    assert b.receive(a2.encode(200 * MS, 1.0, 0.0, 0.0), 200 * MS) is not None and b.peer_epoch == a2.epoch
    assert b.receive(a.encode(201 * MS, 1.0, 0.0, 0.0), 201 * MS) is None and b.counters["old_epoch"] == 1


def test_packet_age_gate_refuses_queued_packets():
    m, s = Link(7, KEY, "master"), Link(7, KEY, "slave", max_age_ns=100 * MS)
    net = Net(m, s, delay_ns=20 * MS)
    t = net.run(10 * MS, 300)
    assert s.clock.valid and abs(s.clock.rtt_ns - 40 * MS) == 0
    # a packet that sat 150 ms in a queue on top of the 20 ms path: too old
    old = m.encode(t, 9.0, 0.0, 0.0)
    assert s.receive(old, t + 170 * MS) is None and s.counters["late"] == 1
    # 90 ms of extra queueing: still within the timeout
    ok = m.encode(t + 200 * MS, 9.0, 0.0, 0.0)
    assert s.receive(ok, t + 310 * MS) is not None and s.last_age_ns == 90 * MS


@pytest.mark.parametrize("dof", [1, 6])
def test_two_slave_cores_on_one_master_only_the_first_follows_and_both_report(dof):
    """Issue 8, item 3, with the real cores: a second slave started on the session (it gets the master's
    packets too) never leaves its safe state; the master refuses it (second_peer) and the second slave
    reports that the master answers another slave (foreign_session). The same at six axes (issue 12)."""
    from collections import deque

    from common.science.sim import default_scenario
    from master.core import MasterCore, MasterParams
    from master.policy import GainPolicy, PolicyParams
    from slave.core import SlaveCore, SlaveParams

    sc = default_scenario()
    m = MasterCore(MasterParams(b=sc.b, plant=sc.plant, operator=sc.operator, dof=dof),
                   Link(7, KEY, "master", dof=dof), GainPolicy(None, PolicyParams(mode="fixed", sigma_rate=1e9)))
    s1 = SlaveCore(SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall, dof=dof), Link(7, KEY, "slave", dof=dof))
    s2 = SlaveCore(SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall, dof=dof), Link(7, KEY, "slave", dof=dof))
    to_m, to_s1, to_s2 = deque(), deque(), deque()
    ev = {"m": [], "s1": [], "s2": []}
    safe2 = []
    for k in range(4000):
        now = k * MS
        for q, core in ((to_m, m), (to_s1, s1), (to_s2, s2)):
            while q and q[0][0] <= k:
                core.receive(q.popleft()[1], now)
        om = m.tick(k, now)
        to_s1.append((k + 20, om.datagram))
        to_s2.append((k + 20, om.datagram))  # the master's publication reaches both slaves
        o1 = s1.tick(k, now)
        to_m.append((k + 20, o1.datagram))
        if k >= 1000:  # the second slave starts 1 s in
            o2 = s2.tick(k, now)
            to_m.append((k + 20, o2.datagram))
            safe2.append(o2.state.safe)
            ev["s2"] += [e.kind for e in o2.events]
        ev["m"] += [e.kind for e in om.events]
        ev["s1"] += [e.kind for e in o1.events]
    assert all(safe2), "the second slave followed the master"
    assert m.link.peer_epoch == s1.link.epoch and m.link.counters["second_peer"] > 2000
    assert "second_peer" in ev["m"] and "foreign_session" in ev["s2"]
    assert "safe" not in ev["s1"] and "safe" not in ev["m"]  # the genuine pair was not disturbed


def test_each_link_event_has_its_one_stderr_line():
    from app.daemon import SECURITY_EVENTS, security_line

    m, s = Link(7, KEY, "master"), Link(7, KEY, "slave")
    s.receive(b"junk", 1)
    net = Net(m, s)
    net.run(10 * MS, 100)
    samples = {e.kind: e.fields() for e in s.take_events(10**12)}
    samples.update({"second_peer": {"total": 3, "counts": {"second_peer": 3}, "since_ms": 1000.0},
                    "foreign_session": {"peer_epoch": "ab", "echoes": "cd"},
                    "replay": {"total": 2, "counts": {"old_epoch": 2}, "since_ms": None},
                    "stall": {"gap_ms": 3000.0, "timeout_ms": 100.0},
                    "dof_mismatch": {"total": 5, "counts": {"dof": 5}, "since_ms": None, "ours": 3}})
    assert set(samples) == set(SECURITY_EVENTS)
    for kind, fields in samples.items():
        line = security_line(kind, fields)
        assert line and "\n" not in line and line != kind, (kind, line)
    assert "unauthenticated" in security_line("auth_fail", samples["auth_fail"])


def test_after_a_stall_without_a_clock_estimate_only_answers_to_post_stall_packets_are_taken():
    m, s = Link(7, KEY, "master"), Link(7, KEY, "slave", max_age_ns=100 * MS)
    m.candidate_epoch = s.epoch
    assert s.receive(m.encode(10 * MS, 1.0, 0.0, 0.0), 30 * MS) is not None  # accepted; no echo: no clock
    assert not s.clock.valid
    s.resync_after(3030 * MS)  # our loop was stopped 3 s
    queued = m.encode(1000 * MS, 1.0, 0.0, 0.0)  # sent during the stall, no echo of ours after it
    assert s.receive(queued, 3031 * MS) is None and s.counters["late"] == 1
    m.receive(s.encode(3031 * MS, 0.0, 0.0, 0.0), 3051 * MS)  # the master hears our post-stall packet
    answer = m.encode(3052 * MS, 1.0, 0.0, 0.0)
    assert s.receive(answer, 3072 * MS) is not None and s.clock.valid
