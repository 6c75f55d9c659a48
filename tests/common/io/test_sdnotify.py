"""systemd readiness (sd_notify) and the daemons' status lines: human-readable, or JSON with --json."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from common.io.sdnotify import notify

TELEOP = str(Path(sys.executable).parent / "teleop")


def test_notify_sends_to_the_socket_and_is_a_no_op_without_one(tmp_path):
    path = str(tmp_path / "n.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind(path)
        assert notify("READY=1\nSTATUS=x", {"NOTIFY_SOCKET": path})
        assert s.recv(100) == b"READY=1\nSTATUS=x"
    assert notify("READY=1", {}) is False
    assert notify("READY=1", {"NOTIFY_SOCKET": str(tmp_path / "gone.sock")}) is False  # never raises


@pytest.mark.slow
def test_a_daemon_reports_ready_status_and_stopping_and_human_lines(tmp_path):
    path = str(tmp_path / "n.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind(path)
        s.settimeout(20)
        r = subprocess.run([TELEOP, "slave", "--insecure", "--listen", "udp/127.0.0.1:0", "--echo-bind", "",
                            "--duration", "1s", "--log", str(tmp_path / "s.mcap")], capture_output=True, text=True,
                           timeout=60, env={**os.environ, "NOTIFY_SOCKET": path, "JOURNAL_STREAM": "8:1"})
        msgs = []
        s.settimeout(0.5)
        try:
            while True:
                msgs.append(s.recv(1000).decode())
        except TimeoutError:
            pass
    assert r.returncode == 0, r.stderr
    assert msgs[0].startswith("READY=1\nSTATUS=slave: waiting for the peer") and msgs[-1] == "STOPPING=1"
    lines = r.stderr.strip().splitlines()
    # journald lines carry a syslog priority prefix; no JSON without --json
    assert lines[0].startswith("<6>slave: running at 1000 Hz") and lines[-1].startswith("<6>slave: stopped")
    assert not any(ln.lstrip("<0123456789>").startswith("{") for ln in lines)


@pytest.mark.slow
def test_json_status_lines(tmp_path):
    r = subprocess.run([TELEOP, "slave", "--json", "--insecure", "--listen", "udp/127.0.0.1:0", "--echo-bind", "",
                        "--duration", "1s", "--log", str(tmp_path / "s.mcap")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    objs = [json.loads(ln) for ln in r.stderr.strip().splitlines()]
    assert objs[0]["event"] == "start" and objs[-1]["role"] == "slave" and "loop" in objs[-1]
