"""`teleop probe`: summary maths, trace output, errors, end to end."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.commands.probe import summarise_rtts, write_canonical
from common.wire.trace import load_trace
from probe.prober import Sample
from probe.udpecho import EchoServer

TELEOP = str(Path(sys.executable).parent / "teleop")


def test_summary_values():
    ss = [Sample(i, i * 10**7, float(v)) for i, v in enumerate([1, 2, 3, 4, math.nan])]
    s = summarise_rtts(ss)
    assert (s["min"], s["median"], s["max"]) == (1.0, 2.5, 4.0)
    assert s["p95"] == pytest.approx(3.85) and s["loss"] == 0.2 and s["received"] == 4
    assert summarise_rtts([Sample(0, 0, math.nan)])["median"] is None


def test_trace_csv_roundtrip(tmp_path):
    t0 = 5 * 10**9
    ss = [Sample(0, t0, 10.5), Sample(1, t0 + 10**8, math.nan), Sample(2, t0 + 2 * 10**8, 11.0)]
    f = tmp_path / "t.csv"
    write_canonical(f, ss)
    tr = load_trace(f)
    assert list(tr.t_s) == [0.0, 0.1, 0.2]
    assert tr.rtt_ms[0] == 10.5 and math.isnan(tr.rtt_ms[1]) and tr.rtt_ms[2] == 11.0


@pytest.mark.parametrize("argv, msg", [
    (["probe", "127.0.0.1", "--icmp", "--rate", "5000"], "--rate"),
    (["probe", "127.0.0.1", "--udp", "--count", "0"], "--count"),
    (["probe", "127.0.0.1", "--udp", "--key-file", "/nonexistent/key"], "cannot read key file"),
])
def test_user_errors_exit_2(argv, msg, capsys):
    assert main(argv) == 2
    assert msg in capsys.readouterr().err


def test_probe_udp_json_and_trace_against_keyed_server(tmp_path):
    key = tmp_path / "key"
    secret = bytes(range(32))
    key.write_text(secret.hex() + "\n")
    key.chmod(0o600)
    stop = threading.Event()
    srv = EchoServer(("127.0.0.1", 0), key=secret)
    t = srv.start_thread(stop)
    out = tmp_path / "trace.csv"
    try:
        r = subprocess.run([TELEOP, "probe", "127.0.0.1", "--udp", "--port", str(srv.address[1]),
                            "--count", "40", "--rate", "200", "--key-file", str(key), "--out", str(out),
                            "--json"],
                           capture_output=True, text=True, timeout=60)
    finally:
        stop.set()
        t.join(2)
        srv.close()
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert {"min", "median", "p95", "max", "loss"} <= set(s)
    assert s["loss"] == 0.0 and s["sent"] == 40 and 0 < s["min"] <= s["median"] <= s["p95"] <= s["max"]
    tr = load_trace(out)
    assert len(tr) == 40 and not np.isnan(tr.rtt_ms).any()
    assert srv.stats.answered == 40


@pytest.mark.root
def test_probe_icmp_cli_in_namespace(require, tmp_path):
    require("ip")
    from probe.netns import NetnsLab

    out = tmp_path / "icmp.csv"
    with NetnsLab() as lab:
        r = lab.a.run([TELEOP, "probe", lab.b.addr, "--icmp", "--count", "20", "--rate", "100", "--json",
                       "--out", str(out)], timeout=60)
    s = json.loads(r.stdout)
    assert s["received"] == 20 and s["method"] == "icmp" and s["median"] < 5
    assert len(load_trace(out)) == 20
