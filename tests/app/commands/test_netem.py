"""``teleop netem``: help, refusals before anything is installed, and (root) a real run on a netns link
that delays pings by what was asked and leaves nothing behind, then ``teleop netem clear``."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

TELEOP = str(Path(sys.executable).parent / "teleop")


def test_help_names_every_impairment(teleop):
    rc, out, _ = teleop("netem", "--help")
    assert rc == 0
    for flag in ("--netns", "--dev", "--direction", "--delay", "--jitter", "--loss", "--duplicate", "--trace",
                 "--backend", "clear"):
        assert flag in out, flag


def test_refusals_install_nothing(refused, tmp_path):
    refused(["netem", "--dev", "nosuchdev0", "--delay", "5ms"], "no device 'nosuchdev0' in this network namespace")
    refused(["netem", "--dev", "lo", "--delay", "fast"], "not a duration")
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,rtt_ms\n0,abc\n")
    refused(["netem", "--dev", "lo", "--trace", str(bad)], "bad.csv:2")  # read before any rule goes in


@pytest.mark.root
def test_cli_netem_runs_and_clears(lab, mangle_rules):
    cmd = [TELEOP, "netem", "--netns", lab.a.ns, "--dev", lab.a.dev,
           "--delay", "30ms", "--duration", "2", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(100):  # wait until the rule is in
            if "NFQUEUE" in mangle_rules(lab.a):
                break
            time.sleep(0.05)
        out = lab.a.run(["ping", "-q", "-n", "-c", "5", "-i", "0.05", lab.b.addr]).stdout
        avg = float(re.search(r"= [0-9.]+/([0-9.]+)/", out).group(1))
        stdout, stderr = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert abs(avg - 30) < 1.5
    final = json.loads(stdout)
    assert final["seen"] >= 5 and final["backend"] == "nfqueue"
    assert "WTQ" not in mangle_rules(lab.a)
    r = subprocess.run([TELEOP, "netem", "clear", "--netns", lab.a.ns, "--dev",
                        lab.a.dev, "--json"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and json.loads(r.stdout) == {"removed": []}
    r = subprocess.run([TELEOP, "netem", "--dev", "x", "--delay", "fast"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "not a duration" in r.stderr

