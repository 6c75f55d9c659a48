"""app.fleet's pure parts: the per-pair daemon config it writes is one the daemons accept, and the CPU
reading of a process. (A fleet of real pairs through a router runs in tests/integration/test_fleet_netns.py.)"""

from __future__ import annotations

import os

from app.fleet import _daemon_toml, _proc_cpu_s
from common.io.config import load_config
from slave.daemon import SlaveConfig


def test_the_daemon_toml_is_a_valid_client_config(tmp_path):
    p = _daemon_toml(tmp_path / "s.toml", "pair3", "slave", "tls/10.9.0.1:7447", "/c.pem", "/k.pem", "/ca.pem",
                     tmp_path / "pair3.key", tmp_path / "s.mcap", 100.0, 300.0)
    cfg = load_config(SlaveConfig, p, {})
    assert cfg.session == "pair3" and cfg.transport.mode == "client" and cfg.transport.mtls
    assert cfg.transport.connect == ("tls/10.9.0.1:7447",) and cfg.control.rate_hz == 100.0
    assert cfg.control.timeout_ms == 300.0 and cfg.link.key_file == tmp_path / "pair3.key"


def test_process_cpu_time_is_read_from_proc():
    t = _proc_cpu_s(os.getpid())
    assert t is not None and t > 0
    assert _proc_cpu_s(2 ** 22 + 12345) is None  # above pid_max: no such process
