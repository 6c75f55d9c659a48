"""``teleop synth``: help, refusals, and a real run whose CSV is the library's trace and whose summary
describes that file."""

from __future__ import annotations

import json

import numpy as np

from common.wire.trace import load_trace
from probe.synthetic import KINDS, synthetic_trace


def test_help_lists_every_kind(teleop):
    rc, out, _ = teleop("synth", "--help")
    assert rc == 0 and all(k in out for k in KINDS) and "--interval" in out and "--seed" in out


def test_refusals(refused, tmp_path):
    refused(["synth", "moon", "--out", str(tmp_path / "x.csv")], "invalid choice: 'moon'")
    refused(["synth", "steady", "--out", str(tmp_path / "nodir" / "x.csv")], "does not exist")
    refused(["synth", "steady"], "--out")  # required
    assert not list(tmp_path.iterdir())


def test_writes_the_seeded_trace_and_summarises_it(teleop, tmp_path):
    out = tmp_path / "cell.csv"
    rc, stdout, err = teleop("synth", "cellular", "--duration", "60s", "--interval", "0.5s", "--seed", "3",
                             "--out", out, "--json")
    assert rc == 0, err
    tr, want = load_trace(out), synthetic_trace("cellular", 60.0, 0.5, 3)
    assert len(tr) == 120 and np.allclose(tr.rtt_ms, want.rtt_ms, equal_nan=True, atol=1e-3)
    s = json.loads(stdout)
    r = tr.rtt_ms[np.isfinite(tr.rtt_ms)]
    assert s["samples"] == 120 and s["kind"] == "cellular" and s["loss"] == tr.loss_fraction
    assert s["rtt_ms"]["p50"] == np.percentile(want.rtt_ms[np.isfinite(want.rtt_ms)], 50)
    assert s["rtt_ms"]["p5"] <= s["rtt_ms"]["p50"] <= s["rtt_ms"]["p95"] and np.isclose(s["rtt_ms"]["p50"],
                                                                                         np.median(r), atol=1e-3)
