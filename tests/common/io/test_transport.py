"""Real Zenoh sessions on 127.0.0.1: round trips over udp/ and tcp/ (and tls/), liveliness, config
precedence, killed peer detection by its own lease, clean exit."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from common.errors import UserError
from common.io.transport import TransportConfig, ZenohTransport, build_zenoh_config
from common.proto.link import Link

ROOT = Path(__file__).resolve().parents[3]
pytestmark = pytest.mark.timeout(60)


def wait_for(pred, timeout=5.0, step=0.005):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return time.monotonic() - t0
        time.sleep(step)
    return None


def alive_both(m, s) -> bool:
    m.poll_liveliness()
    s.poll_liveliness()
    return m.peer_alive is True and s.peer_alive is True


def exchange(m: ZenohTransport, s: ZenohTransport, n: int = 50) -> tuple[list, list]:
    got_s, got_m = [], []
    for i in range(n):
        m.send(b"m%04d" % i)
        s.send(b"s%04d" % i)
        time.sleep(0.001)
        got_s += s.poll()
        got_m += m.poll()
    def drained():
        got_s.extend(s.poll())
        got_m.extend(m.poll())
        return len(got_s) >= n and len(got_m) >= n

    wait_for(drained, timeout=2)
    return got_m, got_s


@pytest.mark.parametrize("proto", ["udp", "tcp"])
def test_round_trip_and_liveliness(proto, free_port):
    port = free_port(socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM)
    ep = f"{proto}/127.0.0.1:{port}"
    with ZenohTransport(TransportConfig(session="rt", listen=(ep,)), "master") as m:
        with ZenohTransport(TransportConfig(session="rt", connect=(ep,)), "slave") as s:
            assert wait_for(lambda: alive_both(m, s)) is not None
            got_m, got_s = exchange(m, s)
            # loopback, no load: every datagram arrives, in order, each side only gets the other's direction
            assert got_s == [b"m%04d" % i for i in range(50)]
            assert got_m == [b"s%04d" % i for i in range(50)]
            assert any(proto in lk for lk in m.links())
        # slave closed: the master sees it vanish quickly (clean close sends a DELETE)
        assert wait_for(lambda: (m.poll_liveliness(), m.peer_alive is False)[-1], timeout=3) is not None
        # and appear again when a new slave comes up
        with ZenohTransport(TransportConfig(session="rt", connect=(ep,)), "slave") as s2:
            assert wait_for(lambda: alive_both(m, s2)) is not None
            evs = []
            assert s2.send(b"again")
            assert wait_for(lambda: (evs.extend(m.poll()), evs == [b"again"])[-1], timeout=2) is not None
    assert m.send(b"x") is False and m.poll() == []


def test_link_over_zenoh_in_band_rtt(free_port):
    port = free_port()
    ep = f"udp/127.0.0.1:{port}"
    key = os.urandom(32)
    lm, ls = Link(1, key, "master"), Link(1, key, "slave")
    with ZenohTransport(TransportConfig(session="l", listen=(ep,)), "master") as m, \
            ZenohTransport(TransportConfig(session="l", connect=(ep,)), "slave") as s:
        assert wait_for(lambda: alive_both(m, s)) is not None
        for _ in range(200):
            now = time.monotonic_ns()
            for d in s.poll():
                ls.receive(d, now)
            s.send(ls.encode(now, 0.0, 0.0, 0.0))
            for d in m.poll():
                lm.receive(d, now)
            m.send(lm.encode(now, 1.0, 0.0, 0.0))
            time.sleep(0.001)
    assert lm.counters["ok"] > 150 and ls.counters["ok"] > 150
    # the only refusals: the handshake's first packets, sent before their sender had heard its peer's epoch
    assert lm.counters.drops() == lm.counters["unproven"] <= 20 and ls.counters.drops() == ls.counters["unproven"] <= 20
    rtts = sorted(r for _, r in lm.rtt_samples)
    # loopback RTT through two Zenoh hops, measured in-band: well under 50 ms, above 10 us
    assert 10_000 < rtts[len(rtts) // 2] < 50_000_000


def test_data_path_knobs_reach_the_zenoh_config():
    import json

    def get(c, k):
        return json.loads(c.get_json(k))

    d = build_zenoh_config(TransportConfig(session="k"))
    assert get(d, "transport/unicast/lowlatency") is False and get(d, "transport/unicast/qos/enabled") is True
    assert get(d, "transport/link/tx/queue/batching/enabled") is True
    c = build_zenoh_config(TransportConfig(session="k", lowlatency=True, batching=False))
    assert get(c, "transport/unicast/lowlatency") is True
    assert get(c, "transport/unicast/qos/enabled") is False  # Zenoh refuses lowlatency with QoS
    assert get(c, "transport/link/tx/queue/batching/enabled") is False


def test_lowlatency_round_trip_over_tcp(free_port):
    # the low-latency transport (one link, no tx queue) carries data and liveliness; links() must not
    # raise (Zenoh panics listing a low-latency transport's links: a BaseException)
    port = free_port(socket.SOCK_STREAM)
    ep = f"tcp/127.0.0.1:{port}"
    cfg = {"session": "ll", "lowlatency": True}
    with ZenohTransport(TransportConfig(listen=(ep,), **cfg), "master") as m, \
            ZenohTransport(TransportConfig(connect=(ep,), express=False, **cfg), "slave") as s:
        assert wait_for(lambda: alive_both(m, s)) is not None
        got_m, got_s = exchange(m, s, 20)
        assert got_s == [b"m%04d" % i for i in range(20)] and got_m == [b"s%04d" % i for i in range(20)]
        assert isinstance(m.links(), list)


def test_user_config_precedence(tmp_path):
    zf = tmp_path / "z.json5"
    zf.write_text('{ // a comment: JSON5\n transport: { link: { tx: { lease: 3000 } } },\n'
                  ' listen: { endpoints: ["tcp/127.0.0.1:0"] } }\n')
    c = build_zenoh_config(TransportConfig(session="p", zenoh_config=zf))
    assert json.loads(c.get_json("transport/link/tx/lease")) == 3000  # the user's value kept
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(c.get_json("transport/link/tx/queue/size/real_time")) == 16  # ours fills the gap
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    c2 = build_zenoh_config(TransportConfig(session="p", zenoh_config=zf, listen=("udp/127.0.0.1:9",)))
    # explicit flag wins (a udp/ endpoint gets its tcp/ control sibling, see TransportConfig.tcp_control)
    assert json.loads(c2.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9?rel=1", "udp/127.0.0.1:9?rel=0"]
    c3 = build_zenoh_config(TransportConfig(session="p"))
    assert json.loads(c3.get_json("listen/endpoints")) == []  # no surprise default listener
    assert json.loads(c3.get_json("mode")) == "peer"
    (tmp_path / "bad.json5").write_text("{ nope: ")
    with pytest.raises(UserError, match="invalid Zenoh config"):
        build_zenoh_config(TransportConfig(session="p", zenoh_config=tmp_path / "bad.json5"))
    with pytest.raises(UserError, match="not found"):
        build_zenoh_config(TransportConfig(session="p", zenoh_config=tmp_path / "none.json5"))
    with pytest.raises(ValueError):
        TransportConfig(session="a/b")
    with pytest.raises(ValueError, match="tls_cert"):
        TransportConfig(session="a", listen=("tls/127.0.0.1:1",))
    with pytest.raises(ValueError, match="tls_ca"):
        TransportConfig(session="a", connect=("quic/127.0.0.1:1",))
    with pytest.raises(ValueError, match="mtls"):
        TransportConfig(session="a", mtls=True)
    # mutual TLS is the default with TLS endpoints (issue 8): a CA-only client is refused at start ...
    with pytest.raises(ValueError, match="mtls .on by default"):
        TransportConfig(session="a", connect=("tls/127.0.0.1:1",), tls_ca=tmp_path / "ca.crt")
    # ... unless plain TLS is asked for; without TLS endpoints it stays off
    assert not TransportConfig(session="a", connect=("tls/127.0.0.1:1",), tls_ca=tmp_path / "ca.crt",
                               mtls=False).mtls_on
    assert not TransportConfig(session="a", connect=("udp/127.0.0.1:1",)).mtls_on
    assert TransportConfig(session="a", listen=("tls/127.0.0.1:1",), tls_ca=tmp_path / "ca.crt",
                           tls_cert=tmp_path / "s.crt", tls_key=tmp_path / "s.key").mtls_on


KILLED_SLAVE = textwrap.dedent("""
    import sys, time
    from common.io.transport import TransportConfig, ZenohTransport
    cfg = TransportConfig(session="k", connect=(sys.argv[1],), lease_ms=int(sys.argv[2]))
    t = ZenohTransport(cfg, "slave")
    print("up", flush=True)
    while True:
        t.send(b"x")
        time.sleep(0.01)
""")


def test_sigkilled_peer_is_detected_by_its_own_lease(free_port):
    """udp/: no FIN, so only the lease notices. The dying slave's 500 ms lease counts, not our 10 s."""
    port = free_port()
    ep = f"udp/127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with ZenohTransport(TransportConfig(session="k", listen=(ep,), lease_ms=10_000), "master") as m:
        p = subprocess.Popen([sys.executable, "-c", KILLED_SLAVE, ep, "500"], stdout=subprocess.PIPE, env=env)
        try:
            assert p.stdout.readline().strip() == b"up"
            assert wait_for(lambda: (m.poll_liveliness(), m.peer_alive)[-1] is True, timeout=10) is not None
            assert wait_for(lambda: bool(m.poll()), timeout=5) is not None
        finally:
            p.send_signal(signal.SIGKILL)
            p.wait(10)
        t_gone = wait_for(lambda: (m.poll_liveliness(), m.peer_alive)[-1] is False, timeout=8)
    assert t_gone is not None and t_gone < 2.0, t_gone


EXITER = textwrap.dedent("""
    import sys
    from common.io.transport import TransportConfig, ZenohTransport
    t = ZenohTransport(TransportConfig(session="e", listen=(sys.argv[1],)), "master")
    t.send(b"x"); t.poll(); t.poll_liveliness()
    if sys.argv[2] == "ctx":
        t.close()
    print("bye", flush=True)
""")


def test_process_exits_after_close(free_port):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    r = subprocess.run([sys.executable, "-c", EXITER, ep, "ctx"], capture_output=True, timeout=30, env=env)
    assert r.returncode == 0 and b"bye" in r.stdout, r.stderr[-500:]


def test_fork_is_refused_in_child(free_port):
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with ZenohTransport(TransportConfig(session="f", listen=(ep,)), "master") as t:
        t._pid = -1  # simulate being a forked child without actually forking a zenoh process
        with pytest.raises(RuntimeError, match="fork"):
            t._check_pid()
        t._pid = os.getpid()


def _certs(d: Path, rogue: bool = False) -> None:
    def run(*a):
        subprocess.run(a, cwd=d, check=True, capture_output=True, timeout=60)

    if rogue:  # a self-signed client cert from a CA the master does not trust
        run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "rogue.key", "-out",
            "rogue.pem", "-days", "2", "-subj", "/CN=slave", "-addext",
            "subjectAltName=DNS:localhost,IP:127.0.0.1")

    run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=test-ca")
    for n in ("master", "slave"):
        run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{n}.key", "-out", f"{n}.csr",
            "-subj", f"/CN={n}")
        (d / f"{n}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                                    "keyUsage=digitalSignature,keyEncipherment\n"
                                    "extendedKeyUsage=serverAuth,clientAuth\n")
        run("openssl", "x509", "-req", "-in", f"{n}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{n}.pem", "-days", "2", "-extfile", f"{n}.ext")


@pytest.mark.slow
@pytest.mark.parametrize("proto", ["tls", "quic"])
def test_tls_and_quic_round_trip(tmp_path, require, proto, free_port):
    require("openssl")
    _certs(tmp_path, rogue=proto == "tls")
    port = free_port(socket.SOCK_STREAM if proto == "tls" else socket.SOCK_DGRAM)
    ep = f"{proto}/localhost:{port}"
    ca = tmp_path / "ca.pem"
    mc = TransportConfig(session="s", listen=(ep,), tls_ca=ca, tls_cert=tmp_path / "master.pem",
                         tls_key=tmp_path / "master.key", mtls=True)
    sc = TransportConfig(session="s", connect=(ep,), tls_ca=ca, tls_cert=tmp_path / "slave.pem",
                         tls_key=tmp_path / "slave.key", mtls=True)
    with ZenohTransport(mc, "master") as m, ZenohTransport(sc, "slave") as s:
        assert wait_for(lambda: alive_both(m, s), timeout=10) is not None
        got_m, got_s = exchange(m, s, 20)
        assert len(got_s) == 20 and len(got_m) == 20
        assert any(lk.startswith(proto) for lk in m.links())

    if proto != "tls":
        return
    # mTLS: a slave presenting a certificate from another CA is refused; nothing gets through
    port2 = free_port(socket.SOCK_STREAM)
    ep2 = f"tls/localhost:{port2}"
    mc2 = TransportConfig(session="r", listen=(ep2,), tls_ca=ca, tls_cert=tmp_path / "master.pem",
                          tls_key=tmp_path / "master.key", mtls=True)
    rc = TransportConfig(session="r", connect=(ep2,), tls_ca=ca, tls_cert=tmp_path / "rogue.pem",
                         tls_key=tmp_path / "rogue.key", mtls=True)
    with ZenohTransport(mc2, "master") as m, ZenohTransport(rc, "slave") as s:
        t_end = time.monotonic() + 2.0
        got = []
        while time.monotonic() < t_end:
            s.send(b"intruder")
            got += m.poll()
            m.poll_liveliness()
            time.sleep(0.01)
        assert got == [] and m.peer_alive is None and m.links() == []


E2E_SLAVE = textwrap.dedent("""
    import sys, time
    from common.io import logschema
    from common.proto.link import Link
    from common.io.mcaplog import McapLog
    from common.io.rtloop import Ticker
    from common.io.transport import TransportConfig, ZenohTransport
    ep, path, key, ticks = sys.argv[1], sys.argv[2], bytes.fromhex(sys.argv[3]), int(sys.argv[4])
    link = Link(5, key, "slave")
    with ZenohTransport(TransportConfig(session="e2e", connect=(ep,)), "slave") as t, McapLog(path) as log:
        ch = logschema.open_channels(log, ["/slave/state"])["/slave/state"]
        print("up", flush=True)
        tk = Ticker(1000)
        for k, now in tk.ticks(ticks):
            for d in t.poll():
                link.receive(d, now)
            p = link.peer
            F = 0.001 * k  # the slave's force this tick, sent as its wave
            t.send(link.encode(now, F, 0.0, 0.0, seq=k))
            log.write(ch, now, logschema.row("/slave/state", t_ns=now, seq=k, peer_seq=p.seq if p else 0,
                                             peer_send_ns=p.send_ns if p else 0, F=F,
                                             xdot=p.wave if p else 0.0, has_peer=int(p is not None)))
""")


@pytest.mark.slow
def test_two_process_loops_log_and_align(tmp_path, free_port):
    """Both sides: Ticker + Link + Zenoh + McapLog; then the eq. 6-7 metric aligns them exactly by seq."""
    from app.commands.log import metrics
    from common.io import logschema
    from common.io.mcaplog import McapLog, read_log
    from common.io.rtloop import Ticker

    key = os.urandom(32)
    ep = f"udp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    link = Link(5, key, "master")
    with ZenohTransport(TransportConfig(session="e2e", listen=(ep,)), "master") as t, \
            McapLog(tmp_path / "master.mcap") as log:
        ch = logschema.open_channels(log, ["/master/state"])["/master/state"]
        args = [sys.executable, "-c", E2E_SLAVE, ep, str(tmp_path / "slave.mcap"), key.hex(), "2500"]
        p = subprocess.Popen(args, stdout=subprocess.PIPE, env=env)
        try:
            assert p.stdout.readline().strip() == b"up"
            tk = Ticker(1000)
            for k, now in tk.ticks(3000):
                for d in t.poll():
                    link.receive(d, now)
                pk = link.peer
                xd = 0.002 * k  # the master's velocity this tick, sent as its wave
                t.send(link.encode(now, xd, 0.0, 0.0, seq=k))
                log.write(ch, now, logschema.row(
                    "/master/state", t_ns=now, seq=k, peer_seq=pk.seq if pk else 0,
                    peer_send_ns=pk.send_ns if pk else 0, xdot=xd, F=pk.wave if pk else 0.0,
                    has_peer=int(pk is not None)))
            assert p.wait(30) == 0
        finally:
            p.kill()
    r = metrics(read_log(tmp_path / "master.mcap"), read_log(tmp_path / "slave.mcap"))
    # the master logged as F exactly the slave force carried by packet k, so aligned by seq the error is 0
    assert r["force"]["matched"] > 1000 and r["force"]["unmatched"] == 0 and r["F_err"] == 0.0
    assert r["velocity"]["matched"] > 1000 and r["xdot_err"] == 0.0
    # the only refusals: the slave's packets sent before it had heard the master's epoch (the handshake)
    assert link.counters.drops() == link.counters["unproven"] <= 20 and len(link.rtt_samples) > 1000

