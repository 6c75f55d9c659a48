"""Helper processes (common.io.sidecar): the ready line or a one-line refusal and an orphan that exits;
the prober child itself (its stream, SIGTERM ignored, counters) in tests/probe/test_sidecars.py."""

from __future__ import annotations

import time

import pytest

from common.io.sidecar import Sidecar, SidecarError

PROBER = {"role": "prober", "kind": "udp", "target": "127.0.0.1", "port": 9, "rate_hz": 10.0, "timeout_s": 0.5,
          "key_file": None}


def test_a_refusal_is_one_line_before_anything_runs():
    with pytest.raises(SidecarError, match=r"^probe: "):
        Sidecar("probe.sidecars", {**PROBER, "target": "no such host.invalid"})


def test_a_bad_key_file_is_refused_by_the_child(tmp_path):
    k = tmp_path / "k"
    k.write_text("not hex\n")
    k.chmod(0o600)
    with pytest.raises(SidecarError, match="hex"):
        Sidecar("probe.sidecars", {**PROBER, "key_file": str(k)})


def test_an_orphaned_sidecar_exits(tmp_path):
    """Its parent SIGKILLed: the helper notices (getppid) and exits instead of lingering."""
    import subprocess
    import sys

    code = ("import os, signal; from common.io.sidecar import Sidecar; "
            f"s = Sidecar('probe.sidecars', {PROBER!r}); "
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
