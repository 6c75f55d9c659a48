"""``teleop slave``: its flags reach the slave's config (``--print-config``); bad configs and key files are
refused at start (issue 5): exit 2, one message that names the problem, and nothing started -- no log file
is created; and a short real run alone (no master: it stays safe, its echo responder answers)."""

from __future__ import annotations

import json

import pytest

from common.io.mcaplog import read_log

SLAVE_CONFIGS = [
    ("[control]\nkp = 5\n", "control.kp: unknown key"),
    ("[control]\nb = nan\n", "control: b must be > 0"),
    ("[control.wall]\nstiffness = nan\n", "wall stiffness/damping must be >= 0"),
    ("[echo]\nrate_limit = inf\n", "echo.rate_limit: inf is not a finite number"),
    ("[control]\ntimeout_ms = 0.5\n", "control.timeout_ms: 0.5 is below the minimum"),
]


@pytest.mark.parametrize("text,match", SLAVE_CONFIGS)
def test_bad_slave_config_refused(refused_file, text, match):
    refused_file(["slave", "--config", "{file}", "--insecure", "--echo-bind", ""], text, match, "s.toml")


@pytest.mark.parametrize("content,match", [
    ("not hex at all\n", "must hold the key as hex"),
    ("abcd\n", "key too short"),
    (None, "cannot read key file"),
])
def test_bad_key_file_refused(refused_file, tmp_path, content, match):
    if content is None:  # no such file
        refused_file(["slave", "--key-file", str(tmp_path / "key.hex"), "--echo-bind", ""], "", match)
    else:
        refused_file(["slave", "--key-file", "{file}", "--echo-bind", ""], content, match, "key.hex")


def test_help_names_the_slaves_own_flags(teleop):
    rc, out, _ = teleop("slave", "--help")
    assert rc == 0 and "--echo-bind" in out and "--task" in out and "--listen" in out


def test_flags_reach_the_config(teleop):
    rc, out, _ = teleop("slave", "--insecure", "--task", "free", "--echo-bind", "", "--session", "lab9",
                        "--print-config")
    cfg = json.loads(out)
    assert rc == 0 and cfg["echo"]["bind"] == "" and cfg["session"] == cfg["transport"]["session"] == "lab9"
    assert cfg["control"]["wall"]["stiffness"] == 0.0  # free space: the free task's wall is out of reach


def test_a_slave_alone_runs_logs_stays_safe_and_echoes(tmp_path, teleop, free_port):
    log = tmp_path / "s.mcap"
    rc, _, err = teleop("slave", "--insecure", "--duration", "0.4", "--log", log, "--json",
                        "--listen", f"udp/127.0.0.1:{free_port()}", "--echo-bind", "127.0.0.1:0")
    assert rc == 0, err
    summary = json.loads(err.strip().splitlines()[-1])
    assert summary["role"] == "slave" and summary["echo"]["answered"] == 0 and summary["echo"]["dropped"] == {}
    st = read_log(log).channels["/slave/state"]
    assert len(st) > 200 and st["safe"].all() and not st["has_peer"].any() and not st["x"].any()
