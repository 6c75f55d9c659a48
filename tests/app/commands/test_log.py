"""``teleop log``: summary (also of a cut file), export, plot, and the seq-aligned eq. 6-7 metrics."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from app.cli import main
from app.commands.log import metrics
from common.io import logschema
from common.io.mcaplog import McapLog, read_log

MS = 1_000_000
N = 2000
D_M2S, D_S2M = 7, 12  # one-way delays in ticks; the two hosts' clocks are offset on purpose


def f_slave(k):
    return math.sin(k * 0.01) * 3.0


def xd_master(j):
    return math.cos(j * 0.013)


def make_logs(tmp_path):
    """Slave tick k sends packet k; master tick i holds slave packet i - D_S2M (and vice versa)."""
    mp, sp = tmp_path / "master.mcap", tmp_path / "slave.mcap"
    with McapLog(mp) as ml, McapLog(sp) as sl:
        mch, sch = logschema.open_channels(ml), logschema.open_channels(sl)
        for i in range(N):
            tm = 5_000 * MS + i * MS  # master clock
            ts = 77 * MS + i * MS  # slave clock: unrelated offset
            k = i - D_S2M  # slave packet held by the master
            F_m = f_slave(k) + (0.25 if i % 100 == 0 else 0.0) if k >= 0 else 0.0
            ml.write(mch["/master/state"], tm, logschema.row(
                "/master/state", t_ns=tm, seq=i, peer_seq=max(k, 0),
                peer_send_ns=(77 * MS + k * MS) if k >= 0 else 0, x=0.001 * i, xdot=xd_master(i), f=F_m,
                sigma=1.0 if i > N // 2 else 0.5, has_peer=int(k >= 0)))
            j = i - D_M2S
            xd_s = xd_master(j) - (0.5 if i == 1500 else 0.0) if j >= 0 else 0.0
            sl.write(sch["/slave/state"], ts, logschema.row(
                "/slave/state", t_ns=ts, seq=i, peer_seq=max(j, 0),
                peer_send_ns=(5_000 * MS + j * MS) if j >= 0 else 0, xdot=xd_s, f=f_slave(i),
                has_peer=int(j >= 0)))
            if i % 100 == 99:
                ml.write(mch["/loop/timing"], tm, (tm, i + 1, 2, 12.0, 80.0, 300.0, 15.0, 0))
                ml.write(mch["/net/counters"], tm, logschema.counters_row(
                    tm, {"ok": i - 10, "tx": i + 1, "bad_tag": 3, "stale": 1}))
                ml.write(mch["/master/delay"], tm, logschema.row(
                    "/master/delay", t_ns=tm, rtt_ms=19.0, inband_rtt_ms=20.0, forecast_oneway_ms=9.5,
                    sigma_target=1.0, sigma=0.9, b_target=10.0, b=10.0))
        ml.event(5_000 * MS, "start", role="master")
        ml.event(5_500 * MS, "sigma_change", old=0.5, new=1.0)
    return mp, sp


def test_metrics_match_an_independent_loop(tmp_path):
    mp, sp = make_logs(tmp_path)
    r = metrics(read_log(mp), read_log(sp))
    # independent expectation straight from the construction
    ferr = [abs((f_slave(i - D_S2M) + (0.25 if i % 100 == 0 else 0.0)) - f_slave(i - D_S2M))
            for i in range(D_S2M, N)]
    verr = [abs(xd_master(i - D_M2S) - (0.5 if i == 1500 else 0.0) - xd_master(i - D_M2S))
            for i in range(D_M2S, N)]
    assert r["F_err"] == pytest.approx(0.25)
    assert r["F_rms"] == pytest.approx(math.sqrt(np.mean(np.square(ferr))))
    assert r["xdot_err"] == pytest.approx(0.5)
    assert r["xdot_rms"] == pytest.approx(math.sqrt(np.mean(np.square(verr))))
    assert r["force"]["matched"] == N - D_S2M and r["force"]["ticks"] - r["force"]["held"] == D_S2M
    assert r["velocity"]["matched"] == N - D_M2S and r["force"]["unmatched"] == 0


def test_metrics_wrong_alignment_would_be_caught(tmp_path):
    """Aligning by tick index (ignoring the seqs) gives a much larger error: the metric really uses them."""
    mp, sp = make_logs(tmp_path)
    m, s = read_log(mp)["/master/state"], read_log(sp)["/slave/state"]
    naive = np.max(np.abs(m["f"][D_S2M:] - s["F"][D_S2M:]))  # "F": the legacy spelling still reads
    assert naive > 0.3  # sin drifts over 12 ticks; the seq-aligned error is 0.25


def test_summary_json_and_text(tmp_path, capsys):
    mp, _ = make_logs(tmp_path)
    assert main(["log", "summary", str(mp), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert not s["truncated"]
    ch = s["channels"]["/master/state"]
    assert ch["count"] == N and ch["rate_hz"] == pytest.approx(1000.0, rel=1e-3)
    assert s["duration_s"] == pytest.approx((N - 1) / 1000, rel=1e-3)
    assert s["loop"]["ticks"] == 2000 and s["loop"]["overruns"] == 2 and s["loop"]["worst_p99_us"] == 80.0
    assert s["drops"]["bad_tag"] == 3 and s["drops"]["stale"] == 1 and s["net"]["rx_ok"] == 1989
    assert s["channels"]["/events"]["kinds"] == {"start": 1, "sigma_change": 1}
    assert s["start"].endswith("Z") and s["start"][:2] == "20" and s["messages"] == N + 3 * (N // 100) + 2
    assert s["compression"] == {"zstd": s["chunks"]} and s["size_bytes"] == mp.stat().st_size
    assert s["channels"]["/master/state"]["serialization"] == "cdr"
    assert main(["log", "info", str(mp)]) == 0
    out = capsys.readouterr().out
    for want in ("/master/state", "bad_tag=3", "Bag size:", "Storage id:", "mcap", "Start:", "Messages:",
                 "Compression:", "zstd", "Type: waveteleop/msg/MasterState", "1000.0 Hz"):
        assert want in out, want
    assert "TRUNCATED" not in out


def test_info_of_a_directory(tmp_path, capsys):
    mp, sp = make_logs(tmp_path)
    assert main(["log", "info", str(tmp_path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert [f["file"] for f in s["files"]] == [str(mp), str(sp)]
    assert s["total"]["files"] == 2 and s["total"]["messages"] == sum(f["messages"] for f in s["files"])
    assert main(["log", "info", str(tmp_path)]) == 0
    assert "2 files" in capsys.readouterr().out
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["log", "info", str(empty)]) == 2
    assert "no .mcap files" in capsys.readouterr().err


def test_summary_of_a_cut_file_reports_truncation(tmp_path, capsys):
    p = tmp_path / "cut.mcap"
    with McapLog(p, flush_s=0.0) as log:  # a chunk per flush, so a cut keeps the earlier chunks
        ch = logschema.open_channels(log)["/slave/state"]
        for i in range(3000):
            log.write(ch, i * MS, logschema.row("/slave/state", t_ns=i * MS, seq=i))
            if i % 500 == 0:
                import time

                time.sleep(0.02)
    full = p.read_bytes()
    p.write_bytes(full[: int(len(full) * 0.35)])
    assert main(["log", "summary", str(p), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["truncated"] and s["error"]
    n = s["channels"]["/slave/state"]["count"]
    assert 0 < n < 3000
    assert main(["log", "summary", str(p)]) == 0
    assert "TRUNCATED" in capsys.readouterr().out


def test_export_and_plot(tmp_path, capsys):
    mp, sp = make_logs(tmp_path)
    out = tmp_path / "csv"
    assert main(["log", "export", str(mp), "--csv", str(out)]) == 0
    with (out / "master_state.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == N and float(rows[100]["xdot"]) == pytest.approx(xd_master(100))
    ev = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in ev] == ["start", "sigma_change"]
    png = tmp_path / "p.png"
    assert main(["log", "plot", str(mp), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    both = tmp_path / "both.png"
    assert main(["log", "plot", str(mp), str(sp), "--out", str(both)]) == 0
    assert both.stat().st_size > 10_000
    # bad outputs are one-line errors
    assert main(["log", "plot", str(mp), "--out", str(tmp_path / "x.txt")]) == 2
    assert main(["log", "export", str(mp), "--csv", str(png)]) == 2  # an existing file, not a directory
    assert "not a directory" in capsys.readouterr().err


def test_metrics_cli_and_errors(tmp_path, capsys):
    mp, sp = make_logs(tmp_path)
    assert main(["log", "metrics", str(mp), str(sp), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["F_err"] == pytest.approx(0.25)
    # clocks: slave - master = 77 ms - 5000 ms; the stamps give it to within half the 7 vs 12 ms asymmetry
    c = r["clock"]
    assert c["valid"] and c["slave_minus_master_ms"] == pytest.approx(-4923 - (D_S2M - D_M2S) / 2)
    assert c["uncertainty_ms"] == pytest.approx((D_S2M + D_M2S) / 2)
    assert abs(c["slave_minus_master_ms"] - (-4923)) <= c["uncertainty_ms"]
    ow = c["one_way_ms"]
    assert ow["master_to_slave"]["p50"] + ow["slave_to_master"]["p50"] == pytest.approx(D_S2M + D_M2S)
    # both logs were opened on this machine, so the wall clocks agree and differ only by the fake offset
    assert c["wall_clock_difference_ms"] == pytest.approx(c["slave_minus_master_ms"], abs=50)
    assert main(["log", "metrics", str(mp), str(sp)]) == 0
    out = capsys.readouterr().out
    assert "eq. 6" in out and "slave monotonic - master monotonic = -4925.500 ms" in out
    assert main(["log", "metrics", str(sp), str(mp)]) == 2  # swapped: no /master/state in the first
    assert "no /master/state" in capsys.readouterr().err
    assert main(["log", "summary", str(tmp_path / "nope.mcap")]) == 2
    (tmp_path / "junk.mcap").write_bytes(b"hello world")
    assert main(["log", "summary", str(tmp_path / "junk.mcap")]) == 2


def test_clock_offset_with_drift_and_hours_apart():
    """Two hosts' monotonic clocks 3 h apart (different boot times), the slave's running 50 ppm fast, 5 ms
    + exponential queueing each way, 120 s: offset to a few us, drift to ~1 ppm, bound = half the min RTT."""
    from app.commands.log import clock_offset

    rng = np.random.default_rng(1)
    n = 12000
    dt = [("t_ns", "<u8"), ("seq", "<u8"), ("peer_seq", "<u8"), ("peer_send_ns", "<u8"), ("has_peer", "u1")]
    T = np.arange(n) * 10_000_000 + 10**12  # master clock = true time

    def slave(t):
        return (t * (1 + 50e-6) + 3 * 3600e9).astype(np.int64)

    m, s = np.zeros(n, dt), np.zeros(n, dt)
    d_s2m, d_m2s = 5e6 + rng.exponential(1e6, n), 5e6 + rng.exponential(1e6, n)
    m["seq"] = s["seq"] = np.arange(n)
    m["t_ns"][0], s["t_ns"][0] = T[0], slave(T[:1])[0]
    m["peer_seq"][1:] = s["peer_seq"][1:] = np.arange(n - 1)
    m["peer_send_ns"][1:], s["peer_send_ns"][1:] = slave(T[:-1]), T[:-1]
    m["has_peer"][1:] = s["has_peer"][1:] = 1
    m["t_ns"][1:] = (T[:-1] + d_s2m[1:]).astype(np.int64)  # arrival, receiver's clock
    s["t_ns"][1:] = slave(T[:-1] + d_m2s[1:])
    o = clock_offset(m, s)
    true_mid = 3 * 3600e9 + 50e-6 * float(np.median(T))
    assert o["valid"] and abs(o["offset_ns"] - true_mid) < 50_000  # 50 us of a 10 ms round trip
    assert o["drift_ppm"] == pytest.approx(50, abs=2)
    assert 4.5e6 < o["uncertainty_ns"] < 5.5e6 and abs(o["offset_ns"] - true_mid) < o["uncertainty_ns"]
    # the same clocks without drift: no drift is invented from the queueing noise
    s["peer_send_ns"][1:] = T[:-1]
    s["t_ns"][1:] = (T[:-1] + d_m2s[1:] + 3 * 3600e9).astype(np.int64)
    m["peer_send_ns"][1:] = (T[:-1] + 3 * 3600e9).astype(np.int64)
    o = clock_offset(m, s)
    assert o["drift_ppm"] == 0.0 and abs(o["offset_ns"] - 3 * 3600e9) < 50_000
