"""Trace reading: canonical CSV, raw iputils ping output (real 5G files), writing, and bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.wire.trace import Trace, TraceError, TraceWarning, load_trace, parse_ping_output, parse_trace, write_trace
from tests.shared_data import rtt_data

ROOT = Path(__file__).resolve().parents[3]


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


# --- real-world ping logs (issue 14 item 3): small excerpts written for these tests ------------------

def test_truncated_last_line_is_dropped_with_a_warning():
    good = "\n".join(f"64 bytes from 10.6.1.6: icmp_seq={i} ttl=63 time={20 + i % 3}.1 ms" for i in range(1, 1151))
    text = "PING 10.6.1.6 (10.6.1.6) 56(84) bytes of data.\n" + good + "\n64 bytes from 10.6.1.6: icm"
    with pytest.warns(TraceWarning, match=r":1152: dropped the truncated last line"):
        tr = parse_trace(text, "cut.txt", interval_s=0.2)
    assert len(tr) == 1150 and not np.isnan(tr.rtt_ms).any() and len(tr.warnings) == 1
    # the same line anywhere but last, or ended by a newline, or something ping never writes: an error
    with pytest.raises(TraceError, match=":1152: malformed ping reply"):
        parse_trace(text + "\n", "cut.txt")
    with pytest.raises(TraceError, match=":3: not a ping output line"):
        parse_trace(PING_NO_D.splitlines()[1] + "\n\nhello", "p.txt")
    with pytest.raises(TraceError, match=":2: malformed ping reply"):
        parse_trace("PING h\n64 bytes from 10.6.1.6: icm\n" + good, "mid.txt")
    # a cut -D stamp, a cut statistics line
    with pytest.warns(TraceWarning):
        assert len(parse_trace(PING_D.splitlines()[1] + "\n[1700000001.10", "p.txt")) == 1
    with pytest.warns(TraceWarning):
        assert len(parse_trace(PING_NO_D.rstrip() + "\n--- ::1 ping stat\n4 pack", "p.txt")) == 4


PING_UNREACH = """\
PING 10.0.0.9 (10.0.0.9) 56(84) bytes of data.
64 bytes from 10.0.0.9: icmp_seq=1 ttl=64 time=5.10 ms
From 10.0.0.1 icmp_seq=2 Destination Host Unreachable
64 bytes from 10.0.0.9: icmp_seq=3 ttl=64 time=5.30 ms
From 10.0.0.1 icmp_seq=4 Destination Host Unreachable
From 10.0.0.1 icmp_seq=5 Destination Host Unreachable
"""


def test_destination_unreachable_lines_are_losses_that_extend_the_range():
    tr = parse_trace(PING_UNREACH, "u.txt", interval_s=0.2)
    assert len(tr) == 5
    np.testing.assert_array_equal(np.isnan(tr.rtt_ms), [False, True, False, True, True])
    np.testing.assert_allclose(tr.t_s, [0, 0.2, 0.4, 0.6, 0.8])


PING_D_UNREACH = """\
[1700000000.000000] PING 10.0.0.9 (10.0.0.9) 56(84) bytes of data.
[1700000000.205100] 64 bytes from 10.0.0.9: icmp_seq=1 ttl=64 time=5.10 ms
[1700000003.400000] From 10.0.0.1 icmp_seq=2 Destination Host Unreachable
[1700000000.605000] 64 bytes from 10.0.0.9: icmp_seq=3 ttl=64 time=5.00 ms
[1700000000.805000] 64 bytes from 10.0.0.9: icmp_seq=4 ttl=64 time=5.00 ms
"""


def test_ping_D_with_unreachable_lines():
    tr = parse_trace(PING_D_UNREACH, "d.txt")
    assert np.isnan(tr.rtt_ms[1]) and tr.rtt_ms[[0, 2, 3]].tolist() == [5.1, 5.0, 5.0]
    np.testing.assert_allclose(tr.t_s, [0, 0.2, 0.4, 0.6], atol=1e-6)


MACOS = """\
PING 1.1.1.1 (1.1.1.1): 56 data bytes
64 bytes from 1.1.1.1: icmp_seq=0 ttl=57 time=13.052 ms
64 bytes from 1.1.1.1: icmp_seq=1 ttl=57 time=12.611 ms
Request timeout for icmp_seq 2
64 bytes from 1.1.1.1: icmp_seq=3 ttl=57 time=14.207 ms
Request timeout for icmp_seq 4

--- 1.1.1.1 ping statistics ---
6 packets transmitted, 3 packets received, 50.0% packet loss
round-trip min/avg/stddev/max = 12.611/13.290/0.671/14.207 ms
"""


def test_macos_ping_numbers_from_zero_and_reports_timeouts():
    tr = parse_trace(MACOS, "mac.txt", interval_s=0.5)
    # seq 0..5 (6 transmitted): 2 and 4 timed out, 5 unanswered at the end
    assert len(tr) == 6
    np.testing.assert_array_equal(np.isnan(tr.rtt_ms), [False, False, True, False, True, True])
    assert tr.rtt_ms[3] == 14.207 and tr.t_s[-1] == pytest.approx(2.5)


BUSYBOX = """\
PING 192.168.1.1 (192.168.1.1): 56 data bytes
64 bytes from 192.168.1.1: seq=0 ttl=64 time=0.512 ms
64 bytes from 192.168.1.1: seq=1 ttl=64 time=0.498 ms
64 bytes from 192.168.1.1: seq=3 ttl=64 time=0.601 ms

--- 192.168.1.1 ping statistics ---
5 packets transmitted, 3 packets received, 40% packet loss
round-trip min/avg/max = 0.498/0.537/0.601 ms
"""


def test_busybox_ping():
    tr = parse_trace(BUSYBOX, "bb.txt")
    assert len(tr) == 5 and tr.t_s.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]  # no timing info: 1 s
    np.testing.assert_array_equal(np.isnan(tr.rtt_ms), [False, False, True, False, True])


FPING = """\
[1700000000.012345] 10.0.0.2 : [0], 64 bytes, 12.3 ms (12.3 avg, 0% loss)
[1700000000.211000] 10.0.0.2 : [1], 64 bytes, 11.0 ms (11.6 avg, 0% loss)
[1700000000.800000] 10.0.0.2 : [2], timed out (11.6 avg, 33% loss)
[1700000000.613000] 10.0.0.2 : [3], 64 bytes, 13.0 ms (12.1 avg, 25% loss)
10.0.0.2 : xmt/rcv/%loss = 5/3/40%, min/avg/max = 11.0/12.1/13.0
"""


def test_fping_D_e_output():
    tr = parse_trace(FPING, "f.txt")
    assert len(tr) == 5  # 5 transmitted: [4] unanswered at the end
    np.testing.assert_array_equal(np.isnan(tr.rtt_ms), [False, False, True, False, True])
    assert tr.rtt_ms[[0, 1, 3]].tolist() == [12.3, 11.0, 13.0]
    np.testing.assert_allclose(tr.t_s[:4], [0.0, 0.2, 0.4, 0.6], atol=1e-3)  # send = stamp - rtt
    plain = "\n".join(ln.split("] ", 1)[-1] for ln in FPING.splitlines())  # fping -c without -D
    assert parse_trace(plain, "f.txt", interval_s=0.2).t_s.tolist() == pytest.approx([0, 0.2, 0.4, 0.6, 0.8])
    with pytest.raises(TraceError, match=":2: a second target"):
        parse_trace(FPING.splitlines()[0] + "\n10.9.9.9 : [1], 64 bytes, 1.0 ms (1.0 avg, 0% loss)\n", "f.txt")
    with pytest.warns(TraceWarning):
        assert len(parse_trace(FPING.splitlines()[0] + "\n[1700000000.2] 10.0.0.2 : [1], 64 by", "f.txt")) == 1


def _irtt(trips, interval=200_000_000):
    import json

    return json.dumps({"version": {"irtt": "0.9.0"}, "config": {"params": {"interval": interval}},
                       "round_trips": trips}, indent=1)


def test_irtt_json():
    t0 = 1_700_000_000_000_000_000
    trips = [
        {"seqno": 0, "lost": "false", "timestamps": {"client": {"send": {"wall": t0}}}, "delay": {"rtt": 21_500_000}},
        {"seqno": 1, "lost": "true", "timestamps": {"client": {"send": {"wall": t0 + 200_000_000}}}, "delay": {}},
        {"seqno": 2, "lost": "true_down", "timestamps": {"client": {"send": {"wall": t0 + 400_000_000}}}},
        {"seqno": 3, "lost": "false", "timestamps": {"client": {"send": {"wall": t0 + 600_000_000}}},
         "delay": {"rtt": 19_000_000}},
        {"seqno": 5, "lost": "false", "timestamps": {"client": {"send": {"wall": t0 + 1_000_000_000}}},
         "delay": {"rtt": 18_250_000}},
    ]
    tr = parse_trace(_irtt(trips), "i.json")
    assert len(tr) == 6  # seqno 4 absent from the file: lost too
    np.testing.assert_allclose(tr.rtt_ms, [21.5, np.nan, np.nan, 19.0, np.nan, 18.25])
    np.testing.assert_allclose(tr.t_s, [0, 0.2, 0.4, 0.6, 0.8, 1.0], atol=1e-9)
    no_stamps = [{"seqno": i, "lost": "false", "delay": {"rtt": 1e7}} for i in range(3)]
    assert parse_trace(_irtt(no_stamps, 50_000_000), "i.json").t_s.tolist() == pytest.approx([0, 0.05, 0.1])
    for bad, msg in (("{", "not valid JSON"), (_irtt([]), "no irtt round_trips"),
                     (_irtt([{"seqno": "x"}]), r"round_trips\[0\]"),
                     (_irtt([{"seqno": 0, "lost": "false", "delay": {"rtt": -5}}]), r"round_trips\[0\]")):
        with pytest.raises(TraceError, match=msg):
            parse_trace(bad, "i.json")
