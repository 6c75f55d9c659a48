"""The prober and echo responder helper processes (probe.sidecars): the echo answers and stops with its
counters when its stdin closes (SIGTERM is ignored: the parent decides), the prober streams one line per
result without blocking its reader, and a key reaches the child through its environment."""

from __future__ import annotations

import os
import signal
import time

from common.io.sidecar import KEY_ENV, Sidecar


def test_echo_sidecar_starts_answers_and_stops_with_its_counters():
    from probe.udpecho import UdpEchoProber

    sc = Sidecar("probe.sidecars", {"role": "echo", "bind": "127.0.0.1:0", "rate_limit": 0})
    host, port = sc.ready["address"]
    p = UdpEchoProber(host, port, 1.0, None)
    got = []
    try:
        for _ in range(20):
            p.send()
            time.sleep(0.01)
            got += p.poll()
        deadline = time.monotonic() + 3
        while len(got) < 20 and time.monotonic() < deadline:
            time.sleep(0.02)
            got += p.poll()
    finally:
        p.close()
    os.kill(sc.pid, signal.SIGTERM)  # ignored: only closing its stdin stops it
    time.sleep(0.2)
    assert sc.alive()
    final = sc.close()
    assert sum(s.rtt_ms == s.rtt_ms for s in got) >= 18
    assert final["stats"]["answered"] >= 18 and not sc.alive()


def test_prober_sidecar_streams_results_without_blocking():
    echo = Sidecar("probe.sidecars", {"role": "echo", "bind": "127.0.0.1:0", "rate_limit": 0})
    port = echo.ready["address"][1]
    pr = Sidecar("probe.sidecars", {"role": "prober", "kind": "udp", "target": "127.0.0.1", "port": port,
                                    "rate_hz": 100.0, "timeout_s": 1.0, "key_file": None})
    lines = []
    t0 = time.perf_counter()
    lines += pr.lines()  # returns at once with whatever is there
    assert time.perf_counter() - t0 < 0.05
    deadline = time.monotonic() + 5
    while len(lines) < 10 and time.monotonic() < deadline:
        time.sleep(0.05)
        lines += pr.lines()
    final = pr.close()
    echo.close()
    assert len(lines) >= 10 and all(set(d) == {"t", "seq", "rtt_ms"} for d in lines)
    assert final["sent"] >= final["answered"] >= 10



def test_a_key_from_the_environment_authenticates_the_echo():
    from probe.udpecho import UdpEchoProber

    key = bytes(range(40, 72))
    sc = Sidecar("probe.sidecars", {"role": "echo", "bind": "127.0.0.1:0", "key_env": KEY_ENV},
                 env={KEY_ENV: key.hex()})
    host, port = sc.ready["address"]
    good, bad = UdpEchoProber(host, port, 0.5, key), UdpEchoProber(host, port, 0.5, bytes(32))
    got_good, got_bad = [], []
    try:
        for _ in range(10):
            good.send()
            bad.send()
            time.sleep(0.02)
            got_good += good.poll()
            got_bad += bad.poll()
        time.sleep(0.6)
        got_good += good.poll()
        got_bad += bad.poll()
    finally:
        good.close()
        bad.close()
    sc.close()
    assert sum(s.rtt_ms == s.rtt_ms for s in got_good) >= 8
    assert not any(s.rtt_ms == s.rtt_ms for s in got_bad)  # the wrong key gets no answer
