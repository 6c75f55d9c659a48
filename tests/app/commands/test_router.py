"""``teleop router`` (app.commands.router): its flags reach the Zenoh config it prints, a bad config is one
line and exit 2, and a real router session opens and stops at --duration. (The router's config model and
ACL are tested in tests/app/test_router.py, the three-namespace runs in tests/integration.)"""

from __future__ import annotations

import json
import socket

from app.cli import main


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_print_zenoh_config_carries_the_listen_endpoint(capsys):
    assert main(["router", "--listen", "tcp/127.0.0.1:17447", "--print-zenoh-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["mode"] == "router" and "tcp/127.0.0.1:17447" in json.dumps(cfg["listen"])


def test_a_missing_config_is_one_line(tmp_path, capsys):
    assert main(["router", "--config", str(tmp_path / "nope.toml")]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("teleop router: error:")


def test_a_router_runs_for_its_duration(capsys):
    assert main(["router", "--listen", f"tcp/127.0.0.1:{_port()}", "--duration", "0.5", "--json"]) == 0
    events = [json.loads(ln)["event"] for ln in capsys.readouterr().err.splitlines() if ln.startswith("{")]
    assert events and events[-1] in ("stop", "stopped")
