"""Trace reading: canonical CSV, raw iputils ping output (real 5G files), writing, and bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.trace import Trace, TraceError, load_trace, parse_ping_output, parse_trace, write_trace
from tests.shared_data import rtt_data

ROOT = Path(__file__).resolve().parents[2]


PING_D = """\
[1700000000.100000] PING 10.0.0.2 (10.0.0.2) 56(84) bytes of data.
[1700000000.100500] 64 bytes from 10.0.0.2: icmp_seq=1 ttl=64 time=0.500 ms
[1700000002.101000] 64 bytes from 10.0.0.2: icmp_seq=3 ttl=64 time=1.00 ms
[1700000002.102000] 64 bytes from 10.0.0.2: icmp_seq=3 ttl=64 time=2.00 ms (DUP!)
[1700000003.102000] 64 bytes from 10.0.0.2: icmp_seq=4 ttl=64 time=2.00 ms

--- 10.0.0.2 ping statistics ---
5 packets transmitted, 3 received, +1 duplicates, 40% packet loss, time 4004ms
rtt min/avg/max/mdev = 0.500/1.166/2.000/0.623 ms
"""

PING_NO_D = """\
PING ::1(::1) 56 data bytes
64 bytes from ::1: icmp_seq=1 ttl=64 time=0.045 ms
64 bytes from ::1: icmp_seq=2 ttl=64 time=0.050 ms
From ::1 icmp_seq=3 Destination unreachable: Address unreachable
64 bytes from ::1: icmp_seq=4 ttl=64 time=0.060 ms
64 bytes from ::1: icmp_seq=4 ttl=64 time=0.070 ms (DUP!)

--- ::1 ping statistics ---
4 packets transmitted, 3 received, +1 duplicates, 25% packet loss, time 1500ms
"""


def test_ping_with_D_uses_send_times_and_marks_losses():
    tr = parse_trace(PING_D, "p.txt")
    # seq 1..5 (5 transmitted): 2 and 5 lost; send time = receive stamp - rtt.
    assert np.isnan(tr.rtt_ms[[1, 4]]).all()
    assert tr.rtt_ms[[0, 2, 3]].tolist() == [0.5, 1.0, 2.0]  # the DUP! (2.00 for seq 3) is ignored
    np.testing.assert_allclose(tr.t_s[[0, 2, 3]], [0.0, 2.0, 3.0], atol=1e-6)
    assert tr.t_s[1] == pytest.approx(1.0, abs=1e-6)  # interpolated by sequence
    assert np.all(np.diff(tr.t_s) > 0)


def test_ping_without_D_infers_interval_from_statistics():
    tr = parse_trace(PING_NO_D, "p.txt")
    assert len(tr) == 4
    np.testing.assert_allclose(tr.t_s, [0, 0.5, 1.0, 1.5])  # 1500 ms over 3 intervals
    assert math.isnan(tr.rtt_ms[2]) and tr.rtt_ms[3] == 0.060


def test_ping_given_interval_and_default_interval():
    text = "\n".join(PING_NO_D.splitlines()[:5])  # no statistics line
    assert parse_ping_output(text, "p", interval_s=0.2).t_s.tolist() == pytest.approx([0, 0.2, 0.4, 0.6])
    assert parse_ping_output(text, "p").t_s.tolist() == [0.0, 1.0, 2.0, 3.0]


def test_ping_sequence_wraps_at_65536():
    lines = [f"64 bytes from h: icmp_seq={s} ttl=1 time=1.0 ms" for s in (65534, 65535, 0, 1)]
    tr = parse_ping_output("\n".join(lines), "p", interval_s=1.0)
    assert len(tr) == 4 and not np.isnan(tr.rtt_ms).any()


@pytest.mark.parametrize(
    "text, where",
    [
        ("PING h\n64 bytes from h: icmp_seq=1 ttl=1 time=abc ms\n", ":2:"),
        ("PING h\n64 bytes from h: icmp_seq=1 ttl=1 time=1 ms\nhello world\n", ":3:"),
        ("PING h\n--- h ping statistics ---\n", "no ping replies"),
        ("t_s,rtt_ms\n0,1\n1,-5\n", ":3:"),
        ("t_s,rtt_ms\n0,1\n100,2\n50,3\n", ":4: time goes backwards"),
        ("garbage\n", ":1:"),
        ("", ":1:"),
    ],
)
def test_bad_input_names_file_and_line(text, where):
    with pytest.raises(TraceError, match=where):
        parse_trace(text, "bad.txt")


def test_small_clock_jitter_is_tolerated():
    tr = parse_trace("t_s,rtt_ms\n0,1\n240,2\n238,3\n480,4\n", "x")
    assert tr.rtt_ms.tolist() == [1, 2, 3, 4]


def test_write_then_load_round_trip(tmp_path):
    tr = Trace(np.array([0.0, 0.25, 1.5]), np.array([10.123456, math.nan, 0.045]), "x")
    p = tmp_path / "t.csv"
    write_trace(p, tr)
    back = load_trace(p)
    np.testing.assert_allclose(back.t_s, tr.t_s)
    np.testing.assert_allclose(back.rtt_ms, tr.rtt_ms, equal_nan=True)
    assert p.read_text().splitlines()[2] == "0.250000,"


def test_load_errors_are_trace_errors(tmp_path):
    with pytest.raises(TraceError, match="missing.csv"):
        load_trace(tmp_path / "missing.csv")
    b = tmp_path / "bin.csv"
    b.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(TraceError, match="bin.csv"):
        load_trace(b)


def test_real_5g_ping_files_and_ripe_csv():
    d = rtt_data()
    tr = load_trace(d / "5g-mmwave" / "mmWave_delay__ping-MEC-cmWave.txt")
    # The file's own statistics: 877 transmitted, 877 received, min/max 9.487 / 23.342 ms (rounded in lines).
    assert len(tr) == 877 and tr.loss_fraction == 0.0
    assert np.nanmin(tr.rtt_ms) == pytest.approx(9.487, abs=0.01)
    assert np.nanmax(tr.rtt_ms) == pytest.approx(23.342, abs=0.05)
    assert tr.t_s[-1] == pytest.approx(878.774, abs=1e-6)  # 876 intervals of 878774 ms / 876
    ripe = load_trace(d / "ripe-atlas" / "ripe-11297.csv")  # contains a 2 s clock step back
    assert len(ripe) == 7001 and 0 < ripe.loss_fraction < 0.01


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=400))
def test_parser_raises_only_trace_error_on_random_text(text):
    for candidate in (text, "t_s,rtt_ms\n" + text, "PING x\n" + text, "64 bytes from " + text):
        try:
            tr = parse_trace(candidate, "fuzz")
        except TraceError:
            continue
        assert len(tr.t_s) == len(tr.rtt_ms) > 0


@pytest.mark.parametrize("stamps", [True, False])
def test_real_iputils_ping_on_loopback(tmp_path, require, stamps):
    import subprocess

    require("ping")
    cmd = ["ping", "-n", "-c", "4", "-i", "0.2", "-W", "1", "127.0.0.1"]
    if stamps:
        cmd.insert(1, "-D")
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
    if run.returncode != 0:
        pytest.skip(f"ping on loopback not permitted here: {run.stderr.strip()}")
    f = tmp_path / "ping.txt"
    f.write_text(run.stdout)
    tr = load_trace(f)
    assert len(tr) == 4 and tr.loss_fraction == 0.0
    assert np.all(tr.rtt_ms < 50)
    # 3 intervals of 0.2 s: from the stamps, or from the statistics line's total time.
    assert tr.t_s[-1] == pytest.approx(0.6, abs=0.15)


def test_bom_is_tolerated(tmp_path):
    f = tmp_path / "bom.csv"
    f.write_bytes(b"\xef\xbb\xbft_s,rtt_ms\n0,1.5\n")
    assert load_trace(f).rtt_ms.tolist() == [1.5]
