"""McapLog: real files, CDR layout bytes, JSON events, queue drops, SIGKILLed writer, recover."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from common.errors import UserError
from common.io import logschema
from common.io.mcaplog import McapLog, cdr_layout, read_log, recover
from common.io.rtloop import Ticker

ROOT = Path(__file__).resolve().parents[3]


def test_cdr_layout_is_naturally_aligned():
    fmt, offs, size = cdr_layout([("a", "uint8"), ("b", "float64"), ("c", "uint16"), ("d", "float32"),
                                  ("e", "uint8"), ("f", "uint64")])
    assert offs == [0, 8, 16, 20, 24, 32] and size == 40
    assert struct.calcsize(fmt) == 40
    with pytest.raises(ValueError, match="unsupported"):
        cdr_layout([("x", "string")])


def test_round_trip_bytes_events_metadata(tmp_path):
    p = tmp_path / "a.mcap"
    with McapLog(p, profile="waveteleop") as log:
        ch = log.channel("/t", "t/msg/T", [("t_ns", "uint64"), ("ok", "uint8"), ("x", "float64")])
        assert log.channel("/t", "t/msg/T", [("t_ns", "uint64"), ("ok", "uint8"), ("x", "float64")]) is ch
        with pytest.raises(ValueError):
            log.channel("/t", "t/msg/T", [("t_ns", "uint64")])
        for i in range(1000):
            assert log.write(ch, 10_000 + i, (10_000 + i, i % 2, i * 0.25))
        log.event(10_500, "sigma_change", old=0.0, new=1.5, reason="forecast")
        log.metadata("config", {"rate_hz": 1000})
    assert log.dropped == 0 and log.errors == 0
    # independent check with the mcap library's own seeking reader: the file is finished and indexed
    with open(p, "rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        assert summ.statistics.message_count == 1001
        sch = {s.name: s for s in summ.schemas.values()}
        assert sch["t/msg/T"].encoding == "ros2msg"
        assert sch["t/msg/T"].data == b"uint64 t_ns\nuint8 ok\nfloat64 x\n"
        msgs = list(r.iter_messages(topics=["/t"]))
        _, chan, m = msgs[3]
        assert chan.message_encoding == "cdr"
        # CDR_LE header, then u64 at 0, u8 at 8, 7 pad bytes, f64 at 16
        assert m.data == b"\x00\x01\x00\x00" + struct.pack("<QB7xd", 10_003, 1, 0.75)
        # log_time is the wall clock: the monotonic t_ns plus the offset measured when the log opened
        assert m.log_time == 10_003 + log.wall_offset_ns and m.log_time > 1_600_000_000 * 10**9
        assert abs((time.time_ns() - time.monotonic_ns()) - log.wall_offset_ns) < 10**9
    d = read_log(p)
    assert not d.truncated and d.error is None
    t = d["/t"]
    assert len(t) == 1000 and t["x"][4] == 1.0 and t["ok"][3] == 1 and t["t_ns"][-1] == 10_999
    assert d.events == [{"t_ns": 10_500, "kind": "sigma_change", "old": 0.0, "new": 1.5,
                         "reason": "forecast"}]
    assert d.metadata["config"] == {"rate_hz": "1000"}
    assert d.wall_offset_ns == log.wall_offset_ns and d.metadata["clock"]["t_ns"].startswith("monotonic")
    # as ints: numpy makes int64 - uint64 a float64, which rounds epoch nanoseconds
    assert int(d.log_times["/t"][3]) - int(d["/t"]["t_ns"][3]) == log.wall_offset_ns


def test_attachments_and_legacy_field_names(tmp_path):
    p = tmp_path / "b.mcap"
    with McapLog(p) as log:
        log.attach("sigma_table.json", b'{"x": 1}', "application/json")
        old = log.channel("/old", "t/msg/Old", [("t_ns", "uint64"), ("F", "float64"), ("F_h", "float64")])
        log.write(old, 1, (1, 2.5, -1.0))
    with open(p, "rb") as f:  # the mcap library sees the attachment too
        atts = list(make_reader(f).iter_attachments())
    assert [(a.name, a.media_type, a.data) for a in atts] == [("sigma_table.json", "application/json", b'{"x": 1}')]
    d = read_log(p)
    assert d.attachments[0]["data"] == b'{"x": 1}'
    arr = d["/old"]
    assert arr.dtype.names == ("t_ns", "f", "f_h")  # an old file reads with today's names ...
    assert arr["f"][0] == arr["F"][0] == 2.5 and arr["F_h"][0] == -1.0  # ... and the old ones still work
    out = tmp_path / "r.mcap"
    recover(p, out)
    assert read_log(out).attachments[0]["name"] == "sigma_table.json"


def test_full_queue_drops_are_counted_and_bad_rows_counted(tmp_path):
    log = McapLog(tmp_path / "q.mcap", queue_max=10)
    ch = log.channel("/t", "t/msg/T", [("t_ns", "uint64")])
    sent = sum(log.write(ch, i, (i,)) for i in range(5000))
    assert sent + log.dropped == 5000 and log.dropped > 0
    time.sleep(0.1)  # let the logger drain, so the next row is queued rather than dropped
    assert log.write(ch, 1, ("not a number",))
    log.close()
    assert log.errors == 1 and "/t" in log.last_error
    d = read_log(tmp_path / "q.mcap")
    assert len(d["/t"]) == sent
    assert log.write(ch, 1, (1,)) is False  # closed


def test_logschema_channels_roundtrip(tmp_path):
    p = tmp_path / "s.mcap"
    with McapLog(p) as log:
        chs = logschema.open_channels(log)
        log.write(chs["/master/state"], 5, logschema.row("/master/state", t_ns=5, seq=3, x=0.5, sigma=1.0))
        log.write(chs["/net/counters"], 6, logschema.counters_row(6, {"ok": 9, "tx": 10, "bad_tag": 2}))
        t = Ticker(1000)
        for _ in t.ticks(20):
            pass
        log.write(chs["/loop/timing"], 7, logschema.timing_row(7, t.stats()))
    d = read_log(p)
    assert set(logschema.SCHEMAS) <= set(d.schemas)
    ms = d["/master/state"]
    assert ms["seq"][0] == 3 and ms["x"][0] == 0.5 and ms["sigma"][0] == 1.0
    nc = d["/net/counters"]
    assert nc["rx_ok"][0] == 9 and nc["bad_tag"][0] == 2 and nc["tx"][0] == 10
    lt = d["/loop/timing"]
    assert lt["ticks"][0] == 20 and lt["overruns"][0] == t.stats().overruns and lt["max_us"][0] >= 0
    with pytest.raises(KeyError):
        logschema.row("/master/state", nope=1)


def test_not_mcap_and_missing(tmp_path):
    with pytest.raises(UserError, match="no such"):
        read_log(tmp_path / "x.mcap")
    (tmp_path / "e.mcap").write_bytes(b"")
    with pytest.raises(UserError, match="not an MCAP"):
        read_log(tmp_path / "e.mcap")


WRITER = textwrap.dedent("""
    import sys, time
    from common.io.mcaplog import McapLog
    from common.io import logschema
    log = McapLog(sys.argv[1], flush_s=0.05)
    chs = logschema.open_channels(log)
    ch = chs["/slave/state"]
    log.event(0, "start")
    i = 0
    t0 = time.monotonic()
    while True:
        i += 1
        log.write(ch, i, logschema.row("/slave/state", t_ns=i, seq=i, x=i * 1e-3))
        if i % 50 == 0:
            print(i, flush=True)
        time.sleep(max(0.0, t0 + i * 1e-3 - time.monotonic()))
""")


@pytest.mark.timeout(60)
def test_sigkilled_writer_leaves_a_readable_file(tmp_path):
    p = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(p)], stdout=subprocess.PIPE, text=True,
                            env=env)
    reports = []  # (time seen, rows written by then)
    try:
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            line = proc.stdout.readline()
            if not line:
                break
            reports.append((time.monotonic(), int(line)))
    finally:
        proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        proc.wait(10)
    assert reports, "writer never started"
    # everything written >= 0.5 s before the kill had 10 flush periods to reach the file
    safe = max((n for t, n in reports if t < t_kill - 0.5), default=0)
    d = read_log(p)
    assert d.truncated and d.error
    got = d["/slave/state"]
    assert safe > 100 and len(got) >= safe
    assert np.all(np.diff(got["seq"].astype(np.int64)) == 1) and got["seq"][0] == 1  # nothing lost in between
    assert d.events and d.events[0]["kind"] == "start"
    r = recover(p, tmp_path / "fixed.mcap")
    n, err = r["messages"], r["stopped_at"]
    assert err is not None and n == len(got) + len(d.events)
    fixed = read_log(tmp_path / "fixed.mcap")
    assert not fixed.truncated and len(fixed["/slave/state"]) == len(got)
    with open(tmp_path / "fixed.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == n


def test_event_fields_are_json(tmp_path):
    p = tmp_path / "e.mcap"
    with McapLog(p) as log:
        log.event(1, "x", path=Path("/a"), arr=[1, 2])
    e = read_log(p).events[0]
    assert e == {"t_ns": 1, "kind": "x", "path": "/a", "arr": [1, 2]}
    assert json.dumps(e)
