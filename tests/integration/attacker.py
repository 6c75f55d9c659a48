"""The attacker of tests/integration/test_attacks.py, run inside the third namespace as a process:

    python -m tests.integration.attacker raw HOST --zenoh-port 7447 --echo-port 7450 --replay FILE --n N
    python -m tests.integration.attacker zenoh HOST --zenoh-port 7447 --replay FILE --n N [--session NAME]
        [--kinds replay]
    python -m tests.integration.attacker tls HOST --zenoh-port 7447 --ca CA --cert CERT --key KEY
    python -m tests.integration.attacker tcphold HOST --zenoh-port 7447 --n 150 --renew 7 --duration 20
    python -m tests.integration.attacker flood HOST --port 7450 --kind echo --rate 50000 --duration 3

``raw``: plain UDP datagrams straight at the slave's Zenoh port and its echo port (truncated, oversized,
random, replayed whole captured Zenoh frames; for the echo port also well-formed requests at a high
rate). ``zenoh``: joins the slave's Zenoh session as a peer -- nothing stops that on a udp/ endpoint --
and publishes on the master's key: packets forged with a wrong key and with no key, truncated,
oversized and random payloads, and replays of captured genuine master packets. ``tls``: tries to join
a tls/ endpoint with the given certificate and reports whether it got a peer. ``flood``: plain UDP at one port
as fast as ``--rate`` (datagrams/s) for ``--duration`` s (``--cycles`` times, ``--off`` s apart), in batches
each millisecond: ``--kind echo``
well-formed echo requests carrying a (wrong) tag, so a keyed responder must compute an HMAC for each;
``--kind junk`` random 128-byte datagrams (for the Zenoh port). Every loop is bounded in count and in time.
Prints one JSON line: what was sent, per kind.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import struct
import sys
import time

from common.wire.packet import SIZE  # the wire packet's length (128 B, version 2)

MAX_S = 10.0  # no phase runs longer than this, whatever n is


def _junk(rng: random.Random, kind: str) -> bytes:
    if kind == "truncated":
        return rng.randbytes(rng.randint(0, SIZE - 1))
    if kind == "oversized":
        return rng.randbytes(rng.randint(SIZE + 1, 1400))
    return rng.randbytes(SIZE)  # "random": the right length, random content


def _pace(i: int, t0: float, rate: float) -> None:
    due = t0 + i / rate
    d = due - time.monotonic()
    if d > 0:
        time.sleep(d)


def raw(host: str, zport: int, eport: int, replay: list[bytes], frames: list[bytes], n: int, rate: float) -> dict:
    from probe.udpecho import KIND_REQUEST, encode

    rng = random.Random(7)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent: dict = {}
    t0 = time.monotonic()
    i = 0
    plan = [("zenoh", k) for k in ("truncated", "oversized", "random", "frame_replay", "packet_raw")] + \
           [("echo", k) for k in ("truncated", "oversized", "random", "request_flood")]
    spans: dict = {}
    for target, kind in plan:
        k0 = time.monotonic()
        port = zport if target == "zenoh" else eport
        # the echo server's per-source bucket holds one second of requests (2000): flood beyond it
        for j in range(3 * n if kind == "request_flood" else n):
            if time.monotonic() - t0 > MAX_S:
                break
            if kind == "frame_replay":
                data = frames[j % len(frames)] if frames else b""
            elif kind == "packet_raw":
                data = replay[j % len(replay)] if replay else b""
            elif kind == "request_flood":
                data = encode(KIND_REQUEST, j, time.monotonic_ns())
            else:
                data = _junk(rng, kind)
            try:
                s.sendto(data, (host, port))
                sent[f"{target}/{kind}"] = sent.get(f"{target}/{kind}", 0) + 1
            except OSError:
                sent[f"{target}/{kind}/error"] = sent.get(f"{target}/{kind}/error", 0) + 1
            i += 1
            _pace(i, t0, rate)
        spans[f"{target}/{kind}"] = time.monotonic() - k0
    # answers the echo server gave us (well-formed requests only), read back without blocking
    s.setblocking(False)
    answers = 0
    for _ in range(100_000):
        try:
            s.recvfrom(2048)
            answers += 1
        except BlockingIOError:
            break
    s.close()
    return {"sent": sent, "spans_s": spans, "echo_answers": answers, "elapsed_s": time.monotonic() - t0}


def _zenoh_config(endpoint: str, tls: dict | None = None):
    import zenoh

    c = zenoh.Config()
    for k, v in (("mode", "peer"), ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False),
                 ("listen/endpoints", []), ("connect/endpoints", [endpoint])):
        c.insert_json5(k, json.dumps(v))
    for k, v in (tls or {}).items():
        c.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    return c


def _wait_peer(session, timeout: float) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if list(session.info.peers_zid()):
            return True
        time.sleep(0.05)
    return False


ZENOH_KINDS = ("wrong_key", "no_key", "truncated", "oversized", "random", "replay")


def zenoh_attack(host: str, zport: int, replay: list[bytes], n: int, rate: float, session_name: str,
                 kinds: tuple[str, ...] = ZENOH_KINDS) -> dict:
    import zenoh

    from common.io.runconfig import session_id
    from common.wire.packet import Packet, encode

    sess = session_id(session_name)
    z = zenoh.open(_zenoh_config(f"udp/{host}:{zport}"))
    try:
        joined = _wait_peer(z, 5.0)
        time.sleep(0.5)  # let the declarations (the slave's subscriber) arrive
        pub = z.declare_publisher(f"teleop/{session_name}/m2s", congestion_control=zenoh.CongestionControl.BLOCK)
        rng = random.Random(11)
        wrong_key = os.urandom(32)
        sent: dict = {}
        t0 = time.monotonic()
        i = 0
        for kind in kinds:
            for j in range(n):
                if time.monotonic() - t0 > MAX_S:
                    break
                if kind in ("wrong_key", "no_key"):
                    # a huge seq: accepted, it would also push the replay window past every genuine packet
                    pkt = Packet(sess, (1 << 62) + j, time.monotonic_ns(), 5.0, 0.0, 0.0, 0)
                    data = encode(pkt, wrong_key if kind == "wrong_key" else None)
                elif kind == "replay":
                    if not replay:
                        break
                    data = replay[j % len(replay)]
                else:
                    data = _junk(rng, kind)
                pub.put(data)
                sent[kind] = sent.get(kind, 0) + 1
                i += 1
                _pace(i, t0, rate)
        elapsed = time.monotonic() - t0
        time.sleep(0.3)
        pub.undeclare()
    finally:
        z.close()
    return {"joined": joined, "sent": sent, "elapsed_s": elapsed}


def tls_try(host: str, zport: int, ca: str, cert: str, key: str) -> dict:
    import zenoh

    tls = {"root_ca_certificate": ca, "connect_certificate": cert, "connect_private_key": key,
           "enable_mtls": True}
    z = zenoh.open(_zenoh_config(f"tls/{host}:{zport}", tls))
    try:
        joined = _wait_peer(z, 4.0)
    finally:
        z.close()
    return {"joined": joined}


def tcp_hold(host: str, port: int, n: int, renew_s: float, duration_s: float) -> dict:
    """Open ``n`` idle TCP connections to host:port and hold them, closing and reopening all of them every
    ``renew_s`` (the issue's listener exhaustion: the listener holds each until its accept timeout)."""
    t0 = time.monotonic()
    opened = failed = rounds = 0
    socks: list[socket.socket] = []
    try:
        while time.monotonic() - t0 < min(duration_s, 60.0):
            for s in socks:
                s.close()
            socks = []
            for _ in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                s.settimeout(0.5)
                try:
                    s.connect((host, port))
                    socks.append(s)
                    opened += 1
                except OSError:
                    s.close()
                    failed += 1
            rounds += 1
            end = time.monotonic() + renew_s
            while time.monotonic() < end and time.monotonic() - t0 < duration_s:
                time.sleep(0.05)
    finally:
        for s in socks:
            s.close()
    return {"opened": opened, "failed": failed, "rounds": rounds, "elapsed_s": time.monotonic() - t0}


def _batch_sender(sock: socket.socket, pool: list[bytes]):
    """``send(n)``: the first ``n`` datagrams of ``pool`` on the connected ``sock`` in one sendmmsg(2) call
    (libc through ctypes: one Python sendto per datagram tops out near 20 k/s on this VM); returns how
    many the kernel took. Falls back to sendto where sendmmsg is missing."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if not hasattr(libc, "sendmmsg"):
        def slow(n: int) -> int:
            ok = 0
            for d in pool[:n]:
                try:
                    sock.send(d)
                    ok += 1
                except OSError:
                    pass
            return ok
        return slow

    class IoVec(ctypes.Structure):
        _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]

    class MsgHdr(ctypes.Structure):
        _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32), ("iov", ctypes.POINTER(IoVec)),
                    ("iovlen", ctypes.c_size_t), ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                    ("flags", ctypes.c_int)]

    class MMsgHdr(ctypes.Structure):
        _fields_ = [("hdr", MsgHdr), ("len", ctypes.c_uint)]

    bufs = [ctypes.create_string_buffer(d, len(d)) for d in pool]
    iovs = (IoVec * len(pool))(*[IoVec(ctypes.cast(b, ctypes.c_void_p), len(d)) for b, d in zip(bufs, pool,
                                                                                                  strict=True)])
    msgs = (MMsgHdr * len(pool))()
    for i in range(len(pool)):
        msgs[i].hdr.iov = ctypes.pointer(iovs[i])
        msgs[i].hdr.iovlen = 1
    fd = sock.fileno()

    def fast(n: int) -> int:
        r = libc.sendmmsg(fd, msgs, n, 0)
        return max(r, 0)

    fast.keep = (bufs, iovs, msgs)  # the buffers must outlive the calls
    return fast


def flood(host: str, port: int, kind: str, rate: float, duration_s: float, cycles: int = 1,
          off_s: float = 0.0) -> dict:
    """UDP datagrams at ``rate``/s for ``duration_s`` (at most MAX_S), ``cycles`` times with ``off_s`` of silence
    after each, sent in a batch each millisecond (Python cannot pace single datagrams at 50 k/s; a batch of
    50 every ms is what a link delivers anyway). Returns the on-intervals on CLOCK_MONOTONIC (``on_ns``)."""
    from probe.udpecho import BODY, FLAG_TAG, KIND_REQUEST, MAGIC, TAG_LEN, VERSION

    rng = random.Random(5)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
    pool = []
    for i in range(256):
        if kind == "echo":
            body = BODY.pack(MAGIC, VERSION, KIND_REQUEST, FLAG_TAG, 0, i, time.monotonic_ns(), 0, 0)
            pool.append(body + rng.randbytes(TAG_LEN))
        else:
            pool.append(rng.randbytes(SIZE))
    s.connect((host, port))
    send = _batch_sender(s, pool)
    sent = errors = 0
    on_ns, on_s = [], 0.0
    for c in range(cycles):
        # the namespaces share CLOCK_MONOTONIC: the test compares these stamps with its logs
        t0_ns, t0 = time.monotonic_ns(), time.monotonic()
        end = t0 + min(duration_s, MAX_S)
        n0 = sent + errors
        while True:
            now = time.monotonic()
            if now >= end:
                break
            due = n0 + int((now - t0) * rate)
            while sent + errors < due:
                n = min(due - sent - errors, len(pool))
                ok = send(n)
                sent += ok
                errors += n - ok
            time.sleep(0.001)
        on_s += time.monotonic() - t0
        on_ns.append((t0_ns, time.monotonic_ns()))
        if c < cycles - 1:
            time.sleep(off_s)
    s.close()
    return {"sent": sent, "errors": errors, "on_s": on_s, "rate": sent / max(on_s, 1e-9), "kind": kind,
            "port": port, "on_ns": on_ns}


def read_replay(path: str | None) -> tuple[list[bytes], list[bytes]]:
    """(our packets, common.wire.packet.SIZE bytes each, and whole UDP payloads) from a pcap of the master's traffic."""
    if not path:
        return [], []
    data = open(path, "rb").read()
    pkts, frames = [], []
    off = 24
    linktype = struct.unpack_from("<I", data, 20)[0] if len(data) >= 24 else 1
    while off + 16 <= len(data):
        _, _, caplen, _ = struct.unpack_from("<IIII", data, off)
        rec = data[off + 16: off + 16 + caplen]
        off += 16 + caplen
        l2 = 14 if linktype == 1 else 16  # Ethernet, or Linux cooked capture
        if len(rec) < l2 + 28:
            continue
        ihl = (rec[l2] & 0x0F) * 4
        payload = rec[l2 + ihl + 8:]
        frames.append(payload)
        k = payload.find(b"WTLP")
        if k >= 0 and len(payload) - k >= SIZE:
            pkts.append(payload[k:k + SIZE])
    return pkts, frames


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("raw", "zenoh", "tls", "tcphold", "flood"))
    ap.add_argument("host")
    ap.add_argument("--zenoh-port", type=int, default=7447)
    ap.add_argument("--echo-port", type=int, default=7450)
    ap.add_argument("--replay")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=5000.0)
    ap.add_argument("--session", default="default")
    ap.add_argument("--renew", type=float, default=7.0, help="tcphold: seconds between renewals")
    ap.add_argument("--duration", type=float, default=20.0, help="tcphold, flood: seconds in all")
    ap.add_argument("--port", type=int, default=7450, help="flood: the UDP port")
    ap.add_argument("--kind", choices=("echo", "junk"), default="echo", help="flood: what to send")
    ap.add_argument("--cycles", type=int, default=1, help="flood: this many floods of --duration s ...")
    ap.add_argument("--off", type=float, default=0.0, help="flood: ... with this many s of silence between")
    ap.add_argument("--kinds", default=",".join(ZENOH_KINDS), help="zenoh mode: what to publish, in order")
    ap.add_argument("--ca")
    ap.add_argument("--cert")
    ap.add_argument("--key")
    a = ap.parse_args(argv)
    pkts, frames = read_replay(a.replay)
    if a.mode == "raw":
        out = raw(a.host, a.zenoh_port, a.echo_port, pkts, frames, a.n, a.rate)
    elif a.mode == "zenoh":
        out = zenoh_attack(a.host, a.zenoh_port, pkts, a.n, a.rate, a.session, tuple(a.kinds.split(",")))
    elif a.mode == "flood":
        out = flood(a.host, a.port, a.kind, a.rate, a.duration, a.cycles, a.off)
    elif a.mode == "tcphold":
        out = tcp_hold(a.host, a.zenoh_port, a.n, a.renew, a.duration)
    else:
        out = tls_try(a.host, a.zenoh_port, a.ca, a.cert, a.key)
    out["replay_packets"], out["replay_frames"] = len(pkts), len(frames)
    print(json.dumps(out))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
