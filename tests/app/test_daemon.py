"""The daemons for real: configs, refusal of bad input at start, and a loopback run of the pair."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.pair import run_pair
from common.io.config import load_config
from common.io.mcaplog import read_log
from master.daemon import MasterConfig
from slave.daemon import SlaveConfig

ROOT = Path(__file__).resolve().parents[2]


def test_deploy_examples_load():
    m = load_config(MasterConfig, ROOT / "deploy/master.toml")
    s = load_config(SlaveConfig, ROOT / "deploy/slave.toml")
    assert m.session == s.session == "lab1" and m.control.b == s.control.b
    from slave.daemon import echo_bind

    # the echo answers on the address the slave listens on, the one the master probes
    assert m.probe.kind == "udp" and echo_bind(s) == f"{m.probe.target}:7450" == "10.0.0.2:7450"


@pytest.mark.parametrize("text,match", [
    ("[control]\nrat_hz = 5\n", "control.rat_hz: unknown key"),
    ("[probe]\nkind = \"carrier-pigeon\"\n", "probe.kind"),
    ("[control]\nb = \"ten\"\n", "control.b"),
])
def test_bad_master_config_is_refused_naming_the_key(refused_file, text, match):
    # even --print-config: load_daemon_config refuses before anything is printed
    refused_file(["master", "--config", "{file}", "--insecure", "--sigma-fixed", "0", "--print-config"], text,
                 match, "m.toml", daemon=False)


def test_bad_table_is_refused_at_start(tmp_path, capsys):
    t = tmp_path / "t.json"
    t.write_text(json.dumps({"schema_version": 1, "delays_s": [0.1], "sigmas": [0.0]}))
    log = str(tmp_path / "m.mcap")
    assert main(["master", "--insecure", "--table", str(t), "--duration", "0.1", "--log", log]) == 2
    err = capsys.readouterr().err
    assert "gain table refused" in err and "schema_version is 1" in err


def test_missing_key_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("TELEOP_KEY", raising=False)
    assert main(["slave", "--duration", "0.1", "--log", str(tmp_path / "s.mcap")]) == 2
    assert "no packet key" in capsys.readouterr().err


@pytest.mark.slow
def test_loopback_pair_runs_and_logs(tmp_path):
    table = ROOT / "master/table_default.json"
    res = run_pair(tmp_path / "run", table, 4.0, delay_ms=30, step_to_ms=None, mode="local")
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    m, s = read_log(res.master_log), read_log(res.slave_log)
    ms, ss = m.channels["/master/state"], s.channels["/slave/state"]
    assert len(ms) > 3500 and len(ss) > 3500
    live = ms["has_peer"].astype(bool)
    assert live.mean() > 0.6
    # the in-band RTT reaches the predictor: forecast one-way ~ the emulated 30 ms (+ loopback)
    fc = m.channels["/master/delay"]["forecast_oneway_ms"]
    assert 20 < np.nanmedian(fc[-20:]) < 45
    assert [e["kind"] for e in m.events][0] == "start" and m.events[-1]["kind"] == "stop"
    assert os.path.getsize(res.master_log) > 10_000
