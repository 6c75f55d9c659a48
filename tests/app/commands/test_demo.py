"""``teleop demo``: help, the choice between netns and local mode, refusals before any daemon starts, and
one short real run in local mode (both daemons on loopback, the delay emulated in-process)."""

from __future__ import annotations

import json

import pytest

from app import pair
from app.commands.demo import choose_mode, injector_possible
from common.errors import UserError


def test_help(teleop):
    rc, out, _ = teleop("demo", "--help")
    assert rc == 0 and all(f in out for f in ("--duration", "--mode", "--delay", "--step-to", "--table", "--task"))


def test_mode_choice(monkeypatch):
    assert choose_mode("local") == ("local", "asked for")
    monkeypatch.setattr(pair, "netns_possible", lambda: (False, "not root"))
    assert choose_mode("auto") == ("local", "not root")  # auto falls back, saying why
    with pytest.raises(UserError, match="--mode netns: not root"):
        choose_mode("netns")
    monkeypatch.setattr(pair, "netns_possible", lambda: (True, ""))
    ok, why = injector_possible()
    assert choose_mode("auto") == (("netns", "") if ok else ("local", why))


def test_refusals_start_no_daemon(refused, tmp_path, monkeypatch):
    bad = tmp_path / "t.json"
    bad.write_text('{"schema_version": 1}')
    refused(["demo", "--mode", "local", "--table", str(bad), "--out", str(tmp_path / "a")], "gain table refused")
    monkeypatch.setattr(pair, "netns_possible", lambda: (False, "not root"))
    refused(["demo", "--mode", "netns", "--out", str(tmp_path / "b")], "--mode netns: not root")
    assert not list(tmp_path.glob("*/*.mcap"))


@pytest.mark.slow
def test_a_short_local_demo_runs_and_writes_its_files(tmp_path, teleop):
    out = tmp_path / "demo"
    rc, stdout, err = teleop("demo", "--mode", "local", "--duration", "2s", "--out", out, "--json")
    assert rc == 0, err
    s = json.loads(stdout)
    assert s == json.loads((out / "summary.json").read_text())
    assert s["mode"] == "local" and s["task"] == "free" and s["injector"] == {}
    assert {p.name for p in out.iterdir()} >= {"master.mcap", "slave.mcap", "master.png", "slave.png"}
    # both daemons came up (the run's clock starts at their link_up) and exchanged packets
    assert s["master"]["net"]["rx_ok"] > 0 and s["slave"]["net"]["rx_ok"] > 0
    assert 4.0 <= s["b_range"][0] <= s["b_range"][1] == 10.0  # the free task's path: b from 10 towards 4
    assert (out / "master.png").stat().st_size > 10_000
