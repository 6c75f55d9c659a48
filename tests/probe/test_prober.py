"""probe.prober: the outstanding-probe bookkeeping (pure), the kernel receive stamps, and the socket
adapter driven by a minimal probe core whose socket answers itself (a UDP socket sending to its own
address: a real round trip through the kernel, nothing else involved)."""

from __future__ import annotations

import math
import socket
import struct
import time

import pytest

from probe.prober import SO_TIMESTAMPNS, ProbeStats, Sample, SocketProber, Tracker, kernel_stamp

MS = 1_000_000


def test_reply_rtt_excludes_the_far_ends_dwell():
    t = Tracker(100 * MS)
    t.sent(0, 10 * MS)
    s = t.reply(0, 35 * MS, dwell_ns=5 * MS, offset_ms=1.5)
    assert s == Sample(0, 10 * MS, 20.0, 1.5) and not s.lost
    t.sent(1, 10 * MS)
    assert t.reply(1, 11 * MS, dwell_ns=5 * MS).rtt_ms == 0.0  # never negative


def test_late_duplicate_and_stray_replies_are_counted_never_reported():
    t = Tracker(100 * MS)
    for seq in range(3):
        t.sent(seq, seq * MS)
    assert t.next_deadline() == 100 * MS and t.outstanding == 3
    assert t.reply(0, 10 * MS) is not None
    assert t.reply(0, 11 * MS) is None  # duplicate
    lost = t.expire(101 * MS)  # seq 1 is due at 101 ms, seq 2 at 102 ms
    assert [(s.seq, s.lost) for s in lost] == [(1, True)] and t.outstanding == 1
    assert t.reply(1, 150 * MS) is None  # late: it was already reported lost
    assert t.reply(99, 150 * MS) is None  # never sent: stray
    assert [s.seq for s in t.flush()] == [2] and t.next_deadline() is None
    st = t.stats.as_dict()
    assert {k: st[k] for k in ("sent", "received", "lost", "late", "duplicate", "stray")} == {
        "sent": 3, "received": 1, "lost": 2, "late": 1, "duplicate": 1, "stray": 1}


def test_memory_of_completed_probes_is_bounded():
    t = Tracker(MS, memory=4)
    for seq in range(10):
        t.sent(seq, 0)
        t.reply(seq, 1)
    assert t.reply(9, 2) is None and t.stats.duplicate == 1  # remembered
    assert t.reply(0, 2) is None and t.stats.stray == 1  # forgotten: no longer known as a duplicate
    with pytest.raises(ValueError):
        Tracker(0)


def test_kernel_stamp_maps_the_realtime_stamp_onto_the_monotonic_clock():
    before = time.monotonic_ns()
    sec, ns = divmod(time.time_ns() - 5 * MS, 1_000_000_000)  # received 5 ms ago, on the realtime clock
    anc = [(socket.SOL_SOCKET, SO_TIMESTAMPNS, struct.pack("@qq", sec, ns))]
    got = kernel_stamp(anc)
    after = time.monotonic_ns()
    assert before - 5 * MS - MS <= got <= after - 5 * MS + MS  # (1 ms: the two clocks are read apart)
    sec, ns = divmod(time.time_ns() - 3600 * 10**9, 1_000_000_000)  # an hour old: implausible, not used
    assert kernel_stamp([(socket.SOL_SOCKET, SO_TIMESTAMPNS, struct.pack("@qq", sec, ns))]) >= after
    assert kernel_stamp([], clock=lambda: 42) == 42 and kernel_stamp(anc, clock=lambda: 42) == 42


class SeqCore:
    """The smallest probe protocol: the request is the seq, any datagram holding a seq is its reply."""

    def __init__(self, timeout_ns: int):
        self.tracker = Tracker(timeout_ns)

    def request(self, seq: int, now_ns: int) -> bytes:
        self.tracker.sent(seq, now_ns)
        return struct.pack("!Q", seq)

    def on_datagram(self, data: bytes, recv_ns: int) -> Sample | None:
        return self.tracker.reply(struct.unpack("!Q", data)[0], recv_ns)


def self_answering(timeout_s: float = 0.2, dest=None) -> SocketProber:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return SocketProber(SeqCore(int(timeout_s * 1e9)), sock, dest or sock.getsockname())


def test_run_sends_on_schedule_and_returns_every_probe_by_seq():
    with self_answering() as pr:
        t0 = time.monotonic()
        seen = []
        got = pr.run(20, 200, on_sample=seen.append)
        took = time.monotonic() - t0
    assert [s.seq for s in got] == list(range(20)) and sorted(seen, key=lambda s: s.seq) == got
    assert all(not s.lost and 0 <= s.rtt_ms < 50 for s in got) and pr.kernel_stamps
    assert took >= 19 / 200  # an absolute schedule: 20 probes at 200 Hz span 95 ms at least
    assert [s.sent_ns for s in got] == sorted(s.sent_ns for s in got)
    with pytest.raises(ValueError):
        pr.run(0, 10)


def test_unanswered_probes_time_out_and_send_errors_are_counted():
    quiet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    quiet.bind(("127.0.0.1", 0))  # receives, never answers
    try:
        with self_answering(0.05, quiet.getsockname()) as pr:
            got = pr.run(3, 100)
    finally:
        quiet.close()
    assert [s.seq for s in got] == [0, 1, 2] and all(s.lost and math.isnan(s.rtt_ms) for s in got)
    # the limited broadcast address without SO_BROADCAST: the kernel refuses the send
    with self_answering(0.05, ("255.255.255.255", 9)) as pr:
        seq = pr.send()
        time.sleep(0.06)
        lost = pr.poll()
    assert pr.stats.send_errors == 1 and pr.stats.errors == {"PermissionError": 1}
    assert [(s.seq, s.lost) for s in lost] == [(seq, True)]  # a failed send is a loss the user sees
    assert ProbeStats().as_dict()["errors"] == {}
