"""One-way latency of our packet path (Link.encode + Zenoh + Link.receive) vs a raw UDP socket carrying the
same encoded packets, loopback, two processes (spawn), 1 kHz, same run, for Zenoh's data-path options.

Latency = receiver's monotonic clock after ``Link.receive`` accepted the packet minus the packet's send_ns
(CLOCK_MONOTONIC is system-wide, so the two processes share it). Both receivers poll the same way:
drain without blocking, then sleep 50 us when empty (the daemons poll once per tick instead, which adds
up to one period, identically for both).

Variants (``TransportConfig`` fields; both sides alike): the default (``udp/`` with its ``tcp/`` control
sibling, express, REAL_TIME, DROP, real-time queue 16), ``tcp/``, Zenoh's low-latency unicast mode
(``lowlatency``, QoS off) on ``tcp/`` and on a bare ``udp/`` link (low-latency mode keeps one link per
peer, so with the tcp control sibling it runs everything over TCP: the only ``udp/`` variant is without
the sibling, whose declarations are unprotected -- measured for the record, not eligible as default),
express off and tx batching off. ``BENCH_TRANSPORT_ALL=1`` runs them all, otherwise the default, tcp/ and
the two low-latency ones. ``BENCH_TRANSPORT_ROUNDS`` (default 2) rounds interleave the variants; each
line gives the median over rounds of the per-round median / p99 and their range, and the ratio to the
raw UDP socket of the same round (target: median <= 1.5x, p99 <= 2x). As root, two more lines: the
daemon pair in network namespaces over ``udp/`` and over ``tcp/`` with 20 ms one-way delay and
``BENCH_TRANSPORT_LOSS`` (2 %) loss each way -- TCP's retransmission holds every later packet behind a
lost one, which loopback never shows. Each round runs the variants
(the raw socket among them) in a new random order. As root both ends run SCHED_FIFO 50 (Zenoh's threads
inherit it), as the daemons do with ``--realtime``; ``BENCH_TRANSPORT_RT=0`` measures SCHED_OTHER.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import random
import socket
import sys
import time

import numpy as np

from bench import ratio as bench_ratio

N = int(os.environ.get("BENCH_TRANSPORT_N", "3000"))
ROUNDS = int(os.environ.get("BENCH_TRANSPORT_ROUNDS", "2"))
WARM = 300
KEY = bytes(range(32))


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# As root both ends run SCHED_FIFO 50, as the daemons do with --realtime (Zenoh's threads, created after it,
# inherit it): on a shared machine the SCHED_OTHER numbers measure the other jobs. BENCH_TRANSPORT_RT=0: not.
REALTIME = os.geteuid() == 0 and os.environ.get("BENCH_TRANSPORT_RT", "1") != "0"


def _fifo(on: bool) -> None:
    if REALTIME:
        os.sched_setscheduler(0, os.SCHED_FIFO if on else os.SCHED_OTHER, os.sched_param(50 if on else 0))


def _receiver(kind: str, ep: str, total: int, ready, done, out, opts: dict) -> None:
    from common.proto.link import Link

    _fifo(True)

    # prove=False: the one-way bench has no echo path, so the epoch handshake cannot complete; the rest of
    # the receive path (HMAC, replay window, staleness) runs as in the daemons
    link = Link(1, KEY, "slave", prove=False)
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

        opts = dict(opts)
        side = {"connect": (ep,)} if opts.pop("reverse", False) else {"listen": (ep,)}
        t = ZenohTransport(TransportConfig(session="bench", **side, **opts), "slave")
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


def _sender(kind: str, ep: str, total: int, opts: dict) -> None:
    _fifo(True)
    try:
        _send(kind, ep, total, opts)
    finally:
        _fifo(False)  # the sender runs in the benchmark's own process


def _send(kind: str, ep: str, total: int, opts: dict) -> None:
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

        opts = dict(opts)
        side = {"listen": (ep,)} if opts.pop("reverse", False) else {"connect": (ep,)}
        t = ZenohTransport(TransportConfig(session="bench", **side, **opts), "master")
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


def measure(kind: str, ep: str, opts: dict | None = None) -> dict:
    opts = opts or {}
    ctx = mp.get_context("spawn")  # never fork a process that may hold a Zenoh session
    ready, done, out = ctx.Event(), ctx.Event(), ctx.Queue()
    total = WARM + N
    p = ctx.Process(target=_receiver, args=(kind, ep, total, ready, done, out, opts))
    p.start()
    try:
        if not ready.wait(30):
            raise RuntimeError(f"{kind} receiver did not start")
        _sender(kind, ep, total, opts)  # returns 0.3 s after the last send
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


def _ep(proto: str) -> str:
    return f"{proto}/127.0.0.1:{_free_port(socket.SOCK_STREAM if proto == 'tcp' else socket.SOCK_DGRAM)}"


# (label, proto, TransportConfig overrides, in the short run)
VARIANTS = [
    ("Zenoh udp/ (default)", "udp", {}, True),
    ("Zenoh tcp/", "tcp", {}, True),
    ("Zenoh tcp/ lowlatency", "tcp", {"lowlatency": True}, True),
    ("Zenoh udp/ lowlatency*", "udp", {"lowlatency": True, "tcp_control": False}, True),
    ("Zenoh udp/ to connector", "udp", {"reverse": True}, False),
    ("Zenoh tcp/ to connector", "tcp", {"reverse": True}, False),
    ("Zenoh udp/ express off", "udp", {"express": False}, False),
    ("Zenoh udp/ no batching", "udp", {"batching": False}, False),
    ("Zenoh tcp/ express off", "tcp", {"express": False}, False),
]


LOSS = float(os.environ.get("BENCH_TRANSPORT_LOSS", "0.02"))
LOSS_S = float(os.environ.get("BENCH_TRANSPORT_LOSS_S", "8"))


def lossy_pair(proto: str, loss: float, seconds: float) -> dict:
    """The daemon pair over the netns link (20 ms one-way, ``loss`` each way) with ``proto`` endpoints:
    the master's in-band RTT quantiles after link-up and the share of the peer's packets each side used."""
    import tempfile
    from pathlib import Path

    from app.pair import run_pair
    from common.io.mcaplog import read_log

    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as d:
        res = run_pair(Path(d) / "r", root / "master" / "table_default.json", seconds, delay_ms=20, step_to_ms=None,
                       jitter_frac=0.0, loss=loss, proto=proto, mode="netns")
        if res.t_up_ns is None:
            return {"error": f"no link-up ({res.returncodes})"}
        logs = {"master": read_log(res.master_log), "slave": read_log(res.slave_log)}
        dl = logs["master"].channels["/master/delay"]
        rtt = dl["inband_rtt_ms"][dl["t_ns"].astype(np.int64) >= res.t_up_ns]
        rtt = rtt[np.isfinite(rtt)]
        used = []
        for me, peer in (("master", "slave"), ("slave", "master")):
            c, pc = logs[me].channels["/net/counters"], logs[peer].channels["/net/counters"]
            t = c["t_ns"].astype(np.int64)
            k = t >= res.t_up_ns
            tx = np.interp(t[k][[0, -1]].astype(float), pc["t_ns"].astype(np.int64).astype(float),
                           pc["tx"].astype(float))
            rx = c["rx_ok"][k].astype(float)
            used.append((rx[-1] - rx[0]) / max(tx[1] - tx[0], 1.0))
    q = np.percentile(rtt, [50, 90, 99]) if rtt.size else [float("nan")] * 3
    return {"p50": float(q[0]), "p90": float(q[1]), "p99": float(q[2]), "used": min(used), "n": int(rtt.size)}


def main() -> int:
    run_all = os.environ.get("BENCH_TRANSPORT_ALL") == "1"
    variants = [v for v in VARIANTS if run_all or v[3]]
    names = ["raw UDP socket"] + [v[0] for v in variants]
    rounds: list[dict] = []
    rng = random.Random(10)
    for _ in range(max(1, ROUNDS)):
        # a new order each round (the raw socket included), so that drifts of the shared machine's load
        # do not always favour the same variant
        order = [("raw UDP socket", "raw", {}, True), *variants]
        rng.shuffle(order)
        res = {}
        for label, proto, opts, _short in order:
            try:
                if proto == "raw":
                    res[label] = measure("udp", f"127.0.0.1:{_free_port(socket.SOCK_DGRAM)}")
                else:
                    res[label] = measure("zenoh", _ep(proto), opts)
            except Exception as e:  # noqa: BLE001 -- one variant failing must not hide the others
                res[label] = {"error": repr(e)}
        rounds.append(res)

    def agg(name: str, key: str) -> tuple[float, float, float]:
        v = [r[name][key] for r in rounds if key in r[name]]
        return (float(np.median(v)), min(v), max(v)) if v else (float("nan"),) * 3

    def ratio(name: str, key: str) -> tuple[float, float, float]:
        v = [r[name][key] / r["raw UDP socket"][key] for r in rounds
             if key in r[name] and r["raw UDP socket"].get(key, 0) > 0]
        return (float(np.median(v)), min(v), max(v)) if v else (float("nan"),) * 3

    for name in names:
        if all("error" in r[name] for r in rounds):
            print(f"  {name:<24} FAILED: {rounds[0][name]['error']}")
            continue
        md, p9 = agg(name, "median"), agg(name, "p99")
        rm, rp = ratio(name, "median"), ratio(name, "p99")
        n = min(r[name].get("n", 0) for r in rounds)
        rej = max(r[name].get("drops", 0) for r in rounds)
        print(f"  {name:<24} n>={n:5d}/{N} median {md[0]:6.1f} us ({md[1]:.0f}-{md[2]:.0f}) {rm[0]:4.2f}x raw UDP "
              f"({rm[1]:.2f}-{rm[2]:.2f})  p99 {p9[0]:7.1f} us ({p9[1]:.0f}-{p9[2]:.0f}) {rp[0]:4.2f}x "
              f"({rp[1]:.2f}-{rp[2]:.2f})  rejected {rej}")
    lossy = {}
    if os.geteuid() == 0 and LOSS > 0:  # the decision's other half: a lossy, delayed path (netns, daemons)
        for proto in ("udp", "tcp"):
            try:
                lossy[proto] = lossy_pair(proto, LOSS, LOSS_S)
            except Exception as e:  # noqa: BLE001
                lossy[proto] = {"error": repr(e)}
        for proto, r in lossy.items():
            if "error" in r:
                print(f"  daemon pair over {proto}/, 20 ms one-way, {100 * LOSS:g} % loss: FAILED {r['error']}")
                continue
            u = lossy.get("udp", {})
            vs = ""
            if proto != "udp" and "p90" in u:
                vs = (f"; p90 vs udp/ {bench_ratio(r['p90'], u['p90'], 2)}, "
                      f"p99 vs udp/ {bench_ratio(r['p99'], u['p99'], 2)}")
            print(f"  daemon pair over {proto + '/':<5} 20 ms one-way, {100 * LOSS:g} % loss each way: in-band RTT "
                  f"p50 {r['p50']:.1f} p90 {r['p90']:.1f} p99 {r['p99']:.1f} ms ({r['n']} samples), packets used "
                  f">= {100 * r['used']:.1f} %{vs}")
    d = "Zenoh udp/ (default)"
    rm, rp = ratio(d, "median"), ratio(d, "p99")
    print(f"bench_transport: {len(rounds)} rounds, {'SCHED_FIFO' if REALTIME else 'SCHED_OTHER'}, "
          f"load average {os.getloadavg()[0]:.1f}; "
          f"default path (encode + Zenoh udp/ + decode) median "
          f"{agg(d, 'median')[0]:.1f} us vs raw UDP {agg('raw UDP socket', 'median')[0]:.1f} us: ratio {rm[0]:.2f}x "
          f"(target 1.5x {'met' if rm[0] <= 1.5 else 'MISSED'}), p99 ratio {rp[0]:.2f}x "
          f"(target 2x {'met' if rp[0] <= 2.0 else 'MISSED'}); * = udp-only link, declarations unprotected")
    return 0


if __name__ == "__main__":
    sys.exit(main())
