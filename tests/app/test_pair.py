"""app.pair's helpers: whether netns mode is possible, the daemon command line, the key file and the
link-up reader; a refused netns request starts nothing. (A real loopback pair runs in
tests/app/test_daemon.py, the netns pair in tests/integration/.)"""

from __future__ import annotations

import io
import os
import shutil
import stat
import subprocess

import pytest

from app import pair
from common.wire.packet import load_key


def test_netns_possible_says_why_not(monkeypatch):
    if os.geteuid() == 0 and shutil.which("ip") and shutil.which("iptables"):
        assert pair.netns_possible() == (True, "")
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert pair.netns_possible() == (False, "not root")
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    monkeypatch.setattr(shutil, "which", lambda tool: None if tool == "iptables" else "/usr/sbin/" + tool)
    assert pair.netns_possible() == (False, "iptables missing")


def test_the_daemons_run_as_teleop():
    r = subprocess.run([*pair.teleop_cmd(), "nosuchcommand"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith("teleop: error: argument COMMAND: invalid choice")


def test_write_key_makes_a_private_key_the_daemons_accept(tmp_path):
    k = pair.write_key(tmp_path / "key.hex")
    assert stat.S_IMODE(k.stat().st_mode) == 0o600
    assert len(k.read_text().strip()) == 64 and len(load_key(k)) == 32
    assert load_key(pair.write_key(tmp_path / "other.hex")) != load_key(k)


def test_reader_keeps_every_line_and_the_first_link_up():
    lines = ['{"event": "start", "role": "master"}\n', '{"event": "link_up", "role": "master"}\n',
             "master: resumed\n", '{"event": "link_up", "role": "master"}\n']
    sink, up = [], {}
    pair._reader(io.StringIO("".join(lines)), "master", sink, up)
    assert sink == lines and list(up) == ["master"]
    first = up["master"]
    pair._reader(io.StringIO(lines[1]), "master", [], up)
    assert up["master"] == first  # a later link_up (a resumption) does not move the start of the run


def test_netns_refused_before_anything_starts(tmp_path, monkeypatch):
    monkeypatch.setattr(pair, "netns_possible", lambda: (False, "not root"))
    with pytest.raises(RuntimeError, match="netns mode needs root and iproute2/iptables: not root"):
        pair.run_pair(tmp_path / "run", tmp_path / "t.json", 1.0, mode="netns")
    assert list((tmp_path / "run").iterdir()) == []  # no key, no log
