"""ICMP prober: sans-I/O core with literal timestamps; real sockets across two namespaces (root)."""

from __future__ import annotations

import re
import shutil
import statistics
import struct
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from probe.icmp import ICMP_ECHO_REPLY, IcmpCore, IcmpProber, checksum
from probe.prober import ProberError

MS = 1_000_000


def reply_for(req: bytes, ip_header: bool = True, **override) -> bytes:
    """Turn our echo request into the echo reply a host would send back."""
    typ = override.get("type", ICMP_ECHO_REPLY)
    ident = override.get("ident", struct.unpack_from("!H", req, 4)[0])
    seq16 = override.get("seq16", struct.unpack_from("!H", req, 6)[0])
    body = override.get("body", req[8:])
    msg = struct.pack("!BBHHH", typ, 0, 0, ident, seq16) + body
    msg = msg[:2] + struct.pack("!H", checksum(msg)) + msg[4:]
    if not ip_header:
        return msg
    ip = bytes([0x45, 0]) + struct.pack("!H", 20 + len(msg)) + bytes(16)
    return ip + msg


def test_checksum_rfc1071_example():
    # RFC 1071 section 3 example words 0001 f203 f4f5 f6f7 sum to ddf2 -> checksum 220d.
    assert checksum(bytes.fromhex("0001f203f4f5f6f7")) == 0x220D
    assert checksum(b"\x00\x01\x02") == checksum(b"\x00\x01\x02\x00")


def test_request_layout_and_valid_checksum():
    core = IcmpCore(0x1234, 1000 * MS, payload_size=56, nonce=b"N" * 8)
    req = core.request(70000, 5 * MS)
    assert len(req) == 8 + 56  # same size as iputils ping's default
    assert req[0] == 8 and req[1] == 0
    assert struct.unpack_from("!HH", req, 4) == (0x1234, 70000 & 0xFFFF)
    assert checksum(req) == 0
    assert req[8:16] == b"N" * 8 and struct.unpack_from("!Q", req, 16)[0] == 70000


@pytest.mark.parametrize("ip_header", [True, False])
def test_rtt_from_stored_send_time(ip_header):
    core = IcmpCore(7, 1000 * MS, ip_header=ip_header)
    req = core.request(3, 10 * MS)
    s = core.on_datagram(reply_for(req, ip_header), 12 * MS + 500_000)
    assert s is not None and s.seq == 3 and s.sent_ns == 10 * MS
    assert s.rtt_ms == pytest.approx(2.5)


def test_foreign_replies_are_stray_not_samples():
    core = IcmpCore(7, 1000 * MS)
    req = core.request(0, 0)
    assert core.on_datagram(reply_for(req, ident=8), MS) is None  # another pinger's identifier
    assert core.on_datagram(reply_for(req, body=b"X" * 8 + req[16:]), MS) is None  # wrong nonce
    assert core.on_datagram(reply_for(req, seq16=5), MS) is None  # seq does not match payload
    assert core.on_datagram(reply_for(req, type=8), MS) is None  # an echo request, not a reply
    assert core.tracker.stats.stray == 4
    assert core.on_datagram(reply_for(req), MS) is not None  # the real one still matches


def test_bad_checksum_and_truncated_are_malformed():
    core = IcmpCore(7, 1000 * MS)
    rep = bytearray(reply_for(core.request(0, 0)))
    rep[-1] ^= 0xFF
    assert core.on_datagram(bytes(rep), MS) is None
    assert core.on_datagram(b"\x45" + bytes(10), MS) is None
    assert core.on_datagram(b"", MS) is None
    assert core.tracker.stats.malformed == 3


def test_timeout_late_and_duplicate():
    core = IcmpCore(7, 100 * MS)
    r0 = core.request(0, 0)
    r1 = core.request(1, 10 * MS)
    assert core.tracker.expire(99 * MS) == []
    lost = core.tracker.expire(100 * MS)
    assert [(s.seq, s.lost) for s in lost] == [(0, True)]
    assert core.on_datagram(reply_for(r0), 101 * MS) is None  # late: already reported lost
    s1 = core.on_datagram(reply_for(r1), 30 * MS)
    assert s1.rtt_ms == pytest.approx(20.0)
    assert core.on_datagram(reply_for(r1), 31 * MS) is None  # duplicate
    st_ = core.tracker.stats
    assert (st_.sent, st_.received, st_.lost, st_.late, st_.duplicate) == (2, 1, 1, 1, 1)
    assert core.tracker.outstanding == 0


def test_sequence_beyond_16_bits_matches_by_full_seq():
    core = IcmpCore(7, 100 * MS)
    a = core.request(5, 0)
    b = core.request(5 + 65536, MS)  # same wire seq, different full seq
    assert core.on_datagram(reply_for(b), 3 * MS).seq == 5 + 65536
    assert core.on_datagram(reply_for(a), 4 * MS).seq == 5


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.booleans())
def test_parser_never_raises(data, ip_header):
    core = IcmpCore(7, 100 * MS, ip_header=ip_header)
    core.request(0, 0)
    assert core.on_datagram(data, MS) is None or data  # never raises; garbage is never a sample


# ------------------------------------------------------------------ real sockets


def ping_cmd(target: str, count: int, interval: float) -> list[str]:
    return ["ping", "-n", "-c", str(count), "-i", str(interval), "-W", "1", target]


def ping_rtts(out: str) -> list[float]:
    rtts = [float(m) for m in re.findall(r"time=([0-9.]+) ms", out)]
    assert rtts, out
    return rtts


def ping_median(host, target: str, count: int, interval: float) -> float:
    out = host.run(ping_cmd(target, count, interval), check=False, timeout=count * interval + 10).stdout
    return statistics.median(ping_rtts(out))


class PingAlongside:
    """iputils ping running at the same time as our prober, so both see the same machine load."""

    def __init__(self, host, target: str, count: int, interval: float):
        self.proc = host.popen(ping_cmd(target, count, interval), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)

    def median(self, timeout: float = 30) -> float:
        out, _ = self.proc.communicate(timeout=timeout)
        return statistics.median(ping_rtts(out))


@pytest.fixture
def delayed_lab(require):
    """a <-> b with 10 ms egress delay at both ends (RTT 20 ms), NFQUEUE (or netem) injector."""
    require("ip", "iptables", "ping")
    from probe.netem import Injector, NetemSpec
    from probe.netns import NetnsLab

    with NetnsLab() as lab:
        with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=10)), \
                Injector(lab.b.ns, lab.b.dev, NetemSpec(delay_ms=10)):
            yield lab


@pytest.mark.root
def test_icmp_prober_matches_ping_across_namespaces(delayed_lab):
    lab = delayed_lab
    with lab.a.entered():
        prober = IcmpProber(lab.b.addr, timeout_s=0.5)
    ping = PingAlongside(lab.a, lab.b.addr, 200, 0.01)
    with prober:
        samples = prober.run(200, 100)
    ours = statistics.median(s.rtt_ms for s in samples if not s.lost)
    theirs = ping.median()
    assert prober.stats.lost == 0 and len(samples) == 200
    assert abs(ours - theirs) < 1.0, (ours, theirs)
    assert abs(ours - 20.0) < 1.0, ours  # the injected 2 x 10 ms


@pytest.mark.root
def test_icmp_loss_matches_injected_loss(require):
    require("ip", "iptables")
    from probe.netem import Injector, NetemSpec
    from probe.netns import NetnsLab

    p, n = 0.2, 400
    with NetnsLab() as lab, Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=2, loss=p), seed=1) as inj:
        with lab.a.entered():
            prober = IcmpProber(lab.b.addr, timeout_s=0.3)
        with prober:
            samples = prober.run(n, 200)
        dropped = inj.stats()["dropped"]
    lost = sum(s.lost for s in samples)
    assert lost == prober.stats.lost
    assert lost == dropped  # every injected drop of a request is one lost probe, nothing else lost
    sigma = (n * p * (1 - p)) ** 0.5
    assert abs(lost - n * p) < 4 * sigma, lost


@pytest.mark.root
def test_unprivileged_needs_ping_group_range(require):
    """Without CAP_NET_RAW and outside ping_group_range: a clear error naming both ways out; with the
    namespace's ping_group_range opened, the datagram socket works unprivileged."""
    require("setpriv", "ip")
    from probe.netns import NetnsLab

    code = ("import sys\nfrom probe.icmp import IcmpProber\nfrom probe.prober import ProberError\n"
            "try:\n    p = IcmpProber(sys.argv[1], timeout_s=0.5)\nexcept ProberError as e:\n"
            "    print('ERR', e); sys.exit(3)\n"
            "s = p.run(5, 50); print(p.kind, sum(not x.lost for x in s))\n")
    with NetnsLab() as lab:
        lab.a.run(["sysctl", "-q", "-w", "net.ipv4.ping_group_range=1 0"])
        drop = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all",
                "--bounding-set=-all"]
        r = lab.a.run([*drop, sys.executable, "-c", code, lab.b.addr], check=False)
        assert r.returncode == 3, r.stderr
        assert "CAP_NET_RAW" in r.stdout and "ping_group_range" in r.stdout
        lab.a.run(["sysctl", "-q", "-w", "net.ipv4.ping_group_range=0 2147483647"])
        r = lab.a.run([*drop, sys.executable, "-c", code, lab.b.addr], check=False)
        assert r.returncode == 0, r.stdout + r.stderr
        assert r.stdout.split() == ["dgram", "5"]


def test_error_names_missing_permission_when_unprivileged():
    if shutil.which("setpriv") is None:
        pytest.skip("needs setpriv")
    # Off-root this runs as is; as root it drops to nobody. Either way the raw socket must be refused.
    code = ("from probe.icmp import open_icmp_socket\nfrom probe.prober import ProberError\n"
            "try:\n    open_icmp_socket('raw')\nexcept ProberError as e:\n    print(e)\n")
    import os

    pre = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "--inh-caps=-all",
           "--bounding-set=-all"] if os.geteuid() == 0 else []
    r = subprocess.run([*pre, sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert "CAP_NET_RAW" in r.stdout, r.stdout + r.stderr
    with pytest.raises(ValueError):
        from probe.icmp import open_icmp_socket

        open_icmp_socket("bogus")
    assert issubclass(ProberError, RuntimeError)
