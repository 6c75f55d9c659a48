"""UDP echo: codec, responder (drops counted, never raises, rate limit), client core, adapters."""

from __future__ import annotations

import socket
import statistics
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from probe.udpecho import (
    BODY_LEN,
    KIND_REPLY,
    KIND_REQUEST,
    TAG_LEN,
    EchoClientCore,
    EchoResponder,
    EchoServer,
    TokenBuckets,
    UdpEchoProber,
    decode,
    encode,
    parse_hostport,
    serve,
)

KEY = b"k" * 32
ADDR = ("10.0.0.9", 5555)


def test_wire_layout():
    req = encode(KIND_REQUEST, 0x0102030405060708, 0x1112131415161718)
    assert len(req) == BODY_LEN == 40
    assert req[:4] == b"WTEP" and req[4] == 1 and req[5] == KIND_REQUEST and req[6] == 0
    assert req[8:16] == bytes.fromhex("0102030405060708")
    assert req[16:24] == bytes.fromhex("1112131415161718")
    assert req[24:40] == bytes(16)
    tagged = encode(KIND_REQUEST, 1, 2, key=KEY)
    assert len(tagged) == BODY_LEN + TAG_LEN and tagged[6] == 1


def test_reply_stamps_and_dwell_removal():
    srv = EchoResponder()
    cli = EchoClientCore(timeout_ns=10**9)
    req = cli.request(7, 1_000)  # t0
    rep = srv.handle(req, ADDR, 5_000, send_clock=lambda: 5_300)  # t1, t2 (server clock)
    p = decode(rep, None)
    assert (p.kind, p.seq, p.t0, p.t1, p.t2) == (KIND_REPLY, 7, 1_000, 5_000, 5_300)
    s = cli.on_datagram(rep, 2_000)  # t3
    # RTT = (t3 - t0) - (t2 - t1) = 1000 - 300 ns; offset = ((t1-t0) + (t2-t3)) / 2 = 3650 ns
    assert s.rtt_ms == pytest.approx(700 / 1e6)
    assert s.offset_ms == pytest.approx(3650 / 1e6)
    assert len(rep) <= len(req)  # no amplification


def test_keyed_server_drops_untagged_wrong_key_and_tampered():
    srv = EchoResponder(key=KEY)
    assert srv.handle(encode(KIND_REQUEST, 1, 1), ADDR, 10) is None
    assert srv.handle(encode(KIND_REQUEST, 1, 1, key=b"wrong"), ADDR, 10) is None
    good = bytearray(encode(KIND_REQUEST, 1, 1, key=KEY))
    good[10] ^= 1
    assert srv.handle(bytes(good), ADDR, 10) is None
    assert srv.stats.dropped == {"untagged": 1, "bad_tag": 2}
    rep = srv.handle(encode(KIND_REQUEST, 1, 1, key=KEY), ADDR, 10)
    assert rep is not None and decode(rep, KEY).seq == 1
    assert decode(rep, b"other") == "bad_tag"  # the client rejects a reply under another key


def test_drop_reasons_counted():
    srv = EchoResponder()
    good = encode(KIND_REQUEST, 1, 1)
    cases = {
        "short": good[:39],
        "bad_magic": b"XXXX" + good[4:],
        "bad_version": good[:4] + b"\x02" + good[5:],
        "bad_kind": good[:5] + b"\x07" + good[6:],
        "bad_length": good + b"\0",
        "not_request": encode(KIND_REPLY, 1, 1, 2, 3),
    }
    for reason, dgram in cases.items():
        assert srv.handle(dgram, ADDR, 1) is None, reason
    assert srv.stats.dropped == {k: 1 for k in cases}
    assert srv.stats.answered == 0


def test_rate_limit_per_source_token_bucket():
    srv = EchoResponder(rate_limit=100)  # burst 100
    req = encode(KIND_REQUEST, 1, 1)
    answered = sum(srv.handle(req, ADDR, 0) is not None for _ in range(150))
    assert answered == 100 and srv.stats.dropped["rate_limited"] == 50
    assert srv.handle(req, ("10.0.0.10", 1), 0) is not None  # another source has its own bucket
    assert srv.handle(req, ADDR, 5_000_000) is None  # 5 ms refills 0.5 token: still empty
    assert srv.handle(req, ADDR, 10_000_000) is not None  # 10 ms at 100/s = one token


def test_token_bucket_table_is_bounded():
    tb = TokenBuckets(10, 10, max_sources=100)
    for i in range(1000):
        tb.allow(("src", i), 0)
    assert len(tb._b) == 100


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=120), st.booleans())
def test_responder_survives_fuzz(data, keyed):
    srv = EchoResponder(key=KEY if keyed else None)
    rep = srv.handle(data, ADDR, 123)
    assert srv.stats.answered + sum(srv.stats.dropped.values()) == 1
    assert "internal_error" not in srv.stats.dropped
    if rep is not None:
        assert len(rep) <= len(data)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, BODY_LEN + TAG_LEN - 1), st.integers(1, 255))
def test_any_bit_flip_of_a_tagged_request_is_rejected(pos, flip):
    srv = EchoResponder(key=KEY)
    d = bytearray(encode(KIND_REQUEST, 42, 4242, key=KEY))
    d[pos] ^= flip
    assert srv.handle(bytes(d), ADDR, 1) is None
    assert srv.stats.answered == 0


def test_client_rejects_wrong_stamp_late_and_duplicate():
    srv = EchoResponder()
    cli = EchoClientCore(timeout_ns=100)
    r0 = cli.request(0, 10)
    r1 = cli.request(1, 20)
    forged = encode(KIND_REPLY, 1, 999, 30, 30)  # right seq, wrong t0: not our probe
    assert cli.on_datagram(forged, 40) is None and cli.tracker.stats.stray == 1
    assert [s.seq for s in cli.tracker.expire(110)] == [0]
    assert cli.on_datagram(srv.handle(r0, ADDR, 50), 120) is None and cli.tracker.stats.late == 1
    rep1 = srv.handle(r1, ADDR, 50)
    assert cli.on_datagram(rep1, 60).rtt_ms == pytest.approx(40 / 1e6)
    assert cli.on_datagram(rep1, 61) is None and cli.tracker.stats.duplicate == 1
    assert cli.on_datagram(b"junk", 62) is None and cli.tracker.stats.malformed == 1


def test_client_rejects_impossible_dwell():
    cli = EchoClientCore(timeout_ns=10**9)
    cli.request(0, 1000)
    # a dwell longer than the whole round trip would make the RTT negative: a forgery or a bug
    assert cli.on_datagram(encode(KIND_REPLY, 0, 1000, 0, 10_000), 2000) is None
    assert cli.tracker.stats.malformed == 1


def test_parse_hostport():
    assert parse_hostport("1.2.3.4:99") == ("1.2.3.4", 99)
    assert parse_hostport("host") == ("host", 7450)  # the slave's echo.bind port
    assert parse_hostport(":7") == ("0.0.0.0", 7)
    assert parse_hostport("[::1]:5") == ("::1", 5)
    with pytest.raises(ValueError):
        parse_hostport("h:x")
    with pytest.raises(ValueError):
        parse_hostport("h:70000")


def test_server_in_thread_on_loopback_is_stoppable_and_keyed():
    stop = threading.Event()
    ready: list[EchoServer] = []
    t = threading.Thread(target=serve, args=(("127.0.0.1", 0), KEY, stop),
                         kwargs={"on_ready": ready.append}, daemon=True)
    t.start()
    for _ in range(100):
        if ready:
            break
        time.sleep(0.01)
    port = ready[0].address[1]
    with UdpEchoProber("127.0.0.1", port, timeout_s=0.5, key=KEY) as p:
        samples = p.run(50, 200)
    assert sum(not s.lost for s in samples) == 50
    with UdpEchoProber("127.0.0.1", port, timeout_s=0.2, key=b"wrong") as bad:
        assert all(s.lost for s in bad.run(5, 100))
    assert ready[0].stats.dropped.get("bad_tag") == 5
    t0 = time.monotonic()
    stop.set()
    t.join(2)
    assert not t.is_alive() and time.monotonic() - t0 < 1.0
    # garbage on the socket must not have stopped anything (checked above) nor survive the close
    assert ready[0].sock.fileno() == -1


def test_server_survives_garbage_over_the_socket():
    import os
    import socket

    stop = threading.Event()
    srv = EchoServer(("127.0.0.1", 0), rate_limit=None)
    t = srv.start_thread(stop)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(300):
        s.sendto(os.urandom(i % 90), srv.address)
    with UdpEchoProber("127.0.0.1", srv.address[1], timeout_s=0.5) as p:
        samples = p.run(20, 200)
    stop.set()
    t.join(2)
    srv.close()
    assert sum(not x.lost for x in samples) == 20
    assert sum(srv.stats.dropped.values()) == 300


# ------------------------------------------------------------------ across namespaces (root)


@pytest.mark.root
def test_udp_prober_matches_ping_and_injected_delay(require):
    require("ip", "iptables", "ping")
    from probe.netem import Injector, NetemSpec
    from probe.netns import NetnsLab
    from tests.probe.test_icmp import PingAlongside

    with NetnsLab() as lab, Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=15)), \
            Injector(lab.b.ns, lab.b.dev, NetemSpec(delay_ms=15)):
        stop = threading.Event()
        with lab.b.entered():
            srv = EchoServer((lab.b.addr, 0))
        t = srv.start_thread(stop)
        try:
            with lab.a.entered():
                prober = UdpEchoProber(lab.b.addr, srv.address[1], timeout_s=0.5)
            ping = PingAlongside(lab.a, lab.b.addr, 200, 0.01)
            with prober:
                samples = prober.run(200, 100)
            theirs = ping.median()
        finally:
            stop.set()
            t.join(2)
            srv.close()
    ok = [s for s in samples if not s.lost]
    ours = statistics.median(s.rtt_ms for s in ok)
    assert len(ok) == 200
    assert abs(ours - theirs) < 1.0, (ours, theirs)
    assert abs(ours - 30.0) < 1.0, ours
    # one machine, one monotonic clock: the NTP-style offset must be ~0 (symmetric 15 ms each way)
    assert abs(statistics.median(s.offset_ms for s in ok)) < 0.5


@pytest.mark.root
def test_udp_loss_counted_both_directions(require):
    require("ip", "iptables")
    from probe.netem import Injector, NetemSpec
    from probe.netns import NetnsLab

    p, n = 0.1, 400
    with NetnsLab() as lab, Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=1, loss=p), seed=2) as ia, \
            Injector(lab.b.ns, lab.b.dev, NetemSpec(delay_ms=1, loss=p), seed=3) as ib:
        stop = threading.Event()
        with lab.b.entered():
            srv = EchoServer((lab.b.addr, 0))
        t = srv.start_thread(stop)
        with lab.a.entered():
            prober = UdpEchoProber(lab.b.addr, srv.address[1], timeout_s=0.3)
        with prober:
            samples = prober.run(n, 200)
        stop.set()
        t.join(2)
        srv.close()
        da, db = ia.stats()["dropped"], ib.stats()["dropped"]
    lost = sum(s.lost for s in samples)
    assert lost == prober.stats.lost == da + db  # each probe crosses each injector at most once
    q = 1 - (1 - p) ** 2
    assert abs(lost - n * q) < 4 * (n * q * (1 - q)) ** 0.5, lost


def test_bind_waits_a_bounded_time_for_a_port_in_use():
    """A restarted daemon's echo port may still be held by its killed predecessor's echo process for a
    moment: ``wait_s`` retries while the address is in use, and still refuses in one line after it."""
    from probe.prober import ProberError
    from probe.udpecho import bind_udp

    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    port = holder.getsockname()[1]
    with pytest.raises(ProberError, match="cannot bind UDP"):
        bind_udp(("127.0.0.1", port))  # no wait: at once
    t0 = time.monotonic()
    with pytest.raises(ProberError, match="in use"):
        bind_udp(("127.0.0.1", port), wait_s=0.3)
    assert 0.3 <= time.monotonic() - t0 < 2.0
    threading.Timer(0.3, holder.close).start()  # the predecessor goes away
    s = bind_udp(("127.0.0.1", port), wait_s=5.0)
    assert s.getsockname()[1] == port
    s.close()


def test_the_echo_process_dies_with_its_killed_parent_even_when_it_cannot_run():
    """SIGKILL a parent of an EchoProcess whose child is stopped (standing in for a niced child that a
    loaded machine does not schedule): the kernel kills the child with it and frees the port at once, so
    a restarted daemon can bind it. (A SIGTERM death signal would wait in a stopped child forever.)"""
    import os
    import signal
    import subprocess
    import sys

    from probe.udpecho import bind_udp

    code = ("import sys, time\nfrom probe.udpecho import EchoProcess\n"
            "e = EchoProcess(('127.0.0.1', 0), None, None)\n"
            "print(e.address[1], e.proc.pid, flush=True)\ntime.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        port, child = map(int, parent.stdout.readline().split())
        with UdpEchoProber("127.0.0.1", port, timeout_s=0.5) as p:  # an answer: the child serves, so it has
            assert any(not x.lost for x in p.run(20, 50))  # set its death signal (before serving)
        os.kill(child, signal.SIGSTOP)
        parent.kill()
        parent.wait(timeout=5)
        s = bind_udp(("127.0.0.1", port), wait_s=3.0)  # ProberError if the stopped child still held it
        s.close()
    finally:
        if parent.poll() is None:
            parent.kill()
