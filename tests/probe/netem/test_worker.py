"""probe.netem.worker: the NFQUEUE worker's queue, release, re-send, control pipe and wake-up compensation
with the kernel faked (a fake queue and raw socket: no root), and on a real netns link (root) what it
does to packets: the spread and order of its jitter, duplicates, trace replay, thousands of packets a
second, and TCP through both directions."""

from __future__ import annotations

import json
import os
import socket
import statistics
import sys
import threading
import time
import types

import numpy as np
import pytest

from probe.netem import worker
from probe.netem.commands import DUP_MARK
from probe.netem.injector import Injector
from probe.netem.spec import NetemSpec

S = 1_000_000_000
# an IPv4 header (20 bytes) to 10.0.0.2: the worker reads the destination at bytes 16-20
IP_TO_10_0_0_2 = bytes(16) + bytes([10, 0, 0, 2])


class FakeQueue:
    def bind(self, queue, callback, max_len):
        self.queue, self.callback = queue, callback


class FakeRaw:
    def __init__(self, *args):
        self.sent: list[tuple[bytes, tuple]] = []
        self.mark = None

    def setsockopt(self, level, opt, value):
        if opt == socket.SO_MARK:
            self.mark = value

    def sendto(self, data, addr):
        self.sent.append((data, addr))


class FakePacket:
    def __init__(self, payload: bytes = IP_TO_10_0_0_2):
        self.payload, self.verdict = payload, None

    def get_payload(self):
        return self.payload

    def accept(self):
        self.verdict = "accept"

    def drop(self):
        self.verdict = "drop"


@pytest.fixture
def make_worker(monkeypatch):
    """``make_worker(spec, reinject=False)``: a real ``_Worker`` over a fake NFQUEUE and raw socket."""
    monkeypatch.setitem(sys.modules, "netfilterqueue", types.SimpleNamespace(NetfilterQueue=FakeQueue))
    monkeypatch.setattr(socket, "socket", FakeRaw)

    def make(spec: NetemSpec, reinject: bool = False) -> worker._Worker:
        return worker._Worker(7, spec, seed=1, reinject=reinject)

    return make


def test_accepts_each_packet_at_its_due_time_not_before(make_worker):
    w = make_worker(NetemSpec(delay_ms=1000))
    assert w.nfq.queue == 7 and w.raw.mark == DUP_MARK  # re-sent copies skip the queue
    pkts = [FakePacket() for _ in range(3)]
    for p in pkts:
        w._on_packet(p)
    t0 = time.monotonic_ns()
    w._release(t0)  # due a second from now: nothing yet
    assert [p.verdict for p in pkts] == [None] * 3 and w.stats()["held"] == 3
    w._release(t0 + 2 * S)
    assert [p.verdict for p in pkts] == ["accept"] * 3
    st = w.stats()
    assert st["seen"] == st["delayed"] == 3 and st["held"] == 0 and st["max_held"] == 3
    assert st["lateness_us"]["n"] == 3 and st["spec"]["delay_ms"] == 1000


def test_loss_drops_and_duplicates_go_out_through_the_raw_socket(make_worker):
    w = make_worker(NetemSpec(delay_ms=1, loss=1.0))
    p = FakePacket()
    w._on_packet(p)
    assert p.verdict == "drop" and w.stats()["dropped"] == 1 and not w.heap
    w = make_worker(NetemSpec(delay_ms=1, duplicate=1.0))
    p = FakePacket()
    w._on_packet(p)
    w._release(time.monotonic_ns() + S)
    assert p.verdict == "accept" and w.raw.sent == [(IP_TO_10_0_0_2, ("10.0.0.2", 0))]
    assert w.stats()["duplicated"] == 1 and w.stats()["delayed"] == 1


def test_reinject_drops_at_once_resends_late_and_counts_what_it_cannot_send(make_worker):
    w = make_worker(NetemSpec(delay_ms=1000), reinject=True)
    p, short = FakePacket(), FakePacket(b"\x45\x00")  # a payload too short to hold an address
    w._on_packet(p)
    w._on_packet(short)
    assert p.verdict == short.verdict == "drop" and not w.raw.sent  # consumed now, re-sent at the due time
    w._release(time.monotonic_ns() + 2 * S)
    assert w.raw.sent == [(IP_TO_10_0_0_2, ("10.0.0.2", 0))]
    st = w.stats()
    assert st["delayed"] == 1 and st["reinject_errors"] == 1


def test_stop_releases_everything_still_held(make_worker):
    w = make_worker(NetemSpec(delay_ms=60_000))
    pkts = [FakePacket() for _ in range(4)]
    for p in pkts:
        w._on_packet(p)
    w._release(0, everything=True)
    assert all(p.verdict == "accept" for p in pkts) and w.stats()["held"] == 0
    assert "lateness_us" not in w.stats()  # a drain is not a release on time: not counted as lateness


def test_control_pipe_set_stats_stop_and_bad_lines(make_worker, capsys):
    w = make_worker(NetemSpec(delay_ms=5))
    assert w._control(json.dumps({"op": "set", "spec": {"delay_ms": 40, "loss": 0.5}}))
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] and rep["t0_ns"] == w.model.t0_ns and w.model.spec == NetemSpec(delay_ms=40, loss=0.5)
    assert w._control('{"op": "stats"}')
    assert json.loads(capsys.readouterr().out)["spec"]["delay_ms"] == 40
    # a bad control line is answered with an error and the worker keeps running
    for line, err in (("not json", "JSONDecodeError"), ('{"op": "reboot"}', "unknown op 'reboot'"),
                      ('{"op": "set", "spec": {"dleay": 1}}', "unknown spec keys")):
        assert w._control(line)
        assert err in json.loads(capsys.readouterr().out)["error"]
    assert w.model.spec.delay_ms == 40
    assert w._control('{"op": "stop"}') is False


def test_wake_up_compensation_is_the_median_oversleep_clamped_to_2ms(make_worker):
    w = make_worker(NetemSpec())
    for _ in range(63):
        w._learn(300_000)
    assert w.comp == 0  # not before 64 measurements
    w._learn(300_000)
    assert w.comp == 300_000
    for _ in range(64):
        w._learn(9_000_000)  # a stalled machine must not make it release 9 ms early
    assert w.comp == 2_000_000


def test_worker_main_replies_one_error_line_for_a_bad_spec(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["worker", "7", json.dumps({"delay_ms": -1}), "-1", "0"])
    worker.worker_main()
    rep = json.loads(capsys.readouterr().out)
    assert set(rep) == {"error"} and "delay_ms must be within 0..60000 ms" in rep["error"]


# ------------------------------------------------------------------ real link (root)


@pytest.mark.root
def test_jitter_reorders_and_has_requested_spread(lab, echo_pair):
    pair = echo_pair()
    with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=20, jitter_ms=5, reorder=True), seed=4):
        samples = pair.prober.run(300, 300)
    rtt = np.array([s.rtt_ms for s in samples if not s.lost])
    assert len(rtt) == 300
    assert abs(np.median(rtt) - 20) < 1.0
    assert 4.0 < rtt.std() < 6.0
    # probes 3.3 ms apart with 5 ms jitter overtake each other: arrival order != send order
    arrival = np.array([s.sent_ns + s.rtt_ms * 1e6 for s in samples])
    assert (np.diff(arrival) < 0).sum() > 20


@pytest.mark.root
def test_default_jitter_keeps_fifo_order_on_the_link(lab, echo_pair):
    """The default (correlated, FIFO) law: the same spread over a run, but no probe overtakes another."""
    pair = echo_pair()
    with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=20, jitter_ms=5, jitter_tau_ms=100), seed=4):
        samples = pair.prober.run(600, 300)
    assert sum(not s.lost for s in samples) == 600
    arrival = np.array([s.sent_ns + s.rtt_ms * 1e6 for s in samples])
    assert (np.diff(arrival) < -0.5e6).sum() <= 2  # (wake-up noise of the echo path, not the queue)
    assert np.std([s.rtt_ms for s in samples]) > 1.5


@pytest.mark.root
def test_duplicates_are_counted_by_the_prober(lab, echo_pair):
    pair = echo_pair()
    n, p = 300, 0.3
    with Injector(lab.b.ns, lab.b.dev, NetemSpec(delay_ms=2, duplicate=p), seed=5) as inj:
        samples = pair.prober.run(n, 200)
        dup = inj.stats()["duplicated"]
    assert all(not s.lost for s in samples)
    assert pair.prober.stats.duplicate == dup
    assert abs(dup - n * p) < 4 * (n * p * (1 - p)) ** 0.5


@pytest.mark.root
def test_trace_replay_on_the_link(lab, echo_pair, tmp_path):
    f = tmp_path / "trace.csv"
    f.write_text("t_s,rtt_ms\n0,20\n0.5,60\n1.0,\n1.5,20\n")  # one way: 10, 30, lost, 10 ms
    pair = echo_pair(timeout_s=0.3)
    with Injector(lab.a.ns, lab.a.dev, NetemSpec(trace=str(f), trace_hold=True)) as inj:
        samples = pair.prober.run(200, 100)
        tstart = inj.t0_ns  # the trace clock (same monotonic clock in every namespace)

    def window(a, b):
        return [s for s in samples if tstart + a * 1e9 <= s.sent_ns < tstart + b * 1e9]

    w0, w1, w2, w3 = window(0.05, 0.4), window(0.6, 0.9), window(1.1, 1.4), window(1.6, 1.9)
    assert abs(statistics.median(s.rtt_ms for s in w0) - 10) < 1.0
    assert abs(statistics.median(s.rtt_ms for s in w1) - 30) < 1.0
    assert all(s.lost for s in w2) and len(w2) >= 20
    assert abs(statistics.median(s.rtt_ms for s in w3 if not s.lost) - 10) < 1.0


@pytest.mark.root
def test_thousands_of_packets_per_second(lab, echo_pair):
    """2000 probes/s through an egress and an ingress injector (4000 packets/s queued in total)."""
    pair = echo_pair()
    with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5)) as eg, \
            Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5), "ingress") as ing:
        samples = pair.prober.run(2000, 2000)
        se, si = eg.stats(), ing.stats()
    lost = sum(s.lost for s in samples)
    assert lost <= 4, lost  # < 0.2 %
    assert se["seen"] >= 2000 and si["seen"] >= 2000 - lost
    assert abs(statistics.median(s.rtt_ms for s in samples if not s.lost) - 10) < 1.0


@pytest.mark.root
def test_tcp_through_egress_and_ingress_injectors(lab):
    """Zenoh runs over TCP: a stream must pass intact through both directions' injectors."""
    import hashlib
    import socket

    with lab.b.entered():
        ls = socket.socket()
        ls.bind((lab.b.addr, 0))
        ls.listen()
    port = ls.getsockname()[1]
    got: list[bytes] = []

    def serve():
        c, _ = ls.accept()
        h, n = hashlib.sha256(), 0
        while d := c.recv(65536):
            h.update(d)
            n += len(d)
        c.sendall(h.digest())
        c.close()
        got.append(b"done")

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    data = os.urandom(2 * 1024 * 1024)
    with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5, jitter_ms=1), seed=7) as eg, \
            Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5, jitter_ms=1), "ingress", seed=8) as ing:
        with lab.a.entered():
            c = socket.create_connection((lab.b.addr, port), timeout=10)
        t0 = time.monotonic()
        c.sendall(data)
        c.shutdown(socket.SHUT_WR)
        digest = c.recv(64)
        elapsed = time.monotonic() - t0
        c.close()
        se, si = eg.stats(), ing.stats()
    t.join(5)
    ls.close()
    assert digest == hashlib.sha256(data).digest() and got == [b"done"]
    assert se["delayed"] > 100 and si["delayed"] > 50 and si["reinject_errors"] == 0
    assert elapsed > 0.010  # at least one 10 ms round trip: the delay really applied
    # re-sent (not accepted-late) egress packets do not stall TCP Small Queues: accept-late managed
    # ~1 MB/s here, re-sending ~35 MB/s
    assert len(data) / elapsed > 4e6, len(data) / elapsed

