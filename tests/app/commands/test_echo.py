"""``teleop echo-server``: help, refusals, and a real run that answers a keyed prober and stops after its
duration with its counters."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

TELEOP = str(Path(sys.executable).parent / "teleop")


def test_help(teleop):
    rc, out, _ = teleop("echo-server", "--help")
    assert rc == 0 and all(f in out for f in ("--bind", "--key-file", "--rate-limit", "--duration", "--json"))


@pytest.mark.parametrize("argv, msg", [
    (["echo-server", "--bind", "127.0.0.1:notaport"], "bad port"),
    (["echo-server", "--rate-limit", "-1"], "--rate-limit"),
    (["echo-server", "--key-file", "/nonexistent/key"], "cannot read key file"),
])
def test_refusals(refused, argv, msg):
    refused(argv, msg)


def test_echo_server_cli_stops_after_duration_and_reports():
    r = subprocess.run([TELEOP, "echo-server", "--bind", "127.0.0.1:0", "--duration", "0.3", "--json"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"answered": 0, "dropped": {}}
    assert "listening on 127.0.0.1:" in r.stderr


def test_answers_a_keyed_prober_until_its_duration(tmp_path):
    key = tmp_path / "k.hex"
    key.write_text(bytes(range(32)).hex() + "\n")
    key.chmod(0o600)
    srv = subprocess.Popen([TELEOP, "echo-server", "--bind", "127.0.0.1:0", "--key-file", str(key), "--duration",
                            "30s", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = int(srv.stderr.readline().rsplit(":", 1)[1])  # "echo-server listening on HOST:PORT"
        from probe.udpecho import UdpEchoProber

        with UdpEchoProber("127.0.0.1", port, 1.0, bytes(range(32))) as pr:
            got = pr.run(20, 200)
        with UdpEchoProber("127.0.0.1", port, 0.2, bytes(32 * [1])) as wrong:  # another key: dropped
            lost = wrong.run(3, 100)
    finally:
        srv.terminate()
        out, _ = srv.communicate(timeout=20)
    assert srv.returncode == 0 and sum(not s.lost for s in got) == 20 and all(s.lost for s in lost)
    stats = json.loads(out)
    assert stats["answered"] == 20 and sum(stats["dropped"].values()) == 3
