"""Delay injector: pure delay law and command building; NFQUEUE backend on a real netns link (root)."""

from __future__ import annotations

import json
import math
import os
import random
import re
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from probe.netem import (
    Injector,
    NetemDelay,
    NetemSpec,
    Partition,
    clear,
    netem_args,
    nfqueue_rules,
    parse_fraction,
    parse_ms,
    tc_commands,
)

MS = 1_000_000
TELEOP = str(Path(sys.executable).parent / "teleop")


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


def test_tc_commands_egress():
    spec = NetemSpec(delay_ms=50, jitter_ms=10, loss=0.01, duplicate=0.005)
    assert tc_commands("veth0", "egress", spec) == [[
        "tc", "qdisc", "add", "dev", "veth0", "root", "handle", "1:", "netem", "limit", "100000", "delay",
        "50ms", "10ms", "distribution", "normal", "loss", "1%", "duplicate", "0.5%"],
        # FIFO: a pfifo child stops netem's jitter from reordering
        ["tc", "qdisc", "add", "dev", "veth0", "parent", "1:1", "pfifo", "limit", "100000"]]
    assert tc_commands("veth0", "egress", NetemSpec(delay_ms=50, jitter_ms=10, reorder=True))[1:] == []
    assert tc_commands("veth0", "egress", NetemSpec(delay_ms=20), "change") == [[
        "tc", "qdisc", "change", "dev", "veth0", "root", "handle", "1:", "netem", "limit", "100000", "delay",
        "20ms"]]
    assert tc_commands("veth0", "egress", spec, "del") == [["tc", "qdisc", "del", "dev", "veth0", "root"]]


def test_tc_commands_ingress_uses_ifb():
    cmds = tc_commands("veth-ab", "ingress", NetemSpec(delay_ms=5))
    assert cmds == [
        ["ip", "link", "add", "ifbvethab", "type", "ifb"],
        ["ip", "link", "set", "ifbvethab", "up"],
        ["tc", "qdisc", "add", "dev", "veth-ab", "handle", "ffff:", "ingress"],
        ["tc", "filter", "add", "dev", "veth-ab", "parent", "ffff:", "protocol", "all", "matchall",
         "action", "mirred", "egress", "redirect", "dev", "ifbvethab"],
        ["tc", "qdisc", "add", "dev", "ifbvethab", "root", "handle", "1:", "netem", "limit", "100000", "delay",
         "5ms"],
    ]
    assert tc_commands("veth-ab", "ingress", NetemSpec(), "del") == [
        ["tc", "qdisc", "del", "dev", "veth-ab", "ingress"], ["ip", "link", "del", "ifbvethab"]]
    with pytest.raises(Exception, match="nfqueue"):
        netem_args(NetemSpec(trace="x.csv"))
    with pytest.raises(ValueError):
        tc_commands("d", "sideways", NetemSpec())


def test_nfqueue_rules():
    ipt = ["iptables", "-w", "5", "-t", "mangle"]
    install, remove = nfqueue_rules("veth-ab", "ingress", 1234, "WTQ1234I")
    assert install == [
        [*ipt, "-N", "WTQ1234I"],
        [*ipt, "-A", "WTQ1234I", "-m", "mark", "--mark", "0x5754", "-j", "RETURN"],
        [*ipt, "-A", "WTQ1234I", "-j", "NFQUEUE", "--queue-num", "1234"],
        [*ipt, "-I", "PREROUTING", "1", "-i", "veth-ab", "-j", "WTQ1234I"],
    ]
    assert remove == [[*ipt, "-D", "PREROUTING", "-i", "veth-ab", "-j", "WTQ1234I"],
                      [*ipt, "-F", "WTQ1234I"], [*ipt, "-X", "WTQ1234I"]]
    install, _ = nfqueue_rules("veth-ab", "egress", 1, "C")
    assert install[-1] == [*ipt, "-I", "POSTROUTING", "1", "-o", "veth-ab", "-j", "C"]


def test_bad_arguments():
    with pytest.raises(ValueError):
        Injector(None, "lo", NetemSpec(), direction="up")
    with pytest.raises(ValueError):
        Injector(None, "lo", NetemSpec(), backend="magic")


# ------------------------------------------------------------------ real link (root)


class EchoPair:
    """UDP echo server in b and prober in a (in-process, namespaces per socket)."""

    def __init__(self, lab, timeout_s=0.5):
        from probe.udpecho import EchoServer, UdpEchoProber

        self.stop = threading.Event()
        with lab.b.entered():
            self.srv = EchoServer((lab.b.addr, 0), rate_limit=None)
        self.thread = self.srv.start_thread(self.stop)
        with lab.a.entered():
            self.prober = UdpEchoProber(lab.b.addr, self.srv.address[1], timeout_s=timeout_s)

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.srv.close()
        self.prober.close()


@pytest.fixture
def lab(require):
    require("ip", "iptables", "ping")
    from probe.netns import NetnsLab

    with NetnsLab() as lab:
        yield lab


def mangle_rules(host) -> str:
    return host.run(["iptables", "-t", "mangle", "-S"]).stdout


@pytest.mark.root
def test_delay_per_direction_and_clean_removal(lab):
    pair = EchoPair(lab)
    try:
        with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=25), "egress") as eg:
            assert eg.backend == "nfqueue"  # this kernel has no sch_netem
            assert "NFQUEUE" in mangle_rules(lab.a)
            one = statistics.median(s.rtt_ms for s in pair.prober.run(100, 100) if not s.lost)
            with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=25), "ingress"):
                both = statistics.median(s.rtt_ms for s in pair.prober.run(100, 100) if not s.lost)
            pid = eg.worker_pid
            st = eg.stats()
        assert abs(one - 25) < 1.0, one
        assert abs(both - 50) < 1.0, both
        assert st["delayed"] >= 200 and st["dropped"] == 0 and st["lateness_us"]["p50"] < 1000
        # removed: no rule, no chain, no worker; the link is fast again
        assert "WTQ" not in mangle_rules(lab.a) and "NFQUEUE" not in mangle_rules(lab.a)
        assert not os.path.exists(f"/proc/{pid}")
        after = statistics.median(s.rtt_ms for s in pair.prober.run(50, 100) if not s.lost)
        assert after < 2.0
    finally:
        pair.close()


@pytest.mark.root
def test_delay_changed_while_running(lab):
    """The later integration test steps the mean delay 20 -> 150 ms mid-run; it must take effect."""
    pair = EchoPair(lab, timeout_s=1.0)
    try:
        with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=20)) as inj:
            t_set: list[int] = []

            def step():
                t_set.append(time.monotonic_ns())
                inj.set(NetemSpec(delay_ms=150))

            timer = threading.Timer(1.0, step)
            timer.start()
            samples = pair.prober.run(100, 50)  # 2 s
            timer.join()
        ts = t_set[0]
        before = [s.rtt_ms for s in samples if s.sent_ns < ts - 50 * MS and not s.lost]
        after = [s.rtt_ms for s in samples if s.sent_ns > ts + 50 * MS and not s.lost]
        assert len(before) > 30 and len(after) > 30
        assert abs(statistics.median(before) - 20) < 1.0
        assert abs(statistics.median(after) - 150) < 1.0
        assert not any(s.lost for s in samples)
    finally:
        pair.close()


@pytest.mark.root
def test_jitter_reorders_and_has_requested_spread(lab):
    pair = EchoPair(lab)
    try:
        with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=20, jitter_ms=5, reorder=True), seed=4):
            samples = pair.prober.run(300, 300)
    finally:
        pair.close()
    rtt = np.array([s.rtt_ms for s in samples if not s.lost])
    assert len(rtt) == 300
    assert abs(np.median(rtt) - 20) < 1.0
    assert 4.0 < rtt.std() < 6.0
    # probes 3.3 ms apart with 5 ms jitter overtake each other: arrival order != send order
    arrival = np.array([s.sent_ns + s.rtt_ms * 1e6 for s in samples])
    assert (np.diff(arrival) < 0).sum() > 20


@pytest.mark.root
def test_default_jitter_keeps_fifo_order_on_the_link(lab):
    """The default (correlated, FIFO) law: the same spread over a run, but no probe overtakes another."""
    pair = EchoPair(lab)
    try:
        with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=20, jitter_ms=5, jitter_tau_ms=100), seed=4):
            samples = pair.prober.run(600, 300)
    finally:
        pair.close()
    assert sum(not s.lost for s in samples) == 600
    arrival = np.array([s.sent_ns + s.rtt_ms * 1e6 for s in samples])
    assert (np.diff(arrival) < -0.5e6).sum() <= 2  # (wake-up noise of the echo path, not the queue)
    assert np.std([s.rtt_ms for s in samples]) > 1.5


@pytest.mark.root
def test_duplicates_are_counted_by_the_prober(lab):
    pair = EchoPair(lab)
    n, p = 300, 0.3
    try:
        with Injector(lab.b.ns, lab.b.dev, NetemSpec(delay_ms=2, duplicate=p), seed=5) as inj:
            samples = pair.prober.run(n, 200)
            dup = inj.stats()["duplicated"]
    finally:
        pair.close()
    assert all(not s.lost for s in samples)
    assert pair.prober.stats.duplicate == dup
    assert abs(dup - n * p) < 4 * (n * p * (1 - p)) ** 0.5


@pytest.mark.root
def test_trace_replay_on_the_link(lab, tmp_path):
    f = tmp_path / "trace.csv"
    f.write_text("t_s,rtt_ms\n0,20\n0.5,60\n1.0,\n1.5,20\n")  # one way: 10, 30, lost, 10 ms
    pair = EchoPair(lab, timeout_s=0.3)
    try:
        with Injector(lab.a.ns, lab.a.dev, NetemSpec(trace=str(f), trace_hold=True)) as inj:
            samples = pair.prober.run(200, 100)
            tstart = inj.t0_ns  # the trace clock (same monotonic clock in every namespace)
    finally:
        pair.close()

    def window(a, b):
        return [s for s in samples if tstart + a * 1e9 <= s.sent_ns < tstart + b * 1e9]

    w0, w1, w2, w3 = window(0.05, 0.4), window(0.6, 0.9), window(1.1, 1.4), window(1.6, 1.9)
    assert abs(statistics.median(s.rtt_ms for s in w0) - 10) < 1.0
    assert abs(statistics.median(s.rtt_ms for s in w1) - 30) < 1.0
    assert all(s.lost for s in w2) and len(w2) >= 20
    assert abs(statistics.median(s.rtt_ms for s in w3 if not s.lost) - 10) < 1.0


@pytest.mark.root
def test_thousands_of_packets_per_second(lab):
    """2000 probes/s through an egress and an ingress injector (4000 packets/s queued in total)."""
    pair = EchoPair(lab)
    try:
        with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5)) as eg, \
                Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5), "ingress") as ing:
            samples = pair.prober.run(2000, 2000)
            se, si = eg.stats(), ing.stats()
    finally:
        pair.close()
    lost = sum(s.lost for s in samples)
    assert lost <= 4, lost  # < 0.2 %
    assert se["seen"] >= 2000 and si["seen"] >= 2000 - lost
    assert abs(statistics.median(s.rtt_ms for s in samples if not s.lost) - 10) < 1.0


@pytest.mark.root
def test_partition_cuts_both_ways_and_heals(lab):
    def ping_ok():
        return lab.a.run(["ping", "-q", "-c", "3", "-i", "0.05", "-W", "0.3", lab.b.addr], check=False
                         ).returncode == 0

    assert ping_ok()
    with Partition(lab.b.ns, lab.b.dev):
        assert not ping_ok()
        assert lab.b.run(["ping", "-q", "-c", "2", "-i", "0.05", "-W", "0.3", lab.a.addr],
                         check=False).returncode != 0
    assert ping_ok()
    assert "WTPART" not in lab.b.run(["iptables", "-S"]).stdout


@pytest.mark.root
def test_clear_removes_leftovers_of_a_killed_worker(lab):
    inj = Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5)).start()
    os.kill(inj.worker_pid, 9)  # the worker dies; the rule stays and black-holes the link
    inj._proc.wait(5)
    assert lab.a.run(["ping", "-q", "-c", "2", "-i", "0.05", "-W", "0.3", lab.b.addr], check=False
                     ).returncode != 0
    removed = clear(lab.a.ns, lab.a.dev)
    assert removed == [f"mangle/{inj.chain}"]
    assert lab.a.run(["ping", "-q", "-c", "2", "-i", "0.05", "-W", "0.5", lab.b.addr], check=False
                     ).returncode == 0
    inj.stop()  # stopping after clear is harmless
    assert clear(lab.a.ns, lab.a.dev) == []


@pytest.mark.root
def test_cli_netem_runs_and_clears(lab):
    cmd = [TELEOP, "netem", "--netns", lab.a.ns, "--dev", lab.a.dev,
           "--delay", "30ms", "--duration", "2", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(100):  # wait until the rule is in
            if "NFQUEUE" in mangle_rules(lab.a):
                break
            time.sleep(0.05)
        out = lab.a.run(["ping", "-q", "-n", "-c", "5", "-i", "0.05", lab.b.addr]).stdout
        avg = float(re.search(r"= [0-9.]+/([0-9.]+)/", out).group(1))
        stdout, stderr = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert abs(avg - 30) < 1.5
    final = json.loads(stdout)
    assert final["seen"] >= 5 and final["backend"] == "nfqueue"
    assert "WTQ" not in mangle_rules(lab.a)
    r = subprocess.run([TELEOP, "netem", "clear", "--netns", lab.a.ns, "--dev",
                        lab.a.dev, "--json"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and json.loads(r.stdout) == {"removed": []}
    r = subprocess.run([TELEOP, "netem", "--dev", "x", "--delay", "fast"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "not a duration" in r.stderr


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


@pytest.mark.root
def test_forgotten_injector_is_removed_at_interpreter_exit(lab):
    code = (f"from probe.netem import Injector, NetemSpec\n"
            f"Injector({lab.a.ns!r}, {lab.a.dev!r}, NetemSpec(delay_ms=5)).start()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "WTQ" not in mangle_rules(lab.a)
    assert lab.a.run(["ping", "-q", "-c", "1", "-W", "1", lab.b.addr], check=False).returncode == 0
