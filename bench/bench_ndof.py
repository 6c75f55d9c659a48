"""Per-tick CPU at n axes (issue 12), against n = 1 in the same run, two ways:

1. The core path: a master and a slave core in one process, each tick receive + tick + send (packet
   encode/decode, eq. (5), the devices, the row). The cores are the daemons' own (sans-I/O); the datagrams
   go through an in-memory 20-tick FIFO, so nothing of Zenoh or the log is in it. Reported, no target: it
   isolates what the axes cost (numpy's per-call overhead against the scalar path of one axis).
2. The daemons (the target): the real pair at 1 kHz, ``--dof 1`` then ``--dof 6``, and the CPU of each
   loop process per tick (receive, tick, send, the row into the log ring, Zenoh's threads, the spin).
   Target: n = 6 costs at most 1.2x n = 1.
"""

from __future__ import annotations

import gc
import os
import sys
import time
from collections import deque

from bench import ratio

TICKS = int(os.environ.get("BENCH_NDOF_TICKS", "4000"))
REPEAT = 3


def _pair(dof: int):
    from common.proto.link import Link
    from common.science.sim import default_scenario
    from master.core import MasterCore, MasterParams
    from master.policy import GainPolicy, PolicyParams
    from slave.core import SlaveCore, SlaveParams

    sc = default_scenario()
    d = tuple(1.0 / (i + 1) for i in range(dof)) if dof > 1 else ()
    key = bytes(range(32))
    mp = MasterParams(b=sc.b, plant=sc.plant, operator=sc.operator, dof=dof, direction=d)
    sp = SlaveParams(b=sc.b, plant=sc.plant, wall=sc.wall, dof=dof)
    ml, sl = Link(7, key, "master", dof=dof), Link(7, key, "slave", dof=dof)
    ml.candidate_epoch = sl.epoch
    m = MasterCore(mp, ml, GainPolicy(None, PolicyParams(mode="fixed", sigma=1.0)))
    s = SlaveCore(sp, sl)
    return m, s


def per_tick_us(dof: int, ticks: int = TICKS) -> float:
    """CPU time per tick of one core of the pair (us) over one run of ``ticks`` ticks."""
    m, s = _pair(dof)
    m2s, s2m = deque(), deque()
    gc.collect()
    gc.disable()  # as the daemons run (run.gc_off)
    c0 = time.thread_time_ns()
    for k in range(ticks):
        now = k * 1_000_000
        while s2m and s2m[0][0] <= k:
            m.receive(s2m.popleft()[1], now)
        while m2s and m2s[0][0] <= k:
            s.receive(m2s.popleft()[1], now)
        om, os_ = m.tick(k, now), s.tick(k, now)
        m2s.append((k + 20, om.datagram))
        s2m.append((k + 20, os_.datagram))
    cpu = (time.thread_time_ns() - c0) / 1e3 / ticks / 2  # per core per tick
    gc.enable()
    assert m.link.counters["ok"] > ticks // 2 and s.link.counters["ok"] > ticks // 2  # it ran live
    return cpu


def core_path(axes=(1, 3, 6), rounds: int = 5 * REPEAT) -> dict[int, float]:
    """Per axis count, the least CPU per core per tick (us) over ``rounds`` interleaved runs (n = 1, 3, 6,
    1, 3, 6, ...: a machine that is busier for a while costs every n alike)."""
    best = {n: float("inf") for n in axes}
    for _ in range(rounds):
        for n in axes:
            best[n] = min(best[n], per_tick_us(n, max(TICKS // 4, 200)))
    return best


def daemon_loop_cpu(dof: int, seconds: float) -> dict | None:
    """CPU of each daemon's loop process per tick (us) at ``dof`` axes: the real pair at 1 kHz (netns as root,
    else loopback) for ``seconds``, steady state from /proc (``bench_daemons.CpuSampler``: the loop process
    alone -- receive, tick, send, the row into the log ring, Zenoh's threads, the spin before each tick --
    not the writer, prober or echo processes). None if the pair did not come up."""
    import tempfile
    from pathlib import Path

    from app.pair import run_pair
    from bench.bench_daemons import CpuSampler
    from common.io.mcaplog import read_log

    root = Path(__file__).resolve().parents[1]
    axes = ["--dof", str(dof)]
    with tempfile.TemporaryDirectory() as d:
        cs = CpuSampler(seconds)
        res = run_pair(Path(d) / "run", root / "master" / "table_default.json", seconds, delay_ms=20,
                       step_to_ms=None, jitter_frac=0.0, during=cs.during, extra_master=axes, extra_slave=axes)
        cs.join()
        if res.returncodes != {"master": 0, "slave": 0} or res.t_up_ns is None or len(cs.out) != 2:
            return None
        spun = {}
        for r, path in (("master", res.master_log), ("slave", res.slave_log)):
            stop = [e for e in read_log(path).events if e.get("kind") == "stop"][-1]
            spun[r] = stop["loop"].get("spun_us", float("nan"))
    # CPU share of a core at 1 kHz -> us per tick; and without the busy-wait before each deadline
    return {r: {"cpu": v["loop"] * 1e3, "spun": spun[r], "work": v["loop"] * 1e3 - spun[r]} for r, v in cs.out.items()}


def main() -> int:
    res = core_path()
    for n, us in res.items():
        print(f"  n = {n}: {us:6.1f} us CPU per core per tick (receive + tick + send)")
    print(f"bench_ndof core path: {5 * REPEAT} interleaved runs of {max(TICKS // 4, 200)} ticks, load average "
          f"{os.getloadavg()[0]:.1f}; n = 6 vs n = 1: {ratio(res[6], res[1], 2)}, n = 3: {ratio(res[3], res[1], 2)} "
          "(the sans-I/O cores alone: numpy's per-call cost against the scalar path of one axis)")
    seconds = float(os.environ.get("BENCH_NDOF_DAEMON_S", "10"))
    rounds = int(os.environ.get("BENCH_NDOF_ROUNDS", "3"))
    runs: dict[int, list] = {1: [], 6: []}
    for _ in range(rounds):  # interleaved, as above: 1, 6, 1, 6
        for n in (1, 6):
            r = daemon_loop_cpu(n, seconds)
            if r is None:
                print("bench_ndof daemons: the pair did not come up  MISSED")
                return 1
            runs[n].append(r)
    worst = worst_work = 0.0
    for role in ("master", "slave"):
        a = min((r[role] for r in runs[1]), key=lambda v: v["cpu"])  # each n's least perturbed run
        b = min((r[role] for r in runs[6]), key=lambda v: v["cpu"])
        worst, worst_work = max(worst, b["cpu"] / a["cpu"]), max(worst_work, b["work"] / a["work"])
        print(f"  {role} loop process: n = 1 {a['cpu']:6.1f} us, n = 6 {b['cpu']:6.1f} us CPU per tick: "
              f"{ratio(b['cpu'], a['cpu'], 2)}; without the busy-wait before each deadline ({a['spun']:.0f} / "
              f"{b['spun']:.0f} us): {ratio(b['work'], a['work'], 2)}")
    print(f"bench_ndof daemons: {rounds} x {seconds:g} s per n at 1 kHz, load average {os.getloadavg()[0]:.1f}; the "
          f"loop's CPU per tick, n = 6 vs n = 1 (worst daemon): {worst:.2f}x (target <= 1.2x)"
          + ("" if worst <= 1.2 else "  MISSED") + f"; without the busy-wait {worst_work:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
