"""``teleop experiment``: the offline run's JSON has the issue's shape (every condition, per trace, the
targets, best fixed the least-cost grid setting), bad inputs give clear errors, and one short online run
across two network namespaces."""

from __future__ import annotations

import json
import math

import pytest

from app.cli import main
from master import DEFAULT_TABLE
from master.experiment import CONDITIONS
from master.table import GainTable

M_KEYS = {"cost", "pos_rms", "F_rms", "xdot_rms", "F_err", "xdot_err", "unstable"}


def test_offline_cli_json_has_the_issue_shape(tmp_path, capsys, rtt_csv):
    f = rtt_csv(tmp_path / "burst.csv", [60, 60, 900, 1400, 80, 60, 70, 1200, 60, 60], interval=0.5)
    g = rtt_csv(tmp_path / "flat.csv", [80, 81, 80, 79, 80, 80, 81, 80, 80, 80], interval=0.5)
    rc = main(["experiment", "--trace", str(f), str(g), "--offline", "--json", "--duration", "5s", "--task", "free",
               "--out", str(tmp_path / "out"), "--no-progress", "--workers", "1"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert set(r["conditions"]) == set(CONDITIONS) and set(r["per_trace"]) == {"burst", "flat"}
    for m in r["conditions"].values():
        assert M_KEYS <= set(m) and isinstance(m["unstable"], int)
    assert r["conditions"]["plain"]["cost"] == pytest.approx(1.0)
    assert r["groups"]["volatile"] and r["groups"]["steady"]
    assert {"volatile_scheduled_le_0.70_plain", "steady_scheduled_within_2pct_of_best_fixed"} <= set(r["targets"])
    bf = r["best_fixed"]
    assert bf["b"] in GainTable.load(DEFAULT_TABLE).bs
    # best_fixed is the least-cost grid setting on these traces: no fixed setting beats it
    assert r["conditions"]["best_fixed"]["cost"] <= min(r["offline"]["fixed_costs"].values()) + 1e-9
    assert (tmp_path / "out" / "results.md").read_text().count("| scheduled") >= 1
    assert (tmp_path / "out" / "experiment.png").stat().st_size > 10_000


def test_bad_inputs_give_clear_errors(tmp_path, capsys, rtt_csv):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,rtt_ms\n0,abc\n")
    assert main(["experiment", "--trace", str(bad), "--offline", "--out", str(tmp_path)]) == 2
    assert "bad.csv" in capsys.readouterr().err
    assert main(["experiment", "--trace", str(tmp_path / "missing.csv"), "--offline", "--out", str(tmp_path)]) == 2
    assert "missing.csv" in capsys.readouterr().err
    f = rtt_csv(tmp_path / "ok.csv", [100, 200])
    assert main(["experiment", "--trace", str(f), "--offline", "--loss", "1.5", "--out", str(tmp_path)]) == 2
    assert main(["experiment", "--trace", str(f), "--offline", "--table", str(bad), "--out", str(tmp_path)]) == 2
    assert "table" in capsys.readouterr().err
    assert main(["experiment", "--trace", str(f), "--offline", "--task", "dance", "--out", str(tmp_path)]) == 2
    assert main(["experiment", "--synthetic", "moon", "--offline", "--out", str(tmp_path)]) == 2
    assert "moon" in capsys.readouterr().err


@pytest.mark.root
@pytest.mark.slow
def test_online_short_run_netns(tmp_path, capsys, require, rtt_csv):
    require("iptables")
    f = rtt_csv(tmp_path / "syn.csv", [60, 80, 120, 70], interval=0.5)
    rc = main(["experiment", "--trace", str(f), "--duration", "3s", "--json", "--out", str(tmp_path / "out"),
               "--mode", "netns", "--no-progress", "--no-plot", "--task", "cycle", "--workers", "1"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert r["mode"] == "netns" and set(r["conditions"]) == set(CONDITIONS)
    for c in ("plain", "best_fixed", "sigma_path", "scheduled"):
        m = r["per_trace"]["syn"][c]
        assert m["ok"], (c, m.get("error"))
        assert m["returncodes"] == {"master": 0, "slave": 0}
        assert all(math.isfinite(m[k]) and m[k] > 0 for k in ("pos_rms", "F_rms", "xdot_rms"))
    assert r["per_trace"]["syn"]["plain"]["cost"] == pytest.approx(1.0)
    assert r["per_trace"]["syn"]["plain"]["b_range"] == [10.0, 10.0]
    assert "offline" in r["per_trace"]["syn"]["oracle"]["note"]



def test_help_names_the_conditions_flags(teleop):
    rc, out, _ = teleop("experiment", "--help")
    assert rc == 0 and all(f in out for f in ("--trace", "--synthetic", "--offline", "--mode", "--table", "--task"))
