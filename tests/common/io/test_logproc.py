"""The MCAP writer in its own process (common.io.logproc): what the loop writes arrives, the standard
readers open the file, a full ring drops and counts instead of blocking, and a SIGKILLed producer still
leaves a complete file (the writer drains the ring and finishes it)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from common.errors import UserError
from common.io import logschema
from common.io.logproc import LogProcess
from common.io.mcaplog import read_log


def _row(i: int):
    z = dict.fromkeys(logschema.SlaveState._fields, 0)
    return logschema.SlaveState(**{**z, "t_ns": 1_000_000 * i + 1, "seq": i, "x": 0.001 * i})


def test_rows_events_metadata_and_attachments_arrive(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "s.mcap"
    log = LogProcess(path, profile="waveteleop-slave")
    ch = logschema.open_channels(log, ["/slave/state"])["/slave/state"]
    log.metadata("run", {"role": "slave"})
    log.attach("config.json", b'{"a": 1}', "application/json")
    for i in range(3000):
        assert log.write(ch, 1_000_000 * i + 1, _row(i))
    log.event(5, "start", role="slave")
    log.close()
    assert log.final["written"] == 3001 and log.final["dropped"] == 0 and log.dropped == 0
    d = read_log(path)
    st = d.channels["/slave/state"]
    assert len(st) == 3000 and list(st["seq"][:3]) == [0, 1, 2] and st["x"][-1] == pytest.approx(2.999)
    assert d.events[0]["kind"] == "start"
    with open(path, "rb") as fh:
        s = make_reader(fh).get_summary()
    assert s.statistics.message_count == 3001 and len(s.attachment_indexes) == 1
    assert {m.name for m in s.metadata_indexes} >= {"clock", "run"}


def test_a_full_ring_drops_and_counts_and_never_blocks(tmp_path):
    log = LogProcess(tmp_path / "s.mcap", ring_mb=1.0)
    ch = logschema.open_channels(log, ["/slave/state"])["/slave/state"]
    os.kill(log.pid, signal.SIGSTOP)  # a writer that does not run: the ring fills
    try:
        t0 = time.perf_counter()
        ok = sum(log.write(ch, i, _row(i)) for i in range(20_000))
        took = time.perf_counter() - t0
    finally:
        os.kill(log.pid, signal.SIGCONT)
    log.close()
    assert 0 < ok < 20_000 and log.dropped == 20_000 - ok
    # no waiting on the writer: a put that waited would wait for it to run, and it is stopped (20k puts
    # take ~0.1 s on a quiet machine; the bound leaves room for a loaded one)
    assert took < 30.0
    assert len(read_log(tmp_path / "s.mcap").channels["/slave/state"]) == ok


def test_a_sigkilled_producer_leaves_a_complete_file(tmp_path):
    """The daemon dies mid-run; its writer drains the ring and finishes the file, which the standard
    reader opens with everything written up to the kill."""
    from mcap.reader import make_reader

    path = tmp_path / "k.mcap"
    code = textwrap.dedent(f"""
        import os, signal, sys
        from common.io import logschema
        from common.io.logproc import LogProcess
        from tests.common.io.test_logproc import _row
        log = LogProcess({str(path)!r})
        ch = logschema.open_channels(log, ["/slave/state"])["/slave/state"]
        for i in range(5000):
            log.write(ch, i, _row(i))
        print(log.pid, log._ring.name, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=root)
    assert r.returncode == -signal.SIGKILL, r.stderr
    writer, ring = int(r.stdout.split()[0]), r.stdout.split()[1]
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and os.path.exists(f"/proc/{writer}"):
        time.sleep(0.05)
    with open(path, "rb") as fh:
        s = make_reader(fh).get_summary()
    assert s is not None and s.statistics.message_count == 5000
    assert not os.path.exists(ring)  # the orphaned writer removed the ring its creator could not


def test_an_unwritable_path_is_an_oserror_at_start(tmp_path):
    (tmp_path / "ro").mkdir()
    os.chmod(tmp_path / "ro", 0o500)
    if os.access(tmp_path / "ro", os.W_OK):  # root writes anywhere: use a path under a file instead
        bad = tmp_path / "afile" / "x.mcap"
        (tmp_path / "afile").write_text("")
    else:
        bad = tmp_path / "ro" / "x.mcap"
    with pytest.raises((OSError, UserError), match="x.mcap"):  # one line naming the file, before any loop
        LogProcess(bad)
