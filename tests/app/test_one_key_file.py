"""One key file, one key: the echo responder (``teleop echo-server`` and the slave's embedded one) and
the probers (``teleop probe`` and the master's) all read a key file with ``common.wire.packet.load_key``.
Before, the CLI took the file's raw bytes while the daemons hex-decoded it, so the same file gave them
different keys and every authenticated probe was dropped."""

from __future__ import annotations

import json
import subprocess
import sys
import time

from app.commands.probe import read_key
from common.wire.packet import load_key
from master.daemon import ProbeConfig, ProbeProcess
from slave.daemon import EchoConfig, SlaveConfig, SlaveSide

TELEOP = [sys.executable, "-c", "import sys; sys.argv[0] = 'teleop'; from app.cli import console; console()"]


def _key_file(tmp_path):
    k = tmp_path / "echo.key"
    k.write_text(bytes(range(7, 39)).hex() + "\n")
    k.chmod(0o600)
    return k


def test_cli_and_daemons_read_the_same_key(tmp_path):
    k = _key_file(tmp_path)
    assert read_key(k) == load_key(k) == bytes(range(7, 39))


def test_cli_prober_is_answered_by_the_slaves_echo_responder(tmp_path):
    k = _key_file(tmp_path)
    side = SlaveSide(SlaveConfig(echo=EchoConfig(bind="127.0.0.1:0", key_file=k)))
    try:
        port = side.address[1]
        r = subprocess.run([*TELEOP, "probe", "127.0.0.1", "--udp", "--port", str(port), "--count", "20",
                            "--rate", "100", "--key-file", str(k), "--json"], capture_output=True, text=True,
                           timeout=60)
    finally:
        side.close()
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["received"] >= 18


def test_masters_prober_is_answered_by_the_cli_echo_server(tmp_path):
    k = _key_file(tmp_path)
    srv = subprocess.Popen([*TELEOP, "echo-server", "--bind", "127.0.0.1:0", "--key-file", str(k),
                            "--duration", "20s"], stderr=subprocess.PIPE, text=True)
    try:
        line = srv.stderr.readline()  # "echo-server listening on HOST:PORT"
        port = int(line.rsplit(":", 1)[1])
        pt = ProbeProcess(ProbeConfig(kind="udp", target="127.0.0.1", port=port, rate_hz=100.0, key_file=k))
        pt.start()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and sum(1 for s in pt.samples if s[2] == s[2]) < 10:
            time.sleep(0.05)
            pt.poll()
        pt.close()
        answered = [s for s in pt.samples if s[2] == s[2]]  # NaN: lost
    finally:
        srv.terminate()
        srv.wait(timeout=10)
    assert len(answered) >= 10, f"{len(answered)} of {len(pt.samples)} probes answered: {line!r}"
