"""One-way latency of our packet path (Link.encode + Zenoh + Link.receive) vs a raw UDP socket carrying the
same encoded packets, loopback, two processes (spawn), 1 kHz, same run.

Latency = receiver's monotonic clock after ``Link.receive`` accepted the packet minus the packet's send_ns
(CLOCK_MONOTONIC is system-wide, so the two processes share it). Both receivers poll the same way:
drain without blocking, then sleep 50 us when empty (the daemons poll once per tick instead, which adds
up to one period, identically for both). Ratio = Zenoh median / UDP median (target <= 1.5x).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import socket
import sys
import time

import numpy as np

N = int(os.environ.get("BENCH_TRANSPORT_N", "3000"))
WARM = 300
KEY = bytes(range(32))


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _receiver(kind: str, ep: str, total: int, ready, done, out) -> None:
    from common.proto.link import Link

    link = Link(1, KEY, "slave")
    lat = np.zeros(total, np.int64)
    seqs = np.full(total, -1, np.int64)
    n = 0
    clock = time.monotonic_ns
    deadline = time.monotonic() + 30 + total / 1000
    if kind == "udp":
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        host, port = ep.rsplit(":", 1)
        s.bind((host, int(port)))
        s.setblocking(False)

        def poll():
            got = []
            while True:
                try:
                    got.append(s.recv(2048))
                except BlockingIOError:
                    return got

        close = s.close
    else:
        from common.io.transport import TransportConfig, ZenohTransport

        t = ZenohTransport(TransportConfig(session="bench", listen=(ep,)), "slave")
        poll, close = t.poll, t.close
    ready.set()
    while n < total and time.monotonic() < deadline and not done.is_set():
        batch = poll()
        if not batch:
            time.sleep(50e-6)
            continue
        for d in batch:
            p = link.receive(d, clock())
            if p is not None and n < total:
                lat[n] = clock() - p.send_ns
                seqs[n] = p.seq
                n += 1
    close()
    out.put((seqs[:n].tolist(), lat[:n].tolist(), link.counters.as_dict()))


def _sender(kind: str, ep: str, total: int, rt_queue: int = 16) -> None:
    from common.proto.link import Link

    link = Link(1, KEY, "master")
    clock = time.monotonic_ns
    if kind == "udp":
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        host, port = ep.rsplit(":", 1)
        s.connect((host, int(port)))
        send, close = s.send, s.close
        time.sleep(0.2)
    else:
        from common.io.transport import TransportConfig, ZenohTransport

        t = ZenohTransport(TransportConfig(session="bench", connect=(ep,), rt_queue=rt_queue), "master")
        t0 = time.monotonic()
        while t.peer_alive is not True and time.monotonic() - t0 < 10:
            t.poll_liveliness()
            time.sleep(0.01)
        time.sleep(0.3)  # let the subscription declaration propagate
        send, close = t.send, t.close
    t0 = clock()
    for i in range(total):
        d = t0 + i * 1_000_000
        r = d - clock()
        if r > 0:
            time.sleep(r / 1e9)
        send(link.encode(clock(), 0.1 * i, 0.0, 1.0))
    time.sleep(0.3)
    close()


def measure(kind: str, ep: str, rt_queue: int = 16) -> dict:
    ctx = mp.get_context("spawn")  # never fork a process that may hold a Zenoh session
    ready, done, out = ctx.Event(), ctx.Event(), ctx.Queue()
    total = WARM + N
    p = ctx.Process(target=_receiver, args=(kind, ep, total, ready, done, out))
    p.start()
    try:
        if not ready.wait(30):
            raise RuntimeError(f"{kind} receiver did not start")
        _sender(kind, ep, total, rt_queue)  # returns 0.3 s after the last send
        done.set()
        seqs, lat, counters = out.get(timeout=60)
    finally:
        p.join(30)
        if p.is_alive():
            p.kill()
    seqs, lat = np.asarray(seqs), np.asarray(lat) / 1000.0
    m = seqs >= WARM
    us = lat[m]
    return {"n": int(m.sum()), "median": float(np.median(us)), "p99": float(np.percentile(us, 99)),
            "max": float(us.max()), "drops": sum(v for k, v in counters.items() if k not in ("ok", "tx"))}


def main() -> int:
    res = {
        "raw UDP socket": measure("udp", f"127.0.0.1:{_free_port(socket.SOCK_DGRAM)}"),
        "Zenoh udp/": measure("zenoh", f"udp/127.0.0.1:{_free_port(socket.SOCK_DGRAM)}"),
        "Zenoh tcp/": measure("zenoh", f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"),
    }
    for name, r in res.items():
        print(f"  {name:<15} n={r['n']:5d}/{N} median {r['median']:7.1f} us  p99 {r['p99']:7.1f} us  "
              f"max {r['max']:8.1f} us  rejected {r['drops']}")
    u, z = res["raw UDP socket"], res["Zenoh udp/"]
    print(f"bench_transport: encode+Zenoh(udp/)+decode median {z['median']:.1f} us vs raw UDP "
          f"{u['median']:.1f} us, p99 {z['p99']:.1f} vs {u['p99']:.1f} us ({z['p99'] / u['p99']:.1f}x); "
          f"ratio {z['median'] / u['median']:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
