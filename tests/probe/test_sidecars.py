"""The master's prober as a helper process (probe.sidecars): it streams one line per result without
blocking its reader, ignores SIGTERM (the parent decides), stops with its counters when its stdin
closes, and signs with a key handed through its environment."""

from __future__ import annotations

import os
import signal
import time

from common.io.sidecar import KEY_ENV, Sidecar
from probe.udpecho import EchoProcess


def _lines(sc: Sidecar, n: int, timeout: float = 5.0) -> list[dict]:
    out: list[dict] = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        time.sleep(0.05)
        out += sc.lines()
    return out


def test_prober_streams_results_and_stops_with_its_counters():
    echo = EchoProcess(("127.0.0.1", 0), None, None)
    pr = Sidecar("probe.sidecars", {"role": "prober", "kind": "udp", "target": "127.0.0.1",
                                    "port": echo.address[1], "rate_hz": 100.0, "timeout_s": 1.0, "key_file": None})
    t0 = time.perf_counter()
    first = pr.lines()  # returns at once with whatever is there
    assert time.perf_counter() - t0 < 0.05
    lines = first + _lines(pr, 10)
    os.kill(pr.pid, signal.SIGTERM)  # ignored: only closing its stdin stops it
    time.sleep(0.2)
    assert pr.alive()
    final = pr.close()
    echo.close()
    assert len(lines) >= 10 and all(set(d) == {"t", "seq", "rtt_ms"} for d in lines)
    assert final["sent"] >= final["answered"] >= 10 and not pr.alive()


def test_a_key_from_the_environment_signs_the_probes():
    key = bytes(range(40, 72))
    echo = EchoProcess(("127.0.0.1", 0), key, None)
    args = {"role": "prober", "kind": "udp", "target": "127.0.0.1", "port": echo.address[1], "rate_hz": 50.0,
            "timeout_s": 0.5, "key_file": None, "key_env": KEY_ENV}
    good = Sidecar("probe.sidecars", args, env={KEY_ENV: key.hex()})
    bad = Sidecar("probe.sidecars", args, env={KEY_ENV: bytes(range(100, 132)).hex()})
    got_good, got_bad = _lines(good, 8), _lines(bad, 8)
    good.close()
    bad.close()
    echo.close()
    assert sum(d["rtt_ms"] == d["rtt_ms"] for d in got_good) >= 5
    assert got_bad and not any(d["rtt_ms"] == d["rtt_ms"] for d in got_bad)  # the wrong key: all lost
