"""``teleop master``: its flags and config reach the master's config (``--print-config``); bad configs,
tables and policies are refused at start (issue 5): exit 2, one message that names the problem, and
nothing started -- no log file is created; and a short real run alone (no slave: it stays safe)."""

from __future__ import annotations

import json

import pytest

from common.io.mcaplog import read_log
from master import DEFAULT_TABLE
from master.table import SCHEMA_VERSION, GainTable


def _table(**over) -> dict:
    obj = GainTable.from_path([0.01, 0.05, 0.1], [(10.0, 0.0), (8.0, 1.0), (8.0, 1.0)]).to_json()
    obj.update(over)
    return obj


def _metric(name, value):
    o = _table()
    o["metrics"][name][0][0][0][0] = value
    return o


MASTER_CONFIGS = [
    ("[control]\nrat_hz = 5\n", "control.rat_hz: unknown key"),
    ("[control]\nb = nan\n", "control: b must be > 0"),
    ("[control]\nb = 0.0\n", "control: b must be > 0"),
    ("[control]\ntimeout_ms = nan\n", "control.timeout_ms: nan is not a finite number"),
    ("[control]\nrate_hz = inf\n", "control.rate_hz: inf is above the maximum"),
    ("[control]\nrate_hz = 0.0\n", "control.rate_hz: 0.0 is below the minimum"),
    ("[control.plant]\nm_master = -1.0\n", "plant.m_master must be > 0"),
    ("[control.operator]\nkind = \"punch\"\n", "operator.kind"),
    ("[policy]\nsigma_rate = nan\n", "policy sigma_rate must be finite and >= 0"),
    ("[policy]\nramp_s = -1.0\n", "policy ramp_s must be finite and >= 0"),
    ("[policy]\ntask = \"juggle\"\n", "policy task must be all or one of"),
    ("[scheduler]\nrate = 20\n", "scheduler: unknown key"),
    ("[probe]\nrate_hz = nan\n", "probe.rate_hz: nan is not a finite number"),
    ("[probe]\nrate_hz = 0.0\n", "probe.rate_hz: 0.0 is below the minimum"),
    ("[transport]\nlease_ms = 10\n", "transport.lease_ms: 10 is below the minimum"),
    ("[transport]\nlisten = [\"tls/127.0.0.1:7447\"]\n", "needs tls_cert and tls_key"),
    ("[transport]\ntls_cert = \"/nonexistent/c.pem\"\n", "tls_cert and tls_key go together"),
    ("session = \"a/b\"\n", "must be a non-empty key-expression chunk"),
    ("[control\nb = 1\n", "invalid TOML"),
    ("[run]\nmax_catch_up = -1\n", "run.max_catch_up: -1 is below the minimum"),
]


@pytest.mark.parametrize("text,match", MASTER_CONFIGS)
def test_bad_master_config_refused(refused_file, text, match):
    refused_file(["master", "--config", "{file}", "--insecure", "--sigma-fixed", "0"], text, match, "m.toml")


def _no_key(o):
    del o["sigma_path"]
    return o


BAD_TABLES = [
    (json.dumps(_no_key(_table())), "missing key 'sigma_path'"),
    (json.dumps(_table(schema_version=SCHEMA_VERSION + 1)), f"schema_version is {SCHEMA_VERSION + 1}"),
    (json.dumps(_table(schema_version=1)), "schema_version is 1, this build reads 2"),  # the old sigma table
    (json.dumps(_table(schema_version="1")), "schema_version is '1'"),
    # Python's json writes and reads the NaN literal: a table file can really hold it
    (json.dumps(_metric("F_rms", float("nan"))), "metrics.F_rms is empty or has NaN"),
    (json.dumps(_table(delays_s=[0.01, float("nan"), 0.1])), "delays_s is empty or has NaN"),
    (json.dumps(_table(sigma_path=[0.0, float("inf"), 1.0])), "sigma_path is empty or has NaN"),
    (json.dumps(_table(delays_s=[0.1, 0.05, 0.01])), "strictly increasing"),
    (json.dumps(_table(sigma_path=[0.0, 1.0])), "sigma_path has shape (2,), expected (3,)"),
    (json.dumps(_table(path=[[10.0, 0.0], [-8.0, 1.0], [8.0, 1.0]])), "path needs b > 0"),
    (json.dumps(_table(objective={"name": "force"})), "objective must be 'equal-weight-rms' version 1"),
    (json.dumps(_table(tasks=["wall", "dance"])), "tasks must be a non-empty list"),
    (json.dumps(_table())[:40], "not valid JSON"),
    ("", "not valid JSON"),
    ("[1, 2, 3]", "not a JSON object"),
]


@pytest.mark.parametrize("text,match", BAD_TABLES)
def test_bad_table_refused(refused_file, text, match):
    err, t = refused_file(["master", "--insecure", "--table", "{file}"], text, match, "t.json")
    assert "gain table refused" in err and str(t) in err


def test_bad_policy_mode_refused(refused_file):
    refused_file(["master", "--config", "{file}", "--insecure", "--table", "default"], '[policy]\nmode = "psychic"\n',
                 "policy mode must be one of", "m.toml")
    refused_file(["master", "--insecure", "--gains-fixed", "14"], "", "--gains-fixed: expected B,SIGMA")


def test_missing_table_file_refused(refused_file, tmp_path):
    refused_file(["master", "--insecure", "--table", str(tmp_path / "nope.json")], "", "cannot read")


def test_help_names_the_masters_own_flags(teleop):
    rc, out, _ = teleop("master", "--help")
    assert rc == 0
    for flag in ("--table", "--policy", "--gains-fixed", "--sigma-fixed", "--task", "--probe", "--predictor",
                 "--connect", "--key-file", "--print-config"):
        assert flag in out, flag


def test_flags_reach_the_config(teleop):
    rc, out, _ = teleop("master", "--insecure", "--table", "default", "--task", "free", "--probe", "udp",
                        "--probe-target", "10.0.0.2", "--timeout", "150ms", "--print-config")
    cfg = json.loads(out)
    assert rc == 0 and cfg["table"] == str(DEFAULT_TABLE)  # `default`: the table shipped in the package
    assert cfg["policy"]["task"] == "free" and cfg["control"]["operator"]["kind"] == "track"
    assert cfg["probe"] == {**cfg["probe"], "kind": "udp", "target": "10.0.0.2"}
    assert cfg["control"]["timeout_ms"] == 150.0 and cfg["link"]["insecure"] is True
    _, out, _ = teleop("master", "--insecure", "--gains-fixed", "14,1", "--print-config")
    assert json.loads(out)["policy"] | {"mode": "fixed", "b": 14.0, "sigma": 1.0} == json.loads(out)["policy"]


def test_a_master_alone_runs_logs_and_stays_safe(tmp_path, teleop, free_port):
    """No slave answers: every packet is sent SAFE, the simulated operator never starts (F_h = 0)."""
    log = tmp_path / "m.mcap"
    rc, _, err = teleop("master", "--insecure", "--gains-fixed", "10,0", "--probe", "none", "--duration", "0.4",
                        "--log", log, "--connect", f"udp/127.0.0.1:{free_port()}",
                        "--listen", f"udp/127.0.0.1:{free_port()}")
    assert rc == 0, err
    d = read_log(log)
    st = d.channels["/master/state"]
    assert len(st) > 200 and not st["has_peer"].any() and (st["flags"] & 1).all() and not st["f_h"].any()
    assert [e["kind"] for e in d.events] == ["start", "stop"]
