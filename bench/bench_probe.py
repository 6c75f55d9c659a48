"""Probers and injector on a real netns link.

1. Highest sustained probe rate per prober with < 0.1 % self-inflicted loss (no injected loss),
   and the same for the UDP prober through an NFQUEUE injector (5 ms each way on host a).
   Ratios: the UDP prober's rate over the ICMP prober's, the injected run's over the UDP prober's
   without injector (same run); and each rate over the 1 kHz the brief asks for (a target, not a baseline).
2. Injector accuracy: RTT through a requested 20 ms egress delay minus the link's own RTT,
   error p50/p99 vs requested. Ratio: the p50 error over the link's own RTT spread without the injector
   (p50 |RTT - median RTT|, same run), and the 1 ms test budget / the p50 error (a target).
3. TCP bulk throughput (8 MB) through egress+ingress injectors, 5 ms each: re-sending held packets
   (default) vs accepting them late. Ratio: re-send / accept-late.

Needs root (network namespaces, NFQUEUE); prints a skip line otherwise.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench import ratio

RATES = (1000, 2000, 4000, 8000, 16000, 32000)
SECONDS = 1.0
LOSS_OK = 0.001


def _sustained(make_prober, label: str, base: tuple[str, float] | None = None) -> float:
    """The highest sustained rate (Hz, 0 if none) and one line; ``base``: (name, rate) it is compared to."""
    best = None
    for rate in RATES:
        p = make_prober()
        count = int(rate * SECONDS)
        t0 = time.monotonic_ns()
        samples = p.run(count, rate)
        sends = [s.sent_ns for s in samples]
        p.close()
        achieved = (count - 1) / ((max(sends) - min(sends)) / 1e9)
        loss = sum(s.lost for s in samples) / count
        ok = loss < LOSS_OK and achieved >= 0.95 * rate
        print(f"   {label} @ {rate:>5} Hz: achieved {achieved:7.0f} Hz, loss {100 * loss:.2f} %, "
              f"{(time.monotonic_ns() - t0) / 1e9:.1f} s {'ok' if ok else 'not sustained'}", flush=True)
        if not ok:
            break
        best = (rate, achieved, loss)
    vs = f", vs {base[0]} {ratio(best[0] if best else 0, base[1])}" if base is not None else ""
    if best is None:
        print(f"{label}: highest sustained rate below {RATES[0]} Hz (target 1 kHz missed){vs}")
        return 0.0
    rate, achieved, loss = best
    print(f"{label}: highest sustained rate {rate} Hz (achieved {achieved:.0f} Hz, "
          f"loss {100 * loss:.2f} %){vs}; vs the 1 kHz target {rate / 1000:.1f}x")
    return float(rate)


def main() -> int:
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("iptables") is None:
        print("bench_probe: skipped (needs root, iproute2 and iptables): nothing measured, no ratio")
        return 0
    from probe.icmp import IcmpProber
    from probe.netem import Injector, NetemSpec
    from probe.netns import NetnsLab
    from probe.udpecho import UdpEchoProber

    teleop = str(Path(sys.executable).parent / "teleop")
    with NetnsLab() as lab:
        # the rate limit far above any rate probed (the CLI refuses 0, although its help calls 0 unlimited)
        srv = lab.b.popen([teleop, "echo-server", "--bind", f"{lab.b.addr}:8447", "--rate-limit", "10000000"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            first = srv.stderr.readline()  # "echo-server listening on ..."
            if "listening" not in first:
                print(f"bench_probe: the echo server did not start: {first.strip()}")
                return 1

            def icmp():
                with lab.a.entered():
                    return IcmpProber(lab.b.addr, timeout_s=0.5)

            def udp():
                with lab.a.entered():
                    return UdpEchoProber(lab.b.addr, 8447, timeout_s=0.5)

            r_icmp = _sustained(icmp, "icmp prober")
            r_udp = _sustained(udp, "udp prober", ("icmp prober", r_icmp))
            with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5)), \
                    Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5), "ingress"):
                _sustained(udp, "udp prober through nfqueue injector (2 x 5 ms)", ("udp prober alone", r_udp))

            p = udp()
            own = [s.rtt_ms for s in p.run(400, 200) if not s.lost]
            if not own:
                print("bench_probe: no echo answered at 200 Hz: injector accuracy not measured")
                return 1
            base = statistics.median(own)
            spread = float(np.median(np.abs(np.array(own) - base)))
            want = 20.0
            with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=want)) as inj:
                samples = p.run(600, 200)
                late = inj.stats().get("lateness_us", {})
            p.close()
            err = np.abs(np.array([s.rtt_ms for s in samples if not s.lost]) - base - want)
            p50, p99 = float(np.percentile(err, 50)), float(np.percentile(err, 99))
            print(f"   link RTT without injector {base:.3f} ms; worker release lateness p50 "
                  f"{late.get('p50', float('nan')):.0f} us p99 {late.get('p99', float('nan')):.0f} us")
            print(f"injector delay error vs requested {want:g} ms: p50 {p50:.3f} ms, p99 {p99:.3f} ms; vs the "
                  f"link's own RTT spread {spread:.3f} ms: {ratio(p50, spread)}; 1 ms budget / p50: "
                  f"{ratio(1.0, p50)}")
            mb = {}
            for reinject in (True, False):
                with Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5), reinject=reinject), \
                        Injector(lab.a.ns, lab.a.dev, NetemSpec(delay_ms=5), "ingress"):
                    mb[reinject] = _tcp_mb_s(lab, 8 << 20)
            print(f"tcp bulk through 2 x 5 ms injectors: {mb[True]:.1f} MB/s re-sending vs "
                  f"{mb[False]:.1f} MB/s accepting late: {ratio(mb[True], mb[False])}")
        finally:
            srv.terminate()
            srv.wait(5)
    return 0


def _tcp_mb_s(lab, size: int) -> float:
    import socket
    import threading

    with lab.b.entered():
        ls = socket.socket()
        ls.bind((lab.b.addr, 0))
        ls.listen()

    def sink():
        c, _ = ls.accept()
        while c.recv(1 << 16):
            pass
        c.sendall(b"k")
        c.close()

    t = threading.Thread(target=sink, daemon=True)
    t.start()
    with lab.a.entered():
        c = socket.create_connection(ls.getsockname(), timeout=60)
    t0 = time.monotonic()
    c.sendall(b"x" * size)
    c.shutdown(socket.SHUT_WR)
    c.recv(1)
    dt = time.monotonic() - t0
    c.close()
    t.join(5)
    ls.close()
    return size / dt / 1e6


if __name__ == "__main__":
    sys.exit(main())
