"""Helper processes (common.io.sidecar): the ready line or a one-line refusal, non-blocking results, a
clean stop when the parent closes stdin, SIGTERM ignored (the parent decides), and an orphan exits."""

from __future__ import annotations

import os
import signal
import time

import pytest

from common.io.sidecar import Sidecar, SidecarError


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


def test_a_refusal_is_one_line_before_anything_runs():
    with pytest.raises(SidecarError, match=r"^echo: cannot bind UDP"):
        Sidecar("probe.sidecars", {"role": "echo", "bind": "203.0.113.1:7450"})  # not our address


def test_a_bad_key_file_is_refused_by_the_child(tmp_path):
    k = tmp_path / "k"
    k.write_text("not hex\n")
    k.chmod(0o600)
    with pytest.raises(SidecarError, match="hex"):
        Sidecar("probe.sidecars", {"role": "echo", "bind": "127.0.0.1:0", "key_file": str(k)})


def test_an_orphaned_sidecar_exits(tmp_path):
    """Its parent SIGKILLed: the helper notices (getppid) and exits instead of lingering."""
    import subprocess
    import sys

    code = ("import os, signal; from common.io.sidecar import Sidecar; "
            "s = Sidecar('probe.sidecars', {'role': 'echo', 'bind': '127.0.0.1:0'}); "
            "print(s.pid, flush=True); os.kill(os.getpid(), signal.SIGKILL)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    child = int(r.stdout.split()[0])

    def running() -> bool:
        try:
            return open(f"/proc/{child}/stat").read().split()[2] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and running():
        time.sleep(0.05)
    assert not running(), "the orphaned sidecar kept running"
