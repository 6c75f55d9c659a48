"""Heavy fuzzing of the two things that parse bytes from the network (issue 5): the wire packet decoder
(as the daemons call it: ``Link.receive``, keyed, with the replay window) and the UDP echo server (its
sans-I/O responder, then the real socket server on loopback). Seeded loops, >= 1e5 inputs each, a few
seconds in all: no crash, no exception escaping, every input accounted for by a reason, and nothing
accepted that was not signed with the key."""

from __future__ import annotations

import hmac
import random
import socket
import struct
import threading
import time

from common.proto.link import Link
from common.wire.packet import REASONS, SIZE, VERSION
from probe.udpecho import KIND_REPLY, KIND_REQUEST, EchoResponder, EchoServer
from probe.udpecho import decode as echo_decode
from probe.udpecho import encode as echo_encode

KEY = bytes(range(32))
N_DECODER = 150_000
N_ECHO = 120_000
N_SOCKET = 20_000


def _mutants(rng: random.Random, valid: list[bytes], signed: set):
    """An endless mix: random bytes of any length, bit flips, byte overwrites, truncations, extensions and
    splices of valid packets, struct-packed headers with random fields, and the valid packets themselves
    (replays)."""
    while True:
        r = rng.random()
        base = bytearray(rng.choice(valid))
        if r < 0.15:
            yield rng.randbytes(rng.randint(0, 200))
        elif r < 0.30:
            yield rng.randbytes(SIZE)
        elif r < 0.50:
            for _ in range(rng.randint(1, 4)):
                i = rng.randrange(len(base))
                base[i] ^= 1 << rng.randrange(8)
            yield bytes(base)
        elif r < 0.60:
            base[rng.randrange(len(base))] = rng.randrange(256)
            yield bytes(base)
        elif r < 0.70:
            yield bytes(base[: rng.randrange(len(base))])
        elif r < 0.78:
            yield bytes(base) + rng.randbytes(rng.randint(1, 64))
        elif r < 0.86:
            other = rng.choice(valid)
            k = rng.randrange(SIZE)
            yield bytes(base[:k]) + other[k:]
        elif r < 0.94:
            # a well-formed header with hostile values (NaN/inf waves, huge seqs), correctly tagged or not
            vals = [rng.choice([float("nan"), float("inf"), -float("inf"), 1e308, -0.0, rng.uniform(-1e6, 1e6)])
                    for _ in range(3)]
            gains = [rng.choice([float("nan"), -1.0, 0.0, 10.0, rng.uniform(-1e3, 1e3)]) for _ in range(2)]
            flags = rng.choice([0x08, 0x0C, 0x00, rng.randrange(256)])
            # the dof field: mostly the receiver's 1, sometimes 0 (refused) or 2 (then the length is wrong)
            body = struct.pack("<4sBBHQQQdddQQQddQQ", b"WTLP", VERSION, flags, rng.choice([1, 1, 1, 0, 2]),
                               rng.choice([7, 8]), rng.randrange(1 << 64), rng.randrange(1 << 64), *vals,
                               rng.randrange(1 << 64), rng.randrange(1 << 64), rng.randrange(1 << 64), *gains,
                               rng.randrange(1 << 64), rng.randrange(1 << 64))
            if rng.random() < 0.5:  # signed with the right key: the checks after the tag must hold too
                d = body + hmac.digest(KEY, body, "sha256")[:16]
                signed.add(d)
                yield d
            else:
                yield body + rng.randbytes(16)
        else:
            yield bytes(base)  # a replay of a genuine packet
        if rng.random() < 0.001:
            yield rng.choice([None, 12345, "text", memoryview(base), bytearray(base)])


def test_packet_decoder_fuzz():
    rng = random.Random(20261214)
    sender = Link(7, KEY, "slave")
    rx = Link(7, KEY, "master")
    sender.candidate_epoch = rx.epoch  # as if the sender had heard rx: its packets echo rx's epoch (fresh)
    valid = [sender.encode(1_000_000 * i, rng.uniform(-5, 5), rng.uniform(-5, 5), 1.0) for i in range(256)]
    signed = set(valid)
    gen = _mutants(rng, valid, signed)
    t0 = time.monotonic()
    accepted = 0
    for n in range(N_DECODER):
        d = next(gen)
        p = rx.receive(d, 1_000_000 * n)  # never raises, by contract
        if p is not None:
            accepted += 1
            assert isinstance(d, (bytes, bytearray, memoryview)) and bytes(d) in signed, \
                "accepted a datagram nobody signed"
    elapsed = time.monotonic() - t0
    c = rx.counters.as_dict()
    assert set(c) <= {"ok", "tx", *REASONS}
    assert c["ok"] == accepted and c["ok"] + sum(c[r] for r in REASONS) == N_DECODER, c
    # every genuine packet is accepted at most once (each later copy is a replay)
    assert 0 < accepted <= len(valid)
    for reason in ("length", "magic", "reserved", "bad_tag", "session", "direction", "non_finite"):
        assert c[reason] > 100, (reason, c)
    assert c["bad_gain"] > 10, c  # rarer: a hostile gain must also pass the tag, session and direction checks
    assert c["unproven"] > 10, c  # hostile signed headers with a random epoch: not an answer to rx's epoch
    # replays: duplicates while in the window; once a signed packet with a huge seq was accepted, too old
    assert c["duplicate"] + c["too_old"] + c["stale"] > 1000, c
    assert elapsed < 30, f"{N_DECODER} inputs took {elapsed:.1f} s"
    print(f"MEASURED fuzz_decoder n={N_DECODER} s={elapsed:.2f} counters={c}")


def test_echo_responder_fuzz():
    rng = random.Random(42)
    for key in (None, KEY):
        resp = EchoResponder(key, rate_limit=None)
        valid = [echo_encode(KIND_REQUEST, i, 1000 + i, key=key) for i in range(64)]
        t0 = time.monotonic()
        replies = 0
        for n in range(N_ECHO):
            r = rng.random()
            if r < 0.3:
                d = rng.randbytes(rng.randint(0, 120))
            else:
                b = bytearray(rng.choice(valid))
                if r < 0.7:
                    b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
                elif r < 0.8:
                    b = b[: rng.randrange(len(b))]
                elif r < 0.9:
                    b += rng.randbytes(rng.randint(1, 32))
                d = bytes(b)
            out = resp.handle(d, ("10.0.0.9", 4000 + n % 50), 10_000 + n)
            if out is not None:
                replies += 1
                p = echo_decode(out, key)
                assert not isinstance(p, str) and p.kind == KIND_REPLY, p
        elapsed = time.monotonic() - t0
        st = resp.stats.as_dict()
        assert st["answered"] == replies and replies + sum(st["dropped"].values()) == N_ECHO, st
        assert "internal_error" not in st["dropped"], st
        assert elapsed < 30
        print(f"MEASURED fuzz_echo key={key is not None} n={N_ECHO} s={elapsed:.2f} stats={st}")


def test_echo_server_socket_survives_a_junk_flood():
    """The real server on loopback: a bounded junk flood, then a genuine request is still answered."""
    rng = random.Random(3)
    srv = EchoServer(("127.0.0.1", 0), None, rate_limit=None)
    stop = threading.Event()
    th = srv.start_thread(stop)
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.settimeout(2.0)
    try:
        t0 = time.monotonic()
        for i in range(N_SOCKET):
            c.sendto(rng.randbytes(rng.randint(0, 1400)), srv.address)
            if i % 500 == 0:
                time.sleep(0.002)  # let the server drain instead of overflowing its buffer
        c.sendto(echo_encode(KIND_REQUEST, 99, 123), srv.address)
        data, _ = c.recvfrom(2048)
        p = echo_decode(data, None)
        assert not isinstance(p, str) and p.kind == KIND_REPLY and p.seq == 99
        assert th.is_alive()
        elapsed = time.monotonic() - t0
    finally:
        stop.set()
        th.join(timeout=2)
        srv.close()
        c.close()
    st = srv.stats.as_dict()
    assert st["answered"] >= 1 and "internal_error" not in st["dropped"], st
    assert sum(st["dropped"].values()) <= N_SOCKET
    print(f"MEASURED fuzz_echo_socket n={N_SOCKET} s={elapsed:.2f} stats={st}")
