"""Helpers shared by the fault and attack tests: a hand-made gain table, the attacker runner and readers
of the daemons' MCAP state rows (safe onsets, watchdog gaps, peaks, port power). The readers work on what
the logs hold; nothing here talks to the daemons."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from master.table import GainTable

SIGMA_HI = 3.0
B_HI = 6.0  # the table's b from 80 ms on (10 N s/m below): the schedule switches b too
FLAG_SAFE = 0x01
REPO = Path(__file__).resolve().parents[2]


def attacker(host, *args, timeout=30.0) -> dict:
    """Run tests/integration/attacker.py inside the lab host ``host`` with ``args``; its final JSON report."""
    r = host.run(["env", f"PYTHONPATH={REPO}", sys.executable, "-m", "tests.integration.attacker",
                  *map(str, args)], timeout=timeout, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def write_table(path: Path) -> Path:
    """(b, sigma) = (10, 0) up to 50 ms one-way, (B_HI, SIGMA_HI) from 80 to 400 ms (the grid ends at
    400 ms; beyond it the last entry holds); fallback without a fresh forecast (10, 0)."""
    d = [0.01, 0.05, 0.08, 0.12, 0.2, 0.4]
    path_ = [(10.0, 0.0), (10.0, 0.0)] + [(B_HI, SIGMA_HI)] * 4
    GainTable.from_path(d, path_, sigma_path=[s for _, s in path_], fallback=(10.0, 0.0)).save(path)
    return path


def safe_mask(st: np.ndarray) -> np.ndarray:
    """Per tick: the side is in its safe state (master and slave rows both carry FLAG_SAFE in flags)."""
    return (st["flags"].astype(np.int64) & FLAG_SAFE) != 0


def t_ns(st: np.ndarray) -> np.ndarray:
    return st["t_ns"].astype(np.int64)


def new_packet_ticks(st: np.ndarray) -> np.ndarray:
    """Indices of the ticks at which a new peer packet was taken (peer_seq changed)."""
    seq = st["peer_seq"].astype(np.int64)
    return np.nonzero(np.diff(seq) != 0)[0] + 1


def safe_onsets(st: np.ndarray) -> list[int]:
    """Indices of ticks where the side went from live to safe."""
    s = safe_mask(st)
    return list(np.nonzero(s[1:] & ~s[:-1])[0] + 1)


def resumes(st: np.ndarray) -> list[int]:
    """Indices of ticks where the side went from safe to live."""
    s = safe_mask(st)
    return list(np.nonzero(~s[1:] & s[:-1])[0] + 1)


def watchdog_gap_ms(st: np.ndarray, onset: int) -> float:
    """Time from the last new peer packet before ``onset`` to the first safe tick (ms)."""
    ticks = new_packet_ticks(st)
    before = ticks[ticks < onset]
    assert before.size, "no packet before the safe onset"
    t = t_ns(st)
    return (int(t[onset]) - int(t[before[-1]])) / 1e6


def held_age_ms(st: np.ndarray, k: int, window: int = 64) -> float:
    """Age at tick ``k`` of the packet held there, beyond the path's delay, as the receiver's watchdog
    counts it (common.proto.link: ``now - (to_local(send_ns) + rtt_min / 2)``): ``t - peer_send_ns`` minus the
    smallest one-way delay (arrival tick - send stamp) among the last ``window`` packets taken before. The
    namespaces share CLOCK_MONOTONIC, so the peer's stamps are on our clock. The receiver's own baseline is
    half its smallest round trip, so the two differ by up to the jitter plus a tick of polling."""
    ticks = new_packet_ticks(st)
    before = ticks[ticks <= k][-window:]
    assert before.size, "no packet before this tick"
    t, send = t_ns(st), st["peer_send_ns"].astype(np.int64)
    base = int(np.min(t[before] - send[before]))
    return (int(t[k]) - int(send[k]) - base) / 1e6


def watchdog_on_time(st: np.ndarray, onset: int, timeout_ms: float, tol_ms: float = 2.0) -> bool:
    """The watchdog fired at the first tick at which the held packet was older than the timeout (its age
    beyond the path delay, ``held_age_ms``), within ``tol_ms`` for the difference between our baseline and
    the receiver's. (A tick the OS ran late shows up as an older packet, not as a watchdog fault.)"""
    return held_age_ms(st, onset) > timeout_ms - tol_ms and held_age_ms(st, onset - 1) <= timeout_ms + tol_ms


def port_power(st: np.ndarray, role: str) -> np.ndarray:
    """Power flowing from the channel into this side's port, W: master (v_used^2 - u^2)/2,
    slave (u_used^2 - v^2)/2 (eq. 1: the port power is the difference of the wave powers)."""
    used, out = st["wave_used"].astype(float), st["wave_out"].astype(float)
    return 0.5 * (used * used - out * out)


def window(st: np.ndarray, t0_ns: int, t1_ns: int) -> np.ndarray:
    t = t_ns(st)
    return st[(t >= t0_ns) & (t < t1_ns)]


def log_summary_json(path: Path) -> dict:
    """``teleop log summary --json FILE`` run as a user runs it."""
    r = subprocess.run([sys.executable, "-m", "app.cli", "log", "summary", "--json", str(path)],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def ticks_per_wall(st: np.ndarray, t0_ns: int, t1_ns: int) -> float:
    """Ticks logged in [t0, t1) per ms of wall time there (1.0 = the full 1 kHz)."""
    w = window(st, t0_ns, t1_ns)
    span_ms = (int(w["t_ns"][-1]) - int(w["t_ns"][0])) / 1e6
    return (len(w) - 1) / span_ms


def channel_energy(ms: np.ndarray, ss: np.ndarray, t0_ns: int | None = None) -> dict:
    """Energy the wave channel holds over the run, from both logs (common.science.metrics' definition):
    E(t) = integral P_m dt - integral P_s dt with P_m = (u_m^2 - v_used^2)/2 (into the channel at the
    master), P_s = (u_used^2 - v_s^2)/2 (out of it at the slave). The two hosts share CLOCK_MONOTONIC
    (namespaces of one machine), so the integrals are aligned on time directly. Returns min E, final E,
    the throughput (integral |P_m| + |P_s|) and ``generated`` = max(0, -min E)."""
    dt = 1e-3
    tm, ts = t_ns(ms), t_ns(ss)
    if t0_ns is not None:
        ms, ss, tm, ts = ms[tm >= t0_ns], ss[ts >= t0_ns], tm[tm >= t0_ns], ts[ts >= t0_ns]
    pm = 0.5 * (ms["wave_out"] ** 2 - ms["wave_used"] ** 2)
    ps = 0.5 * (ss["wave_used"] ** 2 - ss["wave_out"] ** 2)
    em, es = np.cumsum(pm) * dt, np.cumsum(ps) * dt
    grid = np.union1d(tm, ts)
    grid = grid[(grid >= max(tm[0], ts[0])) & (grid <= min(tm[-1], ts[-1]))]
    e = np.interp(grid, tm, em) - np.interp(grid, ts, es)
    thru = float((np.abs(pm).sum() + np.abs(ps).sum()) * dt)
    return {"min_j": float(e.min()), "final_j": float(e[-1]), "throughput_j": thru,
            "generated_j": max(0.0, -float(e.min()))}


def open_loop_delta(st: np.ndarray, dt: float = 1e-3) -> np.ndarray:
    """The integral mismatch a receiver would have accumulated with sigma = 0 on the same packets:
    Delta_open(k) = (I_rx(k) - I_rx(k0)) - dt * sum_{j=k0+1..k} wave_hat(j) from the first row given."""
    i_rx = st["int_in"].astype(float)
    w = st["wave_in"].astype(float)
    return (i_rx - i_rx[0]) - dt * np.concatenate([[0.0], np.cumsum(w[1:])])


def counters_at(log, t_ns_: int) -> dict:
    """The last /net/counters row at or before ``t_ns_`` as a dict."""
    nc = log.channels["/net/counters"]
    i = int(np.searchsorted(nc["t_ns"].astype(np.int64), t_ns_, side="right")) - 1
    i = max(i, 0)
    return {k: int(nc[k][i]) for k in nc.dtype.names}


def capture_master_stream(lab, pcap: Path) -> tuple:
    """From the attacker's host c: route to the master's link through the slave's host, then capture
    ~400 genuine master -> slave data packets on the master's side of the wire into ``pcap``. Returns the
    slave's host b and the attacker's host c, between which the captured stream is then replayed."""
    import time

    a, b, c = lab.a, lab.b, lab.c
    c.run(["ip", "route", "add", a.addr.rsplit(".", 1)[0] + ".0/24", "via", b.addr_to("c")])
    time.sleep(0.8)
    a.run(["timeout", "5", "tcpdump", "-n", "-U", "-i", a.dev, "-c", "400", "-w", str(pcap),
           f"udp and dst host {b.addr} and dst port 7447"], check=False, timeout=10)
    return b, c


def tick_lateness_us(st: np.ndarray, period_ns: int = 1_000_000, stall_periods: int = 40) -> np.ndarray:
    """Per logged tick, how late it ran after its deadline (us), as the loop's Ticker counts it.

    Tick ``seq`` (one per tick run) is due at ``t0 + (seq + c) * period``, where ``c`` counts the deadlines
    the Ticker skipped so far, so ``r = t_ns - seq * period`` is ``t0 + c * period`` plus the lateness. Between
    skips ``c`` is constant and the smallest ``r`` stands for the deadline grid (the loop spins onto its
    deadlines: some ticks are on time within microseconds). A skip follows a tick more than ``max_catch_up``
    (50) periods late, i.e. a stall; such a tick shows as a jump of ``r`` by more than ``stall_periods``. It
    counts as late by that jump (against the grid before it); the ticks after it are measured against the
    grid again, shifted by the whole periods skipped."""
    r = st["t_ns"].astype(np.int64) - st["seq"].astype(np.int64) * int(period_ns)
    if not len(r):
        return np.zeros(0)
    cuts = [0, *(np.nonzero(np.diff(r) > stall_periods * period_ns)[0] + 1), len(r)]
    late = np.empty(len(r), dtype=np.float64)
    prev_base = None
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        seg = r[a:b]
        base = int(seg.min())
        late[a:b] = seg - base
        if prev_base is not None:  # the stalled tick itself, against the grid it was due on
            late[a] = r[a] - prev_base
        prev_base = base
    return late / 1e3
