"""Bad configs, bad tables and bad keys are refused at start (issue 5): exit 2, one message that names
the problem, and nothing started -- no log file is created. Runs the real CLI entry (``main``) for both
daemons, and the installed ``teleop`` script once as a user would."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main
from master.table import SCHEMA_VERSION, GainTable

ROOT = Path(__file__).resolve().parents[3]


def _table(**over) -> dict:
    obj = GainTable.from_path([0.01, 0.05, 0.1], [(10.0, 0.0), (8.0, 1.0), (8.0, 1.0)]).to_json()
    obj.update(over)
    return obj


def _metric(name, value):
    o = _table()
    o["metrics"][name][0][0][0][0] = value
    return o


def _refused(capsys, argv: list[str], log: Path, match: str) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert match in err, err
    assert "Traceback" not in err
    assert not log.exists(), "a refused daemon must not start logging"
    return err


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
def test_bad_master_config_refused(tmp_path, capsys, text, match):
    f = tmp_path / "m.toml"
    f.write_text(text)
    log = tmp_path / "m.mcap"
    _refused(capsys, ["master", "--config", str(f), "--insecure", "--sigma-fixed", "0", "--duration", "0.2",
                      "--log", str(log)], log, match)


SLAVE_CONFIGS = [
    ("[control]\nkp = 5\n", "control.kp: unknown key"),
    ("[control]\nb = nan\n", "control: b must be > 0"),
    ("[control.wall]\nstiffness = nan\n", "wall stiffness/damping must be >= 0"),
    ("[echo]\nrate_limit = inf\n", "echo.rate_limit: inf is not a finite number"),
    ("[control]\ntimeout_ms = 0.5\n", "control.timeout_ms: 0.5 is below the minimum"),
]


@pytest.mark.parametrize("text,match", SLAVE_CONFIGS)
def test_bad_slave_config_refused(tmp_path, capsys, text, match):
    f = tmp_path / "s.toml"
    f.write_text(text)
    log = tmp_path / "s.mcap"
    _refused(capsys, ["slave", "--config", str(f), "--insecure", "--echo-bind", "", "--duration", "0.2",
                      "--log", str(log)], log, match)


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
def test_bad_table_refused(tmp_path, capsys, text, match):
    t = tmp_path / "t.json"
    t.write_text(text)
    log = tmp_path / "m.mcap"
    err = _refused(capsys, ["master", "--insecure", "--table", str(t), "--duration", "0.2", "--log", str(log)],
                   log, match)
    assert "gain table refused" in err and str(t) in err


def test_bad_policy_mode_refused(tmp_path, capsys):
    f = tmp_path / "m.toml"
    f.write_text('[policy]\nmode = "psychic"\n')
    log = tmp_path / "m.mcap"
    _refused(capsys, ["master", "--config", str(f), "--insecure", "--table", "default", "--duration", "0.2",
                      "--log", str(log)], log, "policy mode must be one of")
    _refused(capsys, ["master", "--insecure", "--gains-fixed", "14", "--duration", "0.2", "--log", str(log)], log,
             "--gains-fixed: expected B,SIGMA")


def test_missing_table_file_refused(tmp_path, capsys):
    log = tmp_path / "m.mcap"
    _refused(capsys, ["master", "--insecure", "--table", str(tmp_path / "nope.json"), "--duration", "0.2",
                      "--log", str(log)], log, "cannot read")


@pytest.mark.parametrize("content,match", [
    ("not hex at all\n", "must hold the key as hex"),
    ("abcd\n", "key too short"),
    (None, "cannot read key file"),
])
def test_bad_key_file_refused(tmp_path, capsys, content, match):
    k = tmp_path / "key.hex"
    if content is not None:
        k.write_text(content)
    log = tmp_path / "s.mcap"
    _refused(capsys, ["slave", "--key-file", str(k), "--echo-bind", "", "--duration", "0.2", "--log", str(log)],
             log, match)


def test_installed_teleop_exits_2_with_one_clean_line(tmp_path):
    exe = shutil.which("teleop", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the teleop console script is not installed in this venv")
    f = tmp_path / "m.toml"
    f.write_text("[control]\nb = nan\n")
    r = subprocess.run([exe, "master", "--config", str(f), "--insecure", "--sigma-fixed", "0"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "control: b must be > 0" in r.stderr, r.stderr


def test_python_dash_m_common_cli_refuses_cleanly(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text("[control]\nb = nan\n")
    r = subprocess.run([sys.executable, "-m", "app.cli", "master", "--config", str(f), "--insecure",
                        "--sigma-fixed", "0"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
