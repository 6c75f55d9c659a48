"""``teleop predict`` run for real through the dispatcher, on a real trace and on corrupt input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from tests.shared_data import rtt_data

ROOT = Path(__file__).resolve().parents[3]
REQUIRED = ("last", "moving-mean", "moving-median", "srtt", "srtt+4var", "ar24", "adaptive", "jump-ar")


@pytest.mark.slow
def test_json_on_real_5g_trace_and_plot(tmp_path, capsys):
    trace = str(rtt_data() / "5g-mmwave" / "mmWave_delay__ping-MEC-cmWave.txt")
    png = tmp_path / "fig.png"
    assert main(["predict", trace, "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["default"] in out["traces"][trace]["predictors"]
    entry = out["traces"][trace]
    assert entry["samples"] == 876  # every predictor forecasts from the second probe on
    assert entry["class"] == "steady" and 1.0 < entry["p95_p5"] < 2.0
    for name in REQUIRED:
        s = entry["predictors"][name]
        assert set(s) == {"mae", "rmse", "p95", "mape", "within20", "coverage95", "width95"}
        assert 0 < s["mae"] <= s["rmse"] and 0 <= s["within20"] <= 100
        assert 0.9 < s["coverage95"] <= 1.0 and s["width95"] > 0
        if name != "srtt+4var":  # biased high by design: its bound needs more than 877 samples to calibrate
            assert 0.93 <= s["coverage95"] <= 0.97
    assert out["targets"]["steady"]["traces"] == 1
    # srtt+4var is an upper forecast: far worse as a point forecast than srtt.
    assert entry["predictors"]["srtt+4var"]["mae"] > 2 * entry["predictors"]["srtt"]["mae"]
    assert out["overall"]["predictors"]["ar24"] == entry["predictors"]["ar24"]  # one trace: pooled = it
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_synthetic_traces_and_target_summary(capsys):
    assert main(["predict", "--synthetic", "handover,steady", "--seeds", "2", "--synthetic-duration", "60s",
                 "--synthetic-interval", "200ms", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    names = list(out["traces"])
    assert len(names) == 4 and names[0] == "synthetic:handover:seed=0:interval=0.2s"
    assert [out["traces"][n]["class"] for n in names] == ["volatile", "volatile", "steady", "steady"]
    t = out["targets"]
    assert t["volatile"]["traces"] == 2 and t["steady"]["traces"] == 2
    for cls in t.values():  # counts per predictor, each between 0 and the number of traces
        assert set(cls["beats_last_and_srtt"]) >= set(REQUIRED)
        assert all(0 <= v <= cls["traces"] for v in cls["coverage95_in_band"].values())
        assert cls["beats_last_and_srtt"]["last"] == 0  # last cannot beat itself
    assert main(["predict", "--synthetic", "nope"]) == 2
    assert "unknown kind" in capsys.readouterr().err
    assert main(["predict"]) == 2


def test_table_two_traces_with_options(tmp_path, capsys):
    d = rtt_data()
    a = str(d / "ripe-atlas" / "ripe-17783.csv")
    b = str(d / "5g-mmwave" / "mmWave_delay__ping-MEC-cmWave.txt")
    assert main(["predict", a, b, "--order", "8", "--window", "128", "--refit", "4", "--horizon", "2"]) == 0
    text = capsys.readouterr().out
    for needle in ("overall (pooled)", "ar8", "horizon 2", "default predictor", "cov95", "steady paths"):
        assert needle in text


@pytest.mark.parametrize(
    "content, message",
    [
        ("t_s,rtt_ms\n0,10\n1,oops\n", "bad.csv:3: not a number"),
        ("PING h\n64 bytes from h: icmp_seq=1 ttl=1 time=zz ms\n", "bad.csv:2: RTT is not a number"),
        ("\x00\x01binary", "bad.csv:1"),
    ],
)
def test_corrupt_trace_is_a_clean_user_error(refused_file, content, message):
    refused_file(["predict", "{file}"], content, message, "bad.csv", daemon=False)


def test_bad_options_are_user_errors(tmp_path, capsys):
    good = tmp_path / "t.csv"
    good.write_text("t_s,rtt_ms\n" + "".join(f"{i},{10 + i % 3}\n" for i in range(100)))
    assert main(["predict", str(good), "--window", "10"]) == 2
    assert "window" in capsys.readouterr().err
    assert main(["predict", str(good), "--horizon", "0"]) == 2
    assert main(["predict", str(tmp_path / "missing.csv")]) == 2
