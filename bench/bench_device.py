"""Sensing latency of an external device: ``teleop device`` publishing its state (dof 3, 1 kHz) to
``ZenohDevice.read()`` returning it, same host, vs a raw UDP socket loopback carrying the same CDR messages
(encoded, sent, received, decoded), measured in the same run.

Latency = this process's monotonic clock when ``read()`` returned a new sample minus the state's ``t_ns``,
which the device stamps just before it encodes and publishes (CLOCK_MONOTONIC is system-wide, so the two
processes share it). Both receivers poll the same way: drain without blocking, then sleep 50 us when nothing
is new. A core polls once per tick instead, which adds up to one period (uniformly: half a period on average)
to both alike; the "per tick" line measures that too (reads on a 1 ms grid). Target (issue 12): <= 1 ms
median added to the sensing path. ``BENCH_DEVICE_ROUNDS`` (default 2) rounds, the variants in a new random
order each; ``BENCH_DEVICE_N`` (default 3000) samples per variant and round after 300 warm-up.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench import ratio

N = int(os.environ.get("BENCH_DEVICE_N", "3000"))
ROUNDS = int(os.environ.get("BENCH_DEVICE_ROUNDS", "2"))
WARM = 300
DOF = 3
ROOT = Path(__file__).resolve().parents[1]


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _udp_sender(port: int, total: int, start) -> None:
    from common.wire.devicemsg import encode_state

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect(("127.0.0.1", port))
    start.wait(30)
    clock = time.monotonic_ns
    t0 = clock()
    x = np.zeros(DOF)
    for i in range(total):
        r = t0 + i * 1_000_000 - clock()
        if r > 0:
            time.sleep(r / 1e9)
        x[0] = 1e-3 * i  # a state as the device would compute it
        s.send(encode_state(clock(), i + 1, x, x, x))
    s.close()


def _collect(poll, total: int, per_tick: bool, timeout_s: float) -> np.ndarray:
    """Latencies (us) of the new samples ``poll()`` returns as ``(t_ns, seq)`` or None."""
    clock = time.monotonic_ns
    lat = []
    last = None
    deadline = time.monotonic() + timeout_s
    tick = clock()
    while len(lat) < total and time.monotonic() < deadline:
        got = poll()
        now = clock()
        if got is not None and got[1] != last:
            last = got[1]
            lat.append((now - got[0]) / 1000.0)
        if per_tick:
            tick += 1_000_000
            r = tick - clock()
            if r > 0:
                time.sleep(r / 1e9)
            else:
                tick = clock()
        elif got is None or got[1] == last:
            time.sleep(50e-6)
    return np.asarray(lat[WARM:])


def measure_udp(per_tick: bool) -> dict:
    from common.wire.devicemsg import decode_state

    port = _free_port(socket.SOCK_DGRAM)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    rx.setblocking(False)
    ctx = mp.get_context("spawn")
    start = ctx.Event()
    p = ctx.Process(target=_udp_sender, args=(port, WARM + N + 200, start))
    p.start()

    def poll():
        newest = None
        while True:
            try:
                d = rx.recv(2048)
            except BlockingIOError:
                break
            m, why = decode_state(d, DOF)
            if m is not None:
                newest = (m.t_ns, m.seq)
        return newest if newest is not None else poll.last
    poll.last = None

    def tracked():
        r = poll()
        poll.last = r
        return r

    try:
        start.set()
        us = _collect(tracked, WARM + N, per_tick, 30 + N / 1000)
    finally:
        p.join(30)
        if p.is_alive():
            p.kill()
        rx.close()
    return _stats(us)


def measure_zenoh(per_tick: bool) -> dict:
    from common.io.zdevice import DeviceLinkConfig, ZenohDevice

    ep = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    dev = ZenohDevice(DeviceLinkConfig(session="bench", role="slave", dof=DOF, listen=(ep,)))
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "device", "--session", "bench", "--role", "slave",
                             "--dof", str(DOF), "--rate-hz", "1000", "--connect", ep, "--json"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})

    def poll():
        s = dev.read(time.monotonic_ns())
        return None if s is None else (dev.device_t_ns, dev.device_seq)

    try:
        t0 = time.monotonic()
        while poll() is None and time.monotonic() - t0 < 30:
            time.sleep(0.01)
        us = _collect(poll, WARM + N, per_tick, 30 + N / 1000)
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
        dev.close()
    return _stats(us)


def _stats(us: np.ndarray) -> dict:
    if us.size == 0:
        return {"error": "no samples"}
    return {"n": int(us.size), "median": float(np.median(us)), "p99": float(np.percentile(us, 99))}


VARIANTS = [
    ("raw UDP socket", measure_udp, False),
    ("ZenohDevice (tcp/)", measure_zenoh, False),
    ("raw UDP, read per 1 ms tick", measure_udp, True),
    ("ZenohDevice, read per tick", measure_zenoh, True),
]
BASE = {"ZenohDevice (tcp/)": "raw UDP socket", "ZenohDevice, read per tick": "raw UDP, read per 1 ms tick",
        "raw UDP socket": "raw UDP socket", "raw UDP, read per 1 ms tick": "raw UDP, read per 1 ms tick"}


def main() -> int:
    rounds = []
    rng = random.Random(12)
    for _ in range(max(1, ROUNDS)):
        order = list(VARIANTS)
        rng.shuffle(order)  # load drifts on the shared machine must not always favour one variant
        res = {}
        for name, fn, per_tick in order:
            try:
                res[name] = fn(per_tick)
            except Exception as e:  # noqa: BLE001 -- one variant failing must not hide the others
                res[name] = {"error": repr(e)}
        rounds.append(res)

    def med(name, key):
        v = [r[name][key] for r in rounds if key in r[name]]
        return float(np.median(v)) if v else float("nan")

    def rat(name, key):
        v = [r[name][key] / r[BASE[name]][key] for r in rounds if key in r[name] and r[BASE[name]].get(key, 0) > 0]
        return float(np.median(v)) if v else float("nan")

    for name, _, _ in VARIANTS:
        if all("error" in r[name] for r in rounds):
            print(f"  {name:<30} FAILED: {rounds[0][name]['error']}")
            continue
        n = min(r[name].get("n", 0) for r in rounds)
        print(f"  {name:<30} n>={n:5d} median {med(name, 'median'):7.1f} us "
              f"{ratio(med(name, 'median'), med(BASE[name], 'median'), 2)} {BASE[name]}   p99 "
              f"{med(name, 'p99'):7.1f} us {ratio(med(name, 'p99'), med(BASE[name], 'p99'), 2)}  "
              f"(per-round ratio median {rat(name, 'median'):.2f}x, p99 {rat(name, 'p99'):.2f}x)")
    z, b = med("ZenohDevice (tcp/)", "median"), med("raw UDP socket", "median")
    print(f"bench_device: {len(rounds)} rounds, load average {os.getloadavg()[0]:.1f}; device state -> "
          f"ZenohDevice.read median {z:.1f} us ({ratio(z, b, 2)} raw UDP {b:.1f} us), added to the sensing path: "
          f"target <= 1000 us median {'met' if z <= 1000 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
