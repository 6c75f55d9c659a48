"""A full disk under the real daemons (issue 8, "Full disk"): the slave logs onto a small tmpfs that the
test fills up mid-run and frees again, then a slave is started on the full tmpfs. Root (mount); the
daemons run as a user runs them (``teleop slave`` / ``teleop master``, the local pair on loopback)."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from app.pair import RT, run_pair, teleop_cmd
from common.errors import EXIT_NO_SPACE
from common.io.mcaplog import free_bytes, read_log
from tests.integration import faultlib as fl

pytestmark = [pytest.mark.root, pytest.mark.slow]


def _report(name: str, **numbers) -> None:
    print(f"MEASURED {name} " + json.dumps(numbers, default=float))


@pytest.fixture
def tmpfs(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m,mode=0755", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill(mnt: Path) -> Path:
    """Write a filler file until the filesystem refuses even 512 bytes; returns it."""
    filler = mnt / "filler"
    with open(filler, "wb", buffering=0) as fh:
        for size in (1 << 20, 1 << 16, 4096, 512):
            block = b"\xff" * size
            while True:
                try:
                    fh.write(block)
                except OSError:
                    break
    return filler


def _json_lines(text: str) -> list[dict]:
    out = []
    for line in text.splitlines():
        if line.startswith("{"):
            try:
                out.append(json.loads(line))
            except ValueError:
                pass
    return out


def test_disk_full_mid_run_control_continues_and_the_log_resumes(tmp_path, tmpfs):
    table = fl.write_table(tmp_path / "table.json")
    cfg = tmp_path / "slave.toml"
    cfg.write_text("[run]\nlog_min_free_mb = 0.5\n")  # the tmpfs holds 16 MB: resume once 0.5 MB are free
    slog = tmpfs / "slave.mcap"
    marks: dict = {}

    def fill_then_free(ctx):
        time.sleep(1.5)
        marks["t_full"] = time.monotonic_ns()
        filler = fill(tmpfs)
        marks["t_filled"] = time.monotonic_ns()
        marks["free_when_full"] = free_bytes(tmpfs)
        time.sleep(3.4)  # not a whole number of the writer's 1 s retry period: the resume phase varies
        marks["t_free"] = time.monotonic_ns()  # before the unlink: the writer may retry at once
        filler.unlink()

    res = run_pair(tmp_path / "run", table, 8.0, delay_ms=10, step_to_ms=None, jitter_frac=0.0, mode="local",
                   during=fill_then_free, extra_master=RT,
                   extra_slave=[*RT, "--config", str(cfg), "--log", str(slog)])
    assert res.t_up_ns is not None, res.stderr
    assert res.returncodes == {"master": 0, "slave": 0}, res.stderr
    t_full, t_filled, t_free = marks["t_full"], marks["t_filled"], marks["t_free"]
    assert marks["free_when_full"] < 4096
    lines = _json_lines(res.stderr["slave"])
    full = [x for x in lines if x.get("event") == "log_full"]
    back = [x for x in lines if x.get("event") == "log_resumed"]
    assert len(full) == 1 and len(back) == 1, res.stderr["slave"][-3000:]  # one line each, not one per retry
    said_ms = (full[0]["t_ns"] - t_filled) / 1e6
    assert said_ms < 1000, f"the full disk was reported {said_ms:.0f} ms after it filled"
    final = next(x for x in reversed(lines) if x.get("role") == "slave" and "loop" in x)

    d = read_log(slog)
    assert not d.truncated and d.error is None
    with open(slog, "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count > 3000
    st = d.channels["/slave/state"]
    t = fl.t_ns(st)
    # one hole of seconds (a loaded VM adds holes of tens of ms where the loop itself ran late)
    gaps = np.nonzero(np.diff(t) > 500_000_000)[0]
    assert len(gaps) == 1, ([(int(t[i]), int(t[i + 1])) for i in gaps], marks, [e for e in d.events
                                                                              if e["kind"].startswith("log")])
    g = int(gaps[0])
    last_ms = (int(t[g]) - t_filled) / 1e6
    resumed_ms = (int(t[g + 1]) - t_free) / 1e6
    assert int(t[g]) >= t_full - 200_000_000 and last_ms < 500, last_ms
    assert 0 <= resumed_ms < 2500, f"the log resumed {resumed_ms:.0f} ms after the space was freed (retry 1 s)"
    ev = {e["kind"]: e for e in d.events}
    assert ev["log_full"]["error"] and abs(ev["log_full"]["t_ns"] - t_filled) < 1_000_000_000
    dropped = ev["log_resumed"]["dropped"]
    # control went on at 1 kHz while nothing was logged: the loop's own tick counter across the hole
    lt = d.channels["/loop/timing"]
    tt = fl.t_ns(lt)
    i0, i1 = int(np.searchsorted(tt, int(t[g]), "right")) - 1, int(np.searchsorted(tt, int(t[g + 1])))
    def rate(a: int, b: int) -> float:
        return (int(lt["ticks"][b]) - int(lt["ticks"][a])) / ((int(tt[b]) - int(tt[a])) / 1e6)

    ticks_per_ms, base = rate(i0, i1), rate(0, len(lt) - 1)
    # against the same run (a shared 2-core VM: skipped deadlines happen outside the hole too)
    assert ticks_per_ms > 0.95 * base and ticks_per_ms > 0.8, (ticks_per_ms, base)
    # ... and it kept sending (a packet per tick: its tx counter across the hole) ...
    nc = d.channels["/net/counters"]
    tc = fl.t_ns(nc)
    j0, j1 = int(np.searchsorted(tc, int(t[g]), "right")) - 1, int(np.searchsorted(tc, int(t[g + 1])))
    tx_per_ms = (int(nc["tx"][j1]) - int(nc["tx"][j0])) / ((int(tc[j1]) - int(tc[j0])) / 1e6)
    assert tx_per_ms > 0.95 * base, (tx_per_ms, base)
    # ... which the master received as before (reported, not asserted: on the loaded VM the local pair's
    # delivery swings 0.3-0.9 packets/ms between windows whatever the slave's disk does)
    mlog = read_log(res.master_log)
    ms = mlog.channels["/master/state"]

    def master_rx(a: int, b: int) -> tuple[float, float]:
        """Share of master ticks live, and slave packets accepted per ms (rx_ok), in [a, b)."""
        w = fl.window(ms, a, b)
        c0, c1 = fl.counters_at(mlog, a), fl.counters_at(mlog, b)
        return float((~fl.safe_mask(w)).mean()), (c1["rx_ok"] - c0["rx_ok"]) / ((c1["t_ns"] - c0["t_ns"]) / 1e6)

    live, rx = master_rx(t_filled + 200_000_000, t_free)
    live0, rx0 = master_rx(res.t_up_ns + 200_000_000, t_full)
    # dropped and counted: the counters' total and the final summary agree; the resume event's count is
    # what was dropped while full (with the writer in its own process, a record or so racing the resume
    # may count in the total only)
    assert int(nc["log_dropped"][-1]) == final["log_dropped"]
    assert 1000 < dropped <= final["log_dropped"] <= dropped + 100
    _report("disk_full", reported_ms=said_ms, log_end_after_fill_ms=last_ms, resumed_after_free_ms=resumed_ms,
            dropped=dropped, slave_ticks_per_ms_in_hole=ticks_per_ms, slave_ticks_per_ms_run=base,
            slave_tx_per_ms_in_hole=tx_per_ms,
            master_live_share=live, master_live_share_before=live0,
            master_rx_per_ms=rx, master_rx_per_ms_before=rx0, slave_loop=final["loop"])


def test_start_on_a_full_disk_exits_73_with_one_line(tmp_path, tmpfs):
    old = tmpfs / "slave.mcap"
    old.write_bytes(b"the previous run's log")
    fill(tmpfs)
    env = dict(os.environ, PYTHONPATH=str(fl.REPO))
    port = 20000 + os.getpid() % 20000
    r = subprocess.run([*teleop_cmd(), "slave", "--insecure", "--log", str(old), "--duration", "2s",
                        "--listen", f"udp/127.0.0.1:{port}", "--echo-bind", ""],
                       capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == EXIT_NO_SPACE == 73, r.stderr
    assert len(lines) == 1 and "free" in lines[0] and "Traceback" not in r.stderr, r.stderr
    # nothing changed on the disk: the previous log keeps its name, no new file
    assert sorted(p.name for p in tmpfs.iterdir()) == ["filler", "slave.mcap"]
    assert old.read_bytes() == b"the previous run's log"
    _report("disk_full_at_start", returncode=r.returncode, line=lines[0])
